"""KITTI odometry loader: rectified gray or colour images, stereo pairs, times and GT poses.

Layout (as published on cvlibs.net/datasets/kitti/eval_odometry.php)::

    ROOT/sequences/XX/image_0/000000.png ...   left gray   (image_1: right gray)
    ROOT/sequences/XX/image_2/000000.png ...   left colour (image_3: right colour)
    ROOT/sequences/XX/calib.txt                P0..P3 (3x4 projection matrices), optional Tr
    ROOT/sequences/XX/times.txt                one timestamp per frame, seconds
    ROOT/poses/XX.txt                          optional GT, 3x4 row-major T_world_cam0 per line (world = cam0 at frame 0)

The images are rectified, so ``Camera.dist`` is zero. Every ``P<i>`` is ``K [I | t_i]`` in the
rectified frame of camera 0: a point ``X0`` in camera 0 is ``X_i = X0 + t_i`` in camera i, with
``t_i = K^-1 P_i[:, 3]`` (for KITTI ``P1[0, 3] = -fx * 0.54 m``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from slam.datasets.base import (
    Dataset,
    check_image_size,
    check_timestamps,
    is_rotation,
    read_image_rgb,
    read_text_file,
    read_times,
    register_dataset,
    require_dir,
)
from slam.errors import DatasetError
from slam.types import Camera, Frame

logger = logging.getLogger(__name__)


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """Parse a KITTI ``calib.txt`` into ``{"P0": (3, 4) float64, ..., "Tr": (3, 4) float64}``.

    Only the keys present are returned; each line must be ``KEY: 12 numbers``. Lines with other
    keys are ignored.
    """
    if not path.is_file():
        raise DatasetError(f"{path}: calibration file not found; expected lines 'P0: <12 numbers>' ...")
    calib: dict[str, np.ndarray] = {}
    for n, line in enumerate(read_text_file(path, "lines 'P0: <12 numbers>'").splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep:
            raise DatasetError(f"{path}: line {n} is not 'KEY: numbers': {line[:60]!r}")
        if key not in ("P0", "P1", "P2", "P3", "Tr"):
            continue
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            values = np.zeros(0)
        if values.size != 12 or not np.all(np.isfinite(values)):
            raise DatasetError(f"{path}: line {n} ({key}) must hold 12 numbers (3x4 row-major), got {rest.strip()[:60]!r}")
        calib[key] = values.reshape(3, 4)
    return calib


def read_kitti_poses(path: Path) -> np.ndarray:
    """Read a KITTI pose file (one 3x4 row-major matrix per line) as (N, 4, 4) float64.

    Every line must be finite and its left 3x3 a rotation (orthonormal, determinant +1).
    """
    rows = []
    for n, line in enumerate(read_text_file(path, "one 3x4 row-major pose per line").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            values = []
        if len(values) != 12 or not np.all(np.isfinite(values)):
            raise DatasetError(f"{path}: line {n} must hold 12 numbers, all finite (a 3x4 row-major pose), got {line.strip()[:60]!r}")
        if not is_rotation(np.asarray(values).reshape(3, 4)[:, :3]):
            raise DatasetError(f"{path}: line {n} is not a rigid pose: its left 3x3 is not a rotation (orthonormal, det +1)")
        rows.append(values)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        T[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return T


def _offset(P: np.ndarray, K: np.ndarray) -> np.ndarray:
    """t_i = K^-1 P_i[:, 3]: (3,) metres, camera i's origin offset so that X_i = X0 + t_i."""
    return np.linalg.solve(K, P[:, 3])


