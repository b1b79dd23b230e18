"""The results folder of one run, written as the run goes.

``<out_dir>/<dataset>-<sequence>/<YYYY-mm-dd_HH-MM-SS>/`` with a ``latest`` link beside it (moved
to a run once it has processed its first frame, so a run that fails at start leaves ``latest`` alone):

- ``config.yaml``        resolved configuration
- ``metrics.json``       the run's status (``running``, then ``finished``, ``interrupted``, ``crashed``
                         or ``failed``), its counts so far and, at the end, the evaluation against GT;
                         rewritten every few seconds while running
- ``poses_tum.txt``      every frame, TUM format (timestamp tx ty tz qx qy qz qw), appended per frame
- ``poses_kitti.txt``    every frame, KITTI format (3x4 row-major), appended per frame
- ``gt_tum.txt`` / ``gt_kitti.txt``  ground truth of the processed frames, when the dataset has it
- ``keyframes.csv``      keyframe id, frame index, timestamp, pose (tx ty tz qx qy qz qw), map id (atlas)
- ``timings.csv``        per frame: state, matches, inliers, keyframe id, milliseconds per module
- ``map_points.npz``     xyz (M, 3) float64 world metres, rgb (M, 3) uint8, ref_kf (M,), map_id (M,), rewritten periodically
- ``map.npz``            the saved map (``maps.map_file``): reloadable with ``--map``
- ``loops.csv``          every loop proposal and its fate (accepted, or rejected with reason and figures);
                         the header alone when there were none
- ``semslam.log``        the log
After loop closures the pose files are rewritten with the corrected poses at the end of the run.

Whole files are replaced atomically (temporary file + rename); growing files are appended one
whole record at a time and cut back to their last complete line when a write fails (``slam.files``),
so every file parses whatever stopped the run.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import logging
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slam.errors import OutputError
from slam.files import AppendFile, atomic_savez, atomic_write_text, describe_os_error
from slam.metrics import TrajectoryWriter, write_kitti, write_tum

KEYFRAME_COLUMNS = ["kf_id", "frame_index", "timestamp_s", "tx", "ty", "tz", "qx", "qy", "qz", "qw", "map_id"]
TIMING_COLUMNS = ["depth", "features", "matching", "pnp", "refine", "relocalize", "mapping"]


STATUSES = ("running", "finished", "interrupted", "crashed", "failed")
"""``metrics.json`` ``status``: running (or killed: then ``updated`` stops moving and ``pid`` is gone),
finished, interrupted (Ctrl-C / SIGTERM), crashed (an error stopped it; ``error`` says which),
failed (it ran to the end but never initialised or tracked too few frames; ``error`` says so)."""


def make_run_dir(out_root: str | Path, dataset: str, sequence: str | None) -> Path:
    """Create a fresh timestamped run folder (``latest`` is moved later, by ``point_latest``)."""
    name = f"{dataset}-{sequence}" if sequence else dataset
    root = Path(out_root)
    parent = root / name.replace("/", "_")
    stamp = dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    run = parent / stamp
    k = 1
    while run.exists():
        run = parent / f"{stamp}_{k}"
        k += 1
    for p in (root, *root.parents):
        if p.exists():
            if not p.is_dir():
                raise OutputError(f"{p}: is a file; --out-dir needs a folder to put the results in")
            break
    try:
        run.mkdir(parents=True)
    except OSError as e:
        raise OutputError(f"{root}: cannot create the results folder {run} ({describe_os_error(e)}); choose another --out-dir") from None
    return run


def point_latest(run_dir: Path) -> None:
    """Point ``<run_dir>/../latest`` at ``run_dir`` (atomically: a new link renamed over the old one)."""
    latest = run_dir.parent / "latest"
    tmp = run_dir.parent / f".latest.{os.getpid()}.tmp"
    try:
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(run_dir.name)
        os.replace(tmp, latest)
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        logging.getLogger(__name__).warning("%s: cannot point it at %s (%s)", latest, run_dir.name, describe_os_error(e))


def check_output_file(path: Path, what: str) -> None:
    """Raise ``OutputError`` unless ``path`` can be created or overwritten as a file (its folder is made)."""
    if path.is_dir():
        raise OutputError(f"{what} {path}: is a folder; expected a file path")
    existed = path.exists()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "ab"):
            pass
    except OSError as e:
        raise OutputError(f"{what} {path}: cannot write there ({describe_os_error(e)})") from None
    if not existed:
        path.unlink(missing_ok=True)


def read_status(run_dir: str | Path) -> dict | None:
    """The run's ``metrics.json`` as a dict, with ``status`` ``killed`` when it says running but its
    process is gone; None when there is none (or it does not parse).

    A run killed with SIGKILL in the middle of an atomic write leaves that write's hidden temporary
    file (``.metrics.json.*.tmp``; the file it was replacing is whole). Its writer is dead, so a
    killed run's temporary files are removed here."""
    p = Path(run_dir) / "metrics.json"
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict):
        return None
    if m.get("status") == "running" and isinstance(m.get("pid"), int) and not _pid_alive(m["pid"]):
        m["status"] = "killed"
        for tmp in Path(run_dir).glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
    return m


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def pose_to_tum_fields(T: np.ndarray) -> list[float]:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
    return [*T[:3, 3].tolist(), *q.tolist()]


def _keyframe_row(kf) -> list:
    return [kf.id, kf.frame_index, f"{kf.timestamp_s:.9f}", *[f"{v:.9f}" for v in pose_to_tum_fields(kf.T_world_cam)], kf.map_id]


