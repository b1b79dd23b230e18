"""Writing result files so that a crash, a kill or a full disk never leaves half a file.

Whole files go through ``atomic_write_bytes`` / ``atomic_write_text`` / ``atomic_savez``: written
next to the target under a hidden temporary name, synced, then renamed over it, so a reader sees
the old file or the new one. The temporary file is removed when the write fails, and the new file
gets the usual permissions (0666 less the umask, like ``open``), not ``mkstemp``'s 0600.

Growing files (one line per frame) go through ``AppendFile``: each record is one write of whole
lines; when a write fails (disk full) the file is cut back to its last complete line, so it still
parses. Any ``OSError`` comes out as ``OutputError`` naming the file.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np

from slam.errors import OutputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def describe_os_error(e: OSError) -> str:
    """A short reason for an ``OSError`` ("No space left on device", "Read-only file system", ...)."""
    return e.strerror or str(e) or type(e).__name__


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Replace ``path`` by ``data`` atomically (temporary file in the same folder + rename)."""
    path = Path(path)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as e:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write ({describe_os_error(e)})") from None
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Replace the text file ``path`` by ``text`` atomically."""
    return atomic_write_bytes(path, text.encode())


def atomic_savez(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """Replace the ``.npz`` file ``path`` by ``arrays`` atomically (uncompressed, like ``np.savez``)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


class AppendFile:
    """A text file that grows by whole lines; a failed write leaves it at its last complete line.

    ``mode="w"`` starts it empty (``header`` is written first), ``"a"`` appends to what is there.
    """

    def __init__(self, path: str | os.PathLike, mode: str = "w", header: str = ""):
        self.path = Path(path)
        try:
            self._f = open(self.path, mode + "b", buffering=0)
        except OSError as e:
            raise OutputError(f"{self.path}: cannot write ({describe_os_error(e)})") from None
        self._good = self._f.seek(0, os.SEEK_END)
        if header:
            self.write(header)

    def write(self, text: str) -> None:
        """Append ``text`` (whole lines, ending in a newline) in one write."""
        data = text.encode()
        try:
            n = 0
            while n < len(data):
                n += self._f.write(data[n:])
            self._good += n
        except OSError as e:
            try:
                self._f.truncate(self._good)
                self._f.seek(self._good)
            except OSError:
                pass
            raise OutputError(f"{self.path}: cannot write ({describe_os_error(e)})") from None

    def close(self) -> None:
        self._f.close()
