"""The dataset interface and the registry that names every loader.

A loader is a class registered with ``@register_dataset("name")``. It is built as
``cls(path, sequence=None, **options)`` and is a sized, indexable sequence of ``Frame``.
"""

from __future__ import annotations

import logging
import re
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from slam.errors import DatasetError
from slam.types import Camera, Frame

logger = logging.getLogger(__name__)

_REGISTRY: dict[str, type["Dataset"]] = {}

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")
"""File name endings (lower case) that the folder-style loaders treat as images."""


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
    import inspect

    cls = loaders[name]
    params = inspect.signature(cls.__init__).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(options) - set(params))
        if unknown:
            allowed = [k for k in params if k not in ("self", "path", "sequence")]
            raise DatasetError(f"dataset {name!r}: unknown option(s) {', '.join(unknown)}; expected {', '.join(allowed) or 'none'}")
    return cls(path, sequence=sequence, **_typed_options(name, cls, options))


def _typed_options(name: str, cls: type, options: dict) -> dict:
    """``options`` checked against the loader's annotations (``color: bool``, ``fps: float``, ...).

    Numbers stay numbers (a bool is not one), booleans are true/false; paths and names are strings.
    """
    import typing

    hints = typing.get_type_hints(cls.__init__)
    out = {}
    for key, value in options.items():
        kinds = set(typing.get_args(hints[key]) or (hints[key],)) if key in hints else set()
        out[key] = value
        if not kinds or value is None and type(None) in kinds:
            continue
        if bool in kinds:
            if not isinstance(value, bool):
                raise DatasetError(f"dataset {name!r}: option {key}={value!r}: expected true or false")
        elif kinds & {int, float}:
            if isinstance(value, str) and (str in kinds or Path in kinds):
                continue
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
            if not ok or (float not in kinds and not float(value).is_integer()):
                want = "a finite number" if float in kinds else "a whole number"
                raise DatasetError(f"dataset {name!r}: option {key}={value!r}: expected {want}")
            out[key] = float(value) if float in kinds else int(value)
        elif kinds & {str, Path} and not isinstance(value, (str, Path)):
            raise DatasetError(f"dataset {name!r}: option {key}={value!r}: expected a name or a path")
    return out


def read_text_file(path: Path, what: str) -> str:
    """The text of ``path``, raising ``DatasetError`` naming it when it is missing, unreadable or binary."""
    try:
        return Path(path).read_text()
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: not a text file; expected {what}") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror or e}); expected {what}") from None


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
            img = (img >> _shift_to_8bit(img)).astype(np.uint8)
        else:
            raise DatasetError(f"{path}: unsupported image dtype {img.dtype}; expected 8-bit or 16-bit")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1])


def _shift_to_8bit(img: np.ndarray) -> int:
    """Right shift taking a 16-bit image to 8 bits: by the bit depth its values use (10, 12, 14 or 16),
    so 12-bit data in a 16-bit PNG is not read as near-black."""
    top = int(img.max()) if img.size else 0
    for bits in (10, 12, 14):
        if top < 1 << bits:
            return bits - 8
    return 8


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
        data = yaml.safe_load(read_text_file(p, "a camera YAML file"))
    except yaml.YAMLError as e:
        raise DatasetError(f"{p}: camera file does not parse as YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{p}: camera file must be a mapping with fx, fy, cx, cy, width, height")
    required = ["fx", "fy", "cx", "cy", "width", "height"]
    allowed = set(required) | {"dist", "baseline_m"}
    missing = [k for k in required if k not in data]
    if missing:
        raise DatasetError(f"{p}: camera file lacks {', '.join(missing)}; expected fx, fy, cx, cy, width, height")
    unknown = sorted(map(str, set(data) - allowed))
    if unknown:
        raise DatasetError(f"{p}: unknown camera keys {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")

    def number(key: str, value, what: str = "a finite number") -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise DatasetError(f"{p}: {key}: {value!r} is not {what}")
        return float(value)

    fx, fy, cx, cy = (number(k, data[k]) for k in ("fx", "fy", "cx", "cy"))
    for k in ("fx", "fy"):
        if not number(k, data[k]) > 0:
            raise DatasetError(f"{p}: {k}: {data[k]!r}; expected a focal length in pixels > 0")
    w, h = (number(k, data[k], "a whole number of pixels") for k in ("width", "height"))
    for k, v in (("width", w), ("height", h)):
        if not (v.is_integer() and v > 0):
            raise DatasetError(f"{p}: {k}: {data[k]!r}; expected a whole number of pixels > 0")
    w, h = int(w), int(h)
    for k, v, n in (("cx", cx, w), ("cy", cy, h)):
        if not -n <= v <= 2 * n:
            raise DatasetError(f"{p}: {k}: {data[k]!r} is far outside the {w}x{h} image; expected a principal point in pixels")
    raw_dist = data.get("dist")
    if raw_dist is None:
        raw_dist = [0, 0, 0, 0, 0]
    if not isinstance(raw_dist, list):
        raise DatasetError(f"{p}: dist: {raw_dist!r}; expected a list of distortion coefficients [k1, k2, p1, p2, k3]")
    dist = np.array([number("dist", v) for v in raw_dist], dtype=np.float64)
    if dist.size not in (4, 5, 8, 12, 14):
        raise DatasetError(f"{p}: dist has {dist.size} coefficients; expected 4, 5, 8, 12 or 14")
    baseline = None
    if data.get("baseline_m") is not None:
        baseline = number("baseline_m", data["baseline_m"])
        if not baseline > 0:
            raise DatasetError(f"{p}: baseline_m: {data['baseline_m']!r}; expected the stereo baseline in metres > 0 "
                               "(the right camera at +x), or leave it out for a mono camera")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    return Camera(K=K, width=w, height=h, dist=dist, baseline_m=baseline)


