"""TUM RGB-D loader: rgb.txt / depth.txt / groundtruth.txt folders (vision.in.tum.de/data/datasets/rgbd-dataset).

Depth PNGs are 16-bit, 5000 units per metre, already registered to the RGB camera. The images
are NOT undistorted, so the presets keep TUM's published distortion coefficients in ``Camera.dist``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from slam.datasets.base import (
    Dataset,
    check_camera_matches,
    check_image_size,
    check_timestamps,
    interpolate_poses,
    load_camera_yaml,
    nearest_index,
    read_image_rgb,
    read_text_file,
    read_tum_trajectory,
    register_dataset,
    require_dir,
)
from slam.errors import DatasetError
from slam.types import Camera, Frame

logger = logging.getLogger(__name__)

TUM_DEPTH_FACTOR = 5000.0
"""Raw depth units per metre in TUM depth PNGs (16-bit)."""

# Published TUM RGB-D intrinsics (fx, fy, cx, cy) and OpenCV distortion (k1 k2 p1 p2 k3), 640x480.
TUM_INTRINSICS: dict[str, tuple[tuple[float, float, float, float], tuple[float, ...]]] = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
    "default": ((525.0, 525.0, 319.5, 239.5), (0.0, 0.0, 0.0, 0.0, 0.0)),
}


def tum_camera(name: str) -> Camera:
    """The published TUM camera ``name`` ("fr1", "fr2", "fr3" or "default"), 640x480, pixels."""
    (fx, fy, cx, cy), dist = TUM_INTRINSICS[name]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    return Camera(K=K, width=640, height=480, dist=np.asarray(dist, dtype=np.float64))


def read_tum_depth(path: Path, factor: float = TUM_DEPTH_FACTOR) -> np.ndarray:
    """Read a 16-bit TUM depth PNG as (H, W) float32 metres (raw / ``factor``), 0 = invalid."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot read depth image (missing, empty or not an image file)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(f"{path}: depth image is {raw.dtype} with shape {raw.shape}; expected 16-bit single-channel PNG")
    return (raw.astype(np.float32) / np.float32(factor)).astype(np.float32)


