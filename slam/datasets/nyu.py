"""NYU Depth V2 loader: raw Kinect captures, the labeled .mat file, or a plain folder of RGB images.

Kinect intrinsics and depth decoding follow the NYU toolbox (cs.nyu.edu/~silberman/datasets/
nyu_depth_v2.html, camera_params.m) and Open3D's ``CreateFromNYUFormat``. Raw depth is in the
depth camera's frame, NOT registered to the RGB image (the two Kinect cameras are about 2.5 cm
apart); the labeled set and the DenseDepth crops are registered and undistorted.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from slam.datasets.base import (
    Dataset,
    check_image_size,
    check_timestamps,
    list_images,
    load_camera_yaml,
    nearest_index,
    read_image_rgb,
    register_dataset,
)
from slam.errors import DatasetError
from slam.types import Camera, Frame

logger = logging.getLogger(__name__)

NYU_FPS = 30.0
"""Nominal Kinect frame rate, Hz, used for timestamps when the files carry none."""

NYU_K = np.array([[518.8579, 0.0, 325.5824], [0.0, 519.4696, 253.7362], [0.0, 0.0, 1.0]])
"""NYU Depth V2 RGB camera intrinsics (camera_params.m: fx_rgb, fy_rgb, cx_rgb, cy_rgb), 640x480."""

NYU_DIST = np.array([0.2016, -0.5354, 0.0018, -0.0003, 0.4973])
"""NYU RGB distortion (k1 k2 p1 p2 k3, OpenCV order) for the raw, not undistorted, images."""


def nyu_camera(raw: bool) -> Camera:
    """The NYU Kinect RGB camera, 640x480; with its distortion for raw frames, zeros otherwise."""
    return Camera(K=NYU_K.copy(), width=640, height=480, dist=NYU_DIST.copy() if raw else np.zeros(5))


def decode_nyu_depth(raw: np.ndarray) -> np.ndarray:
    """Raw Kinect disparity (H, W) uint16 (already byte-swapped) -> (H, W) float32 metres, 0 = invalid.

    depth_m = 351.3 / (1092.5 - raw); raw == 2047 (no return) and raw >= 1092.5 are invalid.
    """
    d = raw.astype(np.float64)
    with np.errstate(divide="ignore"):
        depth = 351.3 / (1092.5 - d)
    depth[(raw == 2047) | (d >= 1092.5) | ~(depth > 0)] = 0.0
    return depth.astype(np.float32)


def read_nyu_raw_depth(path: Path) -> np.ndarray:
    """Read a raw NYU ``d-*.pgm`` (16-bit words stored little-endian) as (H, W) float32 metres."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot read depth image (missing, empty or not an image file)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(f"{path}: depth image is {raw.dtype} with shape {raw.shape}; expected a 16-bit single-channel PGM")
    return decode_nyu_depth(raw.byteswap())


def _raw_stamp(path: Path) -> float:
    """Timestamp in seconds from a raw file name ``r-<seconds>-<counter>.ppm``."""
    parts = path.stem.split("-")
    try:
        return float(parts[1])
    except (IndexError, ValueError):
        raise DatasetError(f"{path}: file name is not '<r|d>-<timestamp>-<counter>'") from None