@register_dataset("kitti")
class KittiOdometry(Dataset):
    """KITTI odometry sequence (rectified images, 10 Hz).

    PATH is the dataset root holding ``sequences/XX`` (``sequence="07"``; may be left out when only
    one sequence is there) or a sequence folder itself (GT then read from ``../../poses/XX.txt``).

    Options: ``color``: use ``image_2``/``image_3`` (colour) instead of ``image_0``/``image_1``
    (gray); falls back to whichever left folder exists.

    ``camera``: K from P0 (gray) or P2 (colour), size from the first image, dist zeros;
    ``baseline_m`` from the right camera's P (P1 or P3) when its folder exists with the same
    frames. ``gt_poses``: (N, 4, 4) float64 ``T_world_cam`` of the left camera used, world = camera 0
    at frame 0 (for colour, camera 0's GT composed with ``T_cam0_cam2``), or None without a pose file.
    """

    def __init__(self, path: str | Path | None, sequence: str | None = None, *, color: bool = False):
        path = require_dir(path, "a KITTI odometry root with sequences/XX or a sequences/XX folder")
        seq_dir, poses_path = self._locate(path, sequence)
        self.sequence = seq_dir.name

        # Left/right image folders: the requested kind, else the other one.
        kinds = {False: ("image_0", "image_1", "P0", "P1"), True: ("image_2", "image_3", "P2", "P3")}
        use_color = color
        if not (seq_dir / kinds[use_color][0]).is_dir():
            if (seq_dir / kinds[not use_color][0]).is_dir():
                logger.warning("%s: no %s folder, using %s", seq_dir, kinds[use_color][0], kinds[not use_color][0])
                use_color = not use_color
            else:
                raise DatasetError(f"{seq_dir}: no image_0 or image_2 folder; expected KITTI odometry images")
        left_name, right_name, p_left, p_right = kinds[use_color]
        self.color = use_color
        self._left = sorted((seq_dir / left_name).glob("*.png"))
        if not self._left:
            raise DatasetError(f"{seq_dir / left_name}: no .png images")

        # Calibration: K from the left P; stereo when the right folder matches the left one.
        calib_path = seq_dir / "calib.txt"
        calib = read_kitti_calib(calib_path)
        if p_left not in calib:
            raise DatasetError(f"{calib_path}: no {p_left} line; expected 'P{p_left[1]}: <12 numbers>' for {left_name}")
        K = calib[p_left][:, :3].copy()
        if K[2, 2] == 0 or not np.all(np.isfinite(K / K[2, 2])):
            raise DatasetError(f"{calib_path}: {p_left} is not a projection matrix (its [2, 2] is 0); expected 'fx 0 cx tx 0 fy cy ty 0 0 1 tz'")
        K /= K[2, 2]
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise DatasetError(f"{calib_path}: {p_left} has focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g}; expected both > 0 pixels")
        t_left = _offset(calib[p_left], K)
        self._right: list[Path] | None = None
        baseline = None
        right_dir = seq_dir / right_name
        if right_dir.is_dir():
            right = [right_dir / p.name for p in self._left]
            if p_right not in calib:
                logger.warning("%s: no %s line, ignoring %s", calib_path, p_right, right_dir)
            elif not all(p.is_file() for p in right) or len(list(right_dir.glob("*.png"))) != len(self._left):
                logger.warning("%s: does not hold the same frames as %s, loading mono", right_dir, left_name)
            else:
                baseline = float(-(_offset(calib[p_right], K)[0] - t_left[0]))
                if baseline <= 0:
                    raise DatasetError(f"{calib_path}: {p_right} puts the right camera at x={baseline:.3f} m; expected > 0 "
                                       f"({p_right}[0, 3] = -fx * baseline, negative)")
                self._right = right
        self.has_stereo = self._right is not None
        self.has_depth = False

        first = read_image_rgb(self._left[0])
        h, w = first.shape[:2]
        self.camera = Camera(K=K, width=w, height=h, dist=np.zeros(5), baseline_m=baseline)

        # Timestamps: times.txt, else the nominal 10 Hz.
        times_path = seq_dir / "times.txt"
        if times_path.is_file():
            t = read_times(times_path)
            if len(t) != len(self._left):
                raise DatasetError(f"{times_path}: {len(t)} timestamps for {len(self._left)} images in {left_name}; expected one per image")
        else:
            logger.warning("%s: not found, assuming 10 Hz", times_path)
            t = np.arange(len(self._left)) / 10.0
        self.timestamps_s = check_timestamps(t, times_path)

        # GT: camera-0 poses; the colour camera is offset by t2 (X2 = X0 + t2).
        self.gt_poses = None
        if poses_path is not None and poses_path.is_file():
            T = read_kitti_poses(poses_path)
            if len(T) != len(self._left):
                raise DatasetError(f"{poses_path}: {len(T)} poses for {len(self._left)} images in {left_name}; expected one per image")
            T_cam0_cam = np.eye(4)
            T_cam0_cam[:3, 3] = -t_left
            self.gt_poses = T @ T_cam0_cam
        logger.info("kitti %s: %d frames, %s%s", self.sequence, len(self), left_name, " + " + right_name if self.has_stereo else "")

    @staticmethod
    def _locate(path: Path, sequence: str | None) -> tuple[Path, Path | None]:
        """(sequence folder, GT pose file path or None) for a root or a sequence folder."""
        if sequence is not None and sequence.isdigit() and len(sequence) < 2:
            sequence = sequence.zfill(2)
        seqs_dir = path / "sequences"
        if seqs_dir.is_dir():
            found = sorted(p.name for p in seqs_dir.iterdir() if p.is_dir())
            if sequence is None:
                if len(found) != 1:
                    listed = ", ".join(found) if found else "none"
                    raise DatasetError(f"{seqs_dir}: pass a sequence; found {listed}")
                sequence = found[0]
            if sequence not in found:
                raise DatasetError(f"{seqs_dir / sequence}: no such sequence; found {', '.join(found) or 'none'}")
            return seqs_dir / sequence, path / "poses" / f"{sequence}.txt"
        if any((path / d).is_dir() for d in ("image_0", "image_2")):
            if sequence is not None and sequence != path.name:
                raise DatasetError(f"{path}: is sequence folder {path.name!r}, but sequence {sequence!r} was asked for")
            return path, path.parent.parent / "poses" / f"{path.name}.txt"
        raise DatasetError(f"{path}: no sequences/ or image_0/ folder; expected a KITTI odometry root or sequence folder")

    def __len__(self) -> int:
        return len(self._left)

    def _load(self, i: int) -> Frame:
        rgb = read_image_rgb(self._left[i])
        check_image_size(rgb, self.camera, self._left[i])
        right = None
        if self._right is not None:
            right = read_image_rgb(self._right[i])
            check_image_size(right, self.camera, self._right[i])
        T = None if self.gt_poses is None else self.gt_poses[i].copy()
        return Frame(index=i, timestamp_s=float(self.timestamps_s[i]), rgb=rgb, T_world_cam=T, rgb_right=right)
