"""The dataset interface and the registry that names every loader.

A loader is a class registered with ``@register_dataset("name")``. It is built as
``cls(path, sequence=None, **options)`` and is a sized, indexable sequence of ``Frame``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from slam.errors import DatasetError
from slam.types import Camera, Frame

_REGISTRY: dict[str, type["Dataset"]] = {}


def register_dataset(name: str) -> Callable[[type["Dataset"]], type["Dataset"]]:
    """Class decorator adding a loader under ``name``; a duplicate name is a programming error."""

    def deco(cls: type["Dataset"]) -> type["Dataset"]:
        if name in _REGISTRY:
            raise ValueError(f"dataset loader {name!r} is already registered by {_REGISTRY[name].__name__}")
        cls.loader_name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def available_datasets() -> dict[str, type["Dataset"]]:
    """Registered loaders by name (imports every loader module first)."""
    import slam.datasets  # noqa: F401  (registers the loaders)

    return dict(sorted(_REGISTRY.items()))


def build_dataset(name: str, path: str | Path | None, sequence: str | None = None, **options) -> "Dataset":
    """Build the loader ``name`` on ``path``; unknown names raise ``DatasetError``."""
    loaders = available_datasets()
    if name not in loaders:
        raise DatasetError(f"unknown dataset loader {name!r}; expected one of {', '.join(loaders)}")
    return loaders[name](path, sequence=sequence, **options)


class Dataset(ABC):
    """A finite sequence of frames from one camera.

    Subclasses set ``camera`` and ``sequence`` in ``__init__`` and implement ``__len__`` and
    ``_load(i)``. ``timestamps_s`` (N,) float64 must be strictly increasing. ``gt_poses`` is
    (N, 4, 4) float64 ``T_world_cam`` per frame, or None when the dataset has no ground truth.
    """

    loader_name: str = "?"
    camera: Camera
    sequence: str = ""
    timestamps_s: np.ndarray
    gt_poses: np.ndarray | None = None
    has_depth: bool = False
    has_stereo: bool = False

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def _load(self, i: int) -> Frame: ...

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self._load(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    @property
    def description(self) -> str:
        return f"{self.loader_name}:{self.sequence} ({len(self)} frames)"


def check_timestamps(t: np.ndarray, source: Path | str) -> np.ndarray:
    """Return ``t`` as float64 (N,) seconds, raising ``DatasetError`` unless strictly increasing."""
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.size and not np.all(np.isfinite(t)):
        raise DatasetError(f"{source}: timestamps contain NaN or inf")
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        k = int(bad[0])
        raise DatasetError(f"{source}: timestamps out of order at entry {k + 1} ({t[k]} then {t[k + 1]}); expected strictly increasing")
    return t


def read_image_rgb(path: Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB (gray images are replicated to 3 channels)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot read image (missing, empty or not an image file)")
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            raise DatasetError(f"{path}: unsupported image dtype {img.dtype}; expected 8-bit")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1])


def check_image_size(img: np.ndarray, camera: Camera, path: Path) -> None:
    """Raise ``DatasetError`` when ``img`` does not have the camera's size."""
    h, w = img.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise DatasetError(f"{path}: image is {w}x{h}, expected {camera.width}x{camera.height} like the rest of the sequence")


def require_dir(path: str | Path | None, what: str) -> Path:
    """Return ``path`` as a Path, raising ``DatasetError`` unless it is an existing folder."""
    if path is None:
        raise DatasetError(f"no path given; expected {what}")
    p = Path(path).expanduser()
    if not p.exists():
        raise DatasetError(f"{p}: no such folder; expected {what}")
    if not p.is_dir():
        raise DatasetError(f"{p}: not a folder; expected {what}")
    return p


def load_camera_yaml(path: str | Path) -> Camera:
    """Read a camera YAML file into a ``Camera``.

    Keys: ``fx fy cx cy`` (pixels), ``width height`` (pixels), optional ``dist`` (list of OpenCV
    distortion coefficients k1 k2 p1 p2 [k3]) and ``baseline_m``. Unknown keys are errors.
    """
    import yaml

    p = Path(path).expanduser()
    if not p.is_file():
        raise DatasetError(f"{p}: camera file not found; expected a YAML file with fx, fy, cx, cy, width, height")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise DatasetError(f"{p}: camera file does not parse as YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{p}: camera file must be a mapping with fx, fy, cx, cy, width, height")
    required = ["fx", "fy", "cx", "cy", "width", "height"]
    allowed = set(required) | {"dist", "baseline_m"}
    missing = [k for k in required if k not in data]
    if missing:
        raise DatasetError(f"{p}: camera file lacks {', '.join(missing)}; expected fx, fy, cx, cy, width, height")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise DatasetError(f"{p}: unknown camera keys {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")
    try:
        fx, fy, cx, cy = (float(data[k]) for k in ("fx", "fy", "cx", "cy"))
        w, h = int(data["width"]), int(data["height"])
        dist = np.asarray(data.get("dist") or [0, 0, 0, 0, 0], dtype=np.float64).reshape(-1)
        baseline = None if data.get("baseline_m") is None else float(data["baseline_m"])
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{p}: camera values must be numbers ({e})") from None
    if not (fx > 0 and fy > 0 and w > 0 and h > 0 and np.all(np.isfinite([fx, fy, cx, cy]))):
        raise DatasetError(f"{p}: camera needs positive finite fx, fy, width, height (got fx={fx}, fy={fy}, {w}x{h})")
    if dist.size not in (4, 5, 8, 12, 14):
        raise DatasetError(f"{p}: dist has {dist.size} coefficients; expected 4, 5, 8, 12 or 14")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    return Camera(K=K, width=w, height=h, dist=dist, baseline_m=baseline)