@register_dataset("nyu")
class NyuDepthV2(Dataset):
    """NYU Depth V2, in one of three forms chosen from PATH:

    - a raw capture folder with ``r-<t>-<n>.ppm`` RGB and ``d-<t>-<n>.pgm`` depth (each RGB
      frame gets the nearest depth frame within ``max_dt_s``), or one ``NYU_color.ppm`` /
      ``NYU_depth.pgm`` pair; camera with the published distortion;
    - the labeled ``nyu_depth_v2_labeled.mat`` file (needs h5py), registered depth in metres;
    - a folder of ``*.png``/``*.jpg`` RGB images (no depth), timestamps index / 30 Hz.

    Options: ``camera``: a camera YAML path instead of the published NYU Kinect intrinsics (which
    require 640x480 images). ``max_dt_s``: raw RGB-depth association tolerance, seconds.

    ``depth_m``: (H, W) float32 metres, 0 = invalid. No GT poses (``gt_poses`` is None).
    """

    def __init__(self, path: str | Path | None, sequence: str | None = None, *,
                 camera: str | Path | None = None, max_dt_s: float = 0.05):
        if path is None:
            raise DatasetError("no path given; expected an NYU raw folder, nyu_depth_v2_labeled.mat or an image folder")
        path = Path(path).expanduser()
        if not path.exists():
            raise DatasetError(f"{path}: no such file or folder; expected an NYU raw folder, nyu_depth_v2_labeled.mat or an image folder")
        self.sequence = sequence or path.stem
        self.has_stereo = False
        self.gt_poses = None
        self._rgb: list[Path] = []
        self._depth: list[Path] | None = None
        self._mat_path: Path | None = None
        self._h5 = None
        raw = False
        if path.is_file():
            if path.suffix.lower() != ".mat":
                raise DatasetError(f"{path}: not a .mat file; expected nyu_depth_v2_labeled.mat or a folder")
            n = self._open_mat(path)
            t = np.arange(n) / NYU_FPS
        elif list(path.glob("r-*.ppm")):
            raw = True
            t = self._index_raw(path, max_dt_s)
        elif (path / "NYU_color.ppm").is_file():
            raw = True
            self._rgb = [path / "NYU_color.ppm"]
            self._depth = [path / "NYU_depth.pgm"] if (path / "NYU_depth.pgm").is_file() else None
            t = np.zeros(1)
        else:
            self._rgb = list_images(path, (".png", ".jpg", ".jpeg"))
            if not self._rgb:
                raise DatasetError(f"{path}: no r-*.ppm, NYU_color.ppm, *.png or *.jpg images; expected an NYU folder")
            t = np.arange(len(self._rgb)) / NYU_FPS
        self.timestamps_s = check_timestamps(t, path)
        self.has_depth = self._depth is not None or self._mat_path is not None
        self.camera = nyu_camera(raw) if camera is None else load_camera_yaml(camera)
        logger.info("nyu %s: %d frames, depth %s", self.sequence, len(self), self.has_depth)

    def _index_raw(self, folder: Path, max_dt_s: float) -> np.ndarray:
        """Fill the RGB/depth file lists of a raw capture folder; returns (N,) float64 seconds."""
        rgb = sorted(folder.glob("r-*.ppm"), key=_raw_stamp)
        t_rgb = check_timestamps([_raw_stamp(p) for p in rgb], folder / "r-*.ppm")
        depth = sorted(folder.glob("d-*.pgm"), key=_raw_stamp)
        if not depth:
            logger.warning("%s: no d-*.pgm depth frames, loading RGB only", folder)
            self._rgb = rgb
            return t_rgb
        t_d = check_timestamps([_raw_stamp(p) for p in depth], folder / "d-*.pgm")
        pick = nearest_index(t_rgb, t_d, max_dt_s)
        ok = pick >= 0
        if not ok.any():
            raise DatasetError(f"{folder}: no d-*.pgm within {max_dt_s} s of any r-*.ppm frame")
        if not ok.all():
            logger.info("%s: %d RGB frames have no depth within %g s, dropped", folder, int((~ok).sum()), max_dt_s)
        self._rgb = [p for p, k in zip(rgb, ok) if k]
        self._depth = [depth[j] for j, k in zip(pick, ok) if k]
        return t_rgb[ok]

    def _open_mat(self, path: Path) -> int:
        """Open the labeled .mat (HDF5) lazily; returns the number of images."""
        h5 = self._h5file(path)
        if "images" not in h5 or "depths" not in h5:
            raise DatasetError(f"{path}: no 'images' and 'depths' datasets; expected nyu_depth_v2_labeled.mat")
        n = h5["images"].shape[0]
        if h5["depths"].shape[0] != n:
            raise DatasetError(f"{path}: {h5['depths'].shape[0]} depths for {n} images; expected one per image")
        self._mat_path = path
        return int(n)

    def _h5file(self, path: Path):
        if self._h5 is None:
            try:
                import h5py
            except ImportError:
                raise DatasetError(f"{path}: reading the labeled NYU .mat needs h5py (pip install h5py)") from None
            try:
                self._h5 = h5py.File(path, "r")
            except OSError as e:
                raise DatasetError(f"{path}: cannot open as MATLAB v7.3/HDF5 file ({e})") from None
        return self._h5

    def __len__(self) -> int:
        if self._mat_path is not None:
            return int(self._h5file(self._mat_path)["images"].shape[0])
        return len(self._rgb)

    def _load(self, i: int) -> Frame:
        t = float(self.timestamps_s[i])
        if self._mat_path is not None:
            # MATLAB stores column-major: images (N, 3, W, H), depths (N, W, H).
            h5 = self._h5file(self._mat_path)
            rgb = np.ascontiguousarray(np.asarray(h5["images"][i]).transpose(2, 1, 0)).astype(np.uint8)
            depth = np.ascontiguousarray(np.asarray(h5["depths"][i]).T).astype(np.float32)
            check_image_size(rgb, self.camera, self._mat_path)
            return Frame(index=i, timestamp_s=t, rgb=rgb, depth_m=depth)
        rgb = read_image_rgb(self._rgb[i])
        check_image_size(rgb, self.camera, self._rgb[i])
        depth = None
        if self._depth is not None:
            depth = read_nyu_raw_depth(self._depth[i])
            check_image_size(depth, self.camera, self._depth[i])
        return Frame(index=i, timestamp_s=t, rgb=rgb, depth_m=depth)