def check_camera_matches(img: np.ndarray, camera: Camera, image_path: Path, camera_source: str | Path) -> None:
    """Raise ``DatasetError`` blaming the camera file when the first image does not have its size."""
    h, w = img.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise DatasetError(f"{camera_source}: camera is {camera.width}x{camera.height}, but the images are {w}x{h} "
                           f"({image_path}); expected the camera file to describe these images")


def is_rotation(R: np.ndarray, tol: float = 1e-3) -> bool:
    """True when ``R`` (3, 3) is finite, orthonormal within ``tol`` and has determinant +1."""
    R = np.asarray(R, dtype=np.float64)
    return bool(R.shape == (3, 3) and np.all(np.isfinite(R)) and np.abs(R @ R.T - np.eye(3)).max() < tol
                and abs(np.linalg.det(R) - 1.0) < tol)


def natural_key(name: str) -> tuple:
    """Sort key putting ``img2.png`` before ``img10.png`` (digit runs compare as numbers)."""
    parts = re.split(r"(\d+)", name.lower())
    return tuple(int(p) if k % 2 else p for k, p in enumerate(parts))


def list_images(folder: Path, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> list[Path]:
    """Image files directly inside ``folder`` (by suffix, case-insensitive), in natural name order."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes]
    return sorted(files, key=lambda p: natural_key(p.name))


def read_times(path: Path) -> np.ndarray:
    """A timestamps file, one time in seconds per non-empty line (first field), as (N,) float64."""
    values = []
    for n, line in enumerate(read_text_file(path, "one timestamp in seconds per line").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values.append(float(line.split()[0]))
        except ValueError:
            raise DatasetError(f"{path}: line {n} is not a timestamp in seconds: {line.strip()[:60]!r}") from None
    return np.asarray(values, dtype=np.float64)


def pose_from_tum(tx: float, ty: float, tz: float, qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """One TUM-format pose (translation in metres, unit quaternion x y z w) as a (4, 4) float64 matrix."""
    return poses_from_tum_rows(np.array([[tx, ty, tz, qx, qy, qz, qw]], dtype=np.float64))[0]


def poses_from_tum_rows(rows: np.ndarray) -> np.ndarray:
    """(N, 7) rows ``tx ty tz qx qy qz qw`` (metres, quaternion xyzw, normalised here) -> (N, 4, 4) float64.

    Raises ``ValueError`` for a zero-norm quaternion.
    """
    from scipy.spatial.transform import Rotation

    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        T[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()
        T[:, :3, 3] = rows[:, :3]
    return T


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM-format trajectory file ``timestamp tx ty tz qx qy qz qw`` (``#`` comments).

    Returns ``t_s``: (N,) float64 seconds, strictly increasing, and ``T_world_x``: (N, 4, 4) float64,
    the pose of whatever frame the file describes. A repeated timestamp (the official TUM fr2/desk
    file has one) keeps its first pose with a warning; a decreasing one raises ``DatasetError``.
    """
    rows: list[list[float]] = []
    text = read_text_file(path, "a TUM trajectory 'timestamp tx ty tz qx qy qz qw'")
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        try:
            values = [float(f) for f in fields]
        except ValueError:
            values = []
        if len(values) != 8 or not np.all(np.isfinite(values)):
            raise DatasetError(f"{path}: line {n} is not 'timestamp tx ty tz qx qy qz qw' (8 numbers): {line[:80]!r}")
        if np.linalg.norm(values[4:8]) < 1e-9:
            raise DatasetError(f"{path}: line {n} has a zero quaternion")
        rows.append(values)
    if not rows:
        raise DatasetError(f"{path}: trajectory file has no poses; expected lines 'timestamp tx ty tz qx qy qz qw'")
    data = np.asarray(rows, dtype=np.float64)
    dup = np.nonzero(np.diff(data[:, 0]) == 0)[0]
    if dup.size:
        logger.warning("%s: %d repeated timestamp(s), keeping the first pose of each", path, dup.size)
        data = np.delete(data, dup + 1, axis=0)
    t = check_timestamps(data[:, 0], path)
    return t, poses_from_tum_rows(data[:, 1:])


def nearest_index(t_query: np.ndarray, t_ref: np.ndarray, max_dt_s: float) -> np.ndarray:
    """Index of the nearest reference time within ``max_dt_s`` for each query, else -1.

    t_query: (M,) float64 seconds. t_ref: (N,) float64 seconds, sorted. Returns (M,) int64.
    """
    t_query = np.asarray(t_query, dtype=np.float64).reshape(-1)
    if len(t_ref) == 0:
        return np.full(len(t_query), -1, dtype=np.int64)
    i1 = np.clip(np.searchsorted(t_ref, t_query), 0, len(t_ref) - 1)
    i0 = np.clip(i1 - 1, 0, len(t_ref) - 1)
    pick = np.where(np.abs(t_ref[i0] - t_query) <= np.abs(t_ref[i1] - t_query), i0, i1)
    return np.where(np.abs(t_ref[pick] - t_query) <= max_dt_s, pick, -1)


def interpolate_poses(
    t_query: np.ndarray, t_ref: np.ndarray, T_ref: np.ndarray, max_dt_s: float, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``t_query`` from a reference trajectory, interpolated where it brackets them.

    t_query: (M,) float64 seconds. t_ref: (N,) float64 seconds, strictly increasing. T_ref: (N, 4, 4)
    float64. A query between two reference samples at most ``max_gap_s`` apart gets the linear
    interpolation of the positions and the slerp of the rotations; any other query takes the nearest
    sample if it lies within ``max_dt_s``. Returns ``T``: (M, 4, 4) float64 (identity where invalid)
    and ``valid``: (M,) bool.
    """
    from scipy.spatial.transform import Rotation

    t_query = np.asarray(t_query, dtype=np.float64).reshape(-1)
    m, n = len(t_query), len(t_ref)
    T = np.tile(np.eye(4), (m, 1, 1))
    valid = np.zeros(m, dtype=bool)
    if m == 0 or n == 0:
        return T, valid
    i1 = np.searchsorted(t_ref, t_query, side="right")
    i0 = i1 - 1
    inside = (i0 >= 0) & (i1 < n)
    i0c, i1c = np.clip(i0, 0, n - 1), np.clip(i1, 0, n - 1)
    bracket = inside & (t_ref[i1c] - t_ref[i0c] <= max_gap_s)

    # Bracketed queries: lerp the position, slerp the rotation.
    if bracket.any():
        a, b = i0c[bracket], i1c[bracket]
        alpha = (t_query[bracket] - t_ref[a]) / (t_ref[b] - t_ref[a])
        r0 = Rotation.from_matrix(T_ref[a, :3, :3])
        rel = (r0.inv() * Rotation.from_matrix(T_ref[b, :3, :3])).as_rotvec()
        T[bracket, :3, :3] = (r0 * Rotation.from_rotvec(alpha[:, None] * rel)).as_matrix()
        T[bracket, :3, 3] = (1 - alpha)[:, None] * T_ref[a, :3, 3] + alpha[:, None] * T_ref[b, :3, 3]
        valid[bracket] = True

    # The rest (ends of the reference, gaps): the nearest sample, if close enough.
    rest = ~bracket
    if rest.any():
        d0 = np.where(i0[rest] >= 0, np.abs(t_query[rest] - t_ref[i0c[rest]]), np.inf)
        d1 = np.where(i1[rest] < n, np.abs(t_ref[i1c[rest]] - t_query[rest]), np.inf)
        nearest = np.where(d0 <= d1, i0c[rest], i1c[rest])
        ok = np.minimum(d0, d1) <= max_dt_s
        idx = np.nonzero(rest)[0][ok]
        T[idx] = T_ref[nearest[ok]]
        valid[idx] = True
    return T, valid