def _csv_text(*rows: list) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


class _LogFile(logging.FileHandler):
    """The run's log file; a failed write (disk full) turns it off instead of printing a traceback."""

    failed = False

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 (logging's name)
        self.failed = True

    def emit(self, record: logging.LogRecord) -> None:
        if not self.failed:
            super().emit(record)


class ResultsWriter:
    """Appends per-frame results to the run folder as they come, so a crash leaves readable files."""

    def __init__(self, run_dir: Path):
        from slam.loop_closing import LOOP_RECORD_FIELDS

        self.dir = Path(run_dir)
        self.started = dt.datetime.now().astimezone().isoformat(timespec="seconds")
        self._files: list[AppendFile] = []
        self._log_handler: _LogFile | None = None
        try:
            self.poses = TrajectoryWriter(self.dir / "poses_tum.txt", self.dir / "poses_kitti.txt")
            self._kf = self._open("keyframes.csv", _csv_text(KEYFRAME_COLUMNS))
            self._t = self._open("timings.csv", _csv_text(["frame_index", "state", "n_matches", "n_inliers", "keyframe_id",
                                                         *[f"{c}_ms" for c in TIMING_COLUMNS], "other_ms", "total_ms", "map_id"]))
            self._loop_fields = list(LOOP_RECORD_FIELDS)
            self._loops = self._open("loops.csv", _csv_text(self._loop_fields))
            self._log_handler = _LogFile(self.dir / "semslam.log")
        except OSError as e:
            self.close()
            raise OutputError(f"{self.dir}: cannot write the results ({describe_os_error(e)})") from None
        except OutputError:
            self.close()
            raise
        self._log_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logging.getLogger().addHandler(self._log_handler)
        self._log_handler.setLevel(logging.INFO)
        if logging.getLogger().getEffectiveLevel() > logging.INFO:
            logging.getLogger().setLevel(logging.INFO)

    def _open(self, name: str, header: str) -> AppendFile:
        f = AppendFile(self.dir / name, "w", header)
        self._files.append(f)
        return f

    def write_config(self, text: str) -> None:
        atomic_write_text(self.dir / "config.yaml", text)

    def write_gt(self, timestamps_s: np.ndarray, poses: np.ndarray) -> None:
        write_tum(self.dir / "gt_tum.txt", timestamps_s, poses)
        write_kitti(self.dir / "gt_kitti.txt", poses)

    def frame(self, result, total_ms: float, map_id: int = 0) -> None:
        self.poses.append(result.timestamp_s, result.T_world_cam)
        t = result.timings_ms
        known = [t.get(c, 0.0) for c in TIMING_COLUMNS]
        other = sum(v for k, v in t.items() if k not in TIMING_COLUMNS)
        self._t.write(_csv_text([result.index, result.state, result.n_matches, result.n_inliers,
                                 "" if result.keyframe_id is None else result.keyframe_id,
                                 *[f"{v:.3f}" for v in known], f"{other:.3f}", f"{total_ms:.3f}", map_id]))

    def keyframe(self, kf) -> None:
        self._kf.write(_csv_text(_keyframe_row(kf)))

    def rewrite_keyframes(self, keyframes) -> None:
        """Replace ``keyframes.csv`` by these keyframes (atomically), then keep appending to it."""
        atomic_write_text(self.dir / "keyframes.csv", _csv_text(KEYFRAME_COLUMNS, *(_keyframe_row(kf) for kf in keyframes)))
        self._kf.close()
        self._files.remove(self._kf)
        self._kf = AppendFile(self.dir / "keyframes.csv", "a")
        self._files.append(self._kf)

    def map_points(self, mp, keyframes=None) -> None:
        """Atomically (re)write the map points (every live one, those of earlier maps included);
        ``map_id`` is the map of each point's keyframe (given the keyframes)."""
        alive = mp.alive
        extra = {}
        if keyframes:
            kf_map = np.array([kf.map_id for kf in keyframes], np.int64)
            extra["map_id"] = kf_map[np.clip(mp.ref_kf[alive], 0, len(kf_map) - 1)]
        atomic_savez(self.dir / "map_points.npz", xyz=mp.xyz[alive], rgb=mp.color[alive], ref_kf=mp.ref_kf[alive],
                     point_id=np.nonzero(alive)[0], **extra)

    def loop(self, row: dict) -> None:
        """Append one loop proposal and its fate to ``loops.csv``."""
        buf = io.StringIO()
        csv.DictWriter(buf, fieldnames=self._loop_fields, extrasaction="ignore").writerow(row)
        self._loops.write(buf.getvalue())

    def metrics(self, metrics: dict) -> None:
        """Atomically (re)write ``metrics.json``; ``status``, ``pid``, ``started`` and ``updated`` are added."""
        m = {"status": metrics.get("status", "running"), "pid": os.getpid(), "started": self.started,
             "updated": dt.datetime.now().astimezone().isoformat(timespec="seconds"), **metrics}
        atomic_write_text(self.dir / "metrics.json", json.dumps(m, indent=2, default=_json_default))

    def log_to_file(self, level: int, msg: str) -> None:
        """A line in ``semslam.log`` only (the terminal gets the CLI's one-line message instead)."""
        if self._log_handler is not None:
            self._log_handler.handle(logging.LogRecord("semslam.run", level, __file__, 0, msg, None, None))

    def close(self) -> None:
        for f in [getattr(self, "poses", None), *self._files]:
            if f is not None:
                try:
                    f.close()
                except OSError:
                    pass
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            self._log_handler.close()
            self._log_handler = None


def _json_default(o):
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")