def read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """Read ``rgb.txt``/``depth.txt``: lines ``timestamp relative/path`` (``#`` comments).

    Returns (N,) float64 seconds (strictly increasing) and the N relative paths.
    """
    times: list[float] = []
    names: list[str] = []
    for n, line in enumerate(read_text_file(path, "lines 'timestamp filename'").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        try:
            t = float(fields[0])
        except ValueError:
            t = float("nan")
        if len(fields) < 2 or not np.isfinite(t):
            raise DatasetError(f"{path}: line {n} is not 'timestamp filename': {line[:80]!r}")
        times.append(t)
        names.append(fields[1])
    if not names:
        raise DatasetError(f"{path}: lists no images; expected lines 'timestamp filename'")
    return check_timestamps(np.asarray(times), path), names


def guess_tum_camera(folder: Path) -> str:
    """Camera preset from a folder name like ``rgbd_dataset_freiburg2_desk``; "default" if none."""
    m = re.search(r"freiburg([123])", folder.resolve().name.lower())
    return f"fr{m.group(1)}" if m else "default"


@register_dataset("tum")
class TumRgbd(Dataset):
    """TUM RGB-D sequence folder (30 Hz RGB, registered 16-bit depth, motion-capture GT).

    PATH holds ``rgb.txt`` (or PATH/SEQUENCE does). Frames are the RGB images with a depth image
    within ``max_dt_s`` (all RGB images when there is no ``depth.txt``).

    Options: ``camera``: "fr1", "fr2", "fr3", "default" (TUM's published intrinsics, see
    ``TUM_INTRINSICS``) or a camera YAML path; guessed from a "freiburgN" folder name when left out.
    ``max_dt_s``: RGB-depth association tolerance, seconds.
    ``gt_max_gap_s``: largest gap between two GT samples that is interpolated over, seconds.

    ``gt_poses``: (N, 4, 4) float64 ``T_world_cam`` from ``groundtruth.txt`` (interpolated to the RGB
    timestamps; frames outside the GT are dropped with a warning), or None without that file.
    ``depth_m``: (H, W) float32 metres, raw / 5000, 0 = invalid.
    """

    def __init__(
        self,
        path: str | Path | None,
        sequence: str | None = None,
        *,
        camera: str | None = None,
        max_dt_s: float = 0.02,
        gt_max_gap_s: float = 0.1,
    ):
        root = require_dir(path, "a TUM RGB-D sequence folder with rgb.txt")
        for key, v in (("max_dt_s", max_dt_s), ("gt_max_gap_s", gt_max_gap_s)):
            if not 0 <= v < float("inf"):
                raise DatasetError(f"tum: option {key}={v}; expected seconds >= 0")
        if sequence is not None and (root / sequence / "rgb.txt").is_file():
            root = root / sequence
        self.root = root
        self.sequence = root.name
        rgb_txt = root / "rgb.txt"
        if not rgb_txt.is_file():
            raise DatasetError(f"{rgb_txt}: not found; expected a TUM RGB-D folder with rgb.txt (lines 'timestamp rgb/<t>.png')")
        t_rgb, rgb_names = read_tum_list(rgb_txt)
        keep = np.ones(len(t_rgb), dtype=bool)

        # Depth: the nearest depth image per RGB image; RGB images without one are dropped.
        depth_txt = root / "depth.txt"
        depth_idx = None
        depth_names: list[str] = []
        if depth_txt.is_file():
            t_depth, depth_names = read_tum_list(depth_txt)
            depth_idx = nearest_index(t_rgb, t_depth, max_dt_s)
            keep &= depth_idx >= 0
            if not keep.any():
                raise DatasetError(f"{depth_txt}: no depth timestamp within {max_dt_s} s of any rgb.txt timestamp")
            if not keep.all():
                logger.info("%s: %d RGB images have no depth within %g s, dropped", root, int((~keep).sum()), max_dt_s)

        # GT: interpolated at the RGB timestamps; frames outside the GT are dropped.
        gt_txt = root / "groundtruth.txt"
        T_gt = None
        if gt_txt.is_file():
            t_gt, T_ref = read_tum_trajectory(gt_txt)
            T_gt, has_gt = interpolate_poses(t_rgb, t_gt, T_ref, max_dt_s=max_dt_s, max_gap_s=gt_max_gap_s)
            dropped = keep & ~has_gt
            keep &= has_gt
            if not keep.any():
                raise DatasetError(f"{gt_txt}: no GT pose near any frame of {rgb_txt} (GT spans {t_gt[0]:.3f}..{t_gt[-1]:.3f} s)")
            if dropped.any():
                logger.warning("%s: %d frames have no GT pose within the GT time range, dropped", root, int(dropped.sum()))

        sel = np.nonzero(keep)[0]
        self.timestamps_s = check_timestamps(t_rgb[sel], rgb_txt)
        self._rgb = [root / rgb_names[k] for k in sel]
        self._depth = None if depth_idx is None else [root / depth_names[depth_idx[k]] for k in sel]
        self.gt_poses = None if T_gt is None else T_gt[sel]
        self.has_depth = self._depth is not None
        self.has_stereo = False

        # Camera: a preset by name, else a YAML path; guessed from the folder name.
        name = camera if camera is not None else guess_tum_camera(root)
        if name in TUM_INTRINSICS:
            self.camera = tum_camera(name)
        else:
            cam_path = Path(name)
            if cam_path.suffix.lower() not in (".yaml", ".yml") and not cam_path.exists():
                raise DatasetError(f"unknown TUM camera {name!r}; expected one of {', '.join(TUM_INTRINSICS)} or a camera YAML path")
            self.camera = load_camera_yaml(cam_path)
        source = f"TUM camera preset {name!r}" if name in TUM_INTRINSICS else cam_path
        check_camera_matches(read_image_rgb(self._rgb[0]), self.camera, self._rgb[0], source)
        logger.info("tum %s: %d frames, camera %s, depth %s, GT %s", self.sequence, len(self), name, self.has_depth, T_gt is not None)

    def __len__(self) -> int:
        return len(self._rgb)

    def _load(self, i: int) -> Frame:
        rgb = read_image_rgb(self._rgb[i])
        check_image_size(rgb, self.camera, self._rgb[i])
        depth = None
        if self._depth is not None:
            depth = read_tum_depth(self._depth[i])
            check_image_size(depth, self.camera, self._depth[i])
        T = None if self.gt_poses is None else self.gt_poses[i].copy()
        return Frame(index=i, timestamp_s=float(self.timestamps_s[i]), rgb=rgb, depth_m=depth, T_world_cam=T)
