"""EuRoC MAV loader (ASL layout): stereo gray cameras rectified here, body-frame GT moved to the camera.

Layout (projects.asl.ethz.ch/datasets/doku.php?id=kmavvisualinertialdatasets)::

    PATH/mav0/cam0/data.csv        "#timestamp [ns],filename"
    PATH/mav0/cam0/data/<ns>.png   752x480 gray
    PATH/mav0/cam0/sensor.yaml     intrinsics [fu, fv, cu, cv], radial-tangential distortion, T_BS
    PATH/mav0/cam1/...             the same for the right camera
    PATH/mav0/state_groundtruth_estimate0/data.csv   timestamp ns, p_RS_R xyz, q_RS wxyz, ...

``T_BS`` is ``T_body_cam``. GT poses are ``T_world_body``; the camera pose is
``T_world_cam0 = T_world_body @ T_body_cam0``, and for the rectified left camera
``T_world_rect = T_world_cam0 @ [R1^T | 0]`` (``cv2.stereoRectify``'s R1: ``X_rect = R1 X_cam0``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from slam.datasets.base import (
    Dataset,
    check_image_size,
    check_timestamps,
    interpolate_poses,
    is_rotation,
    poses_from_tum_rows,
    read_image_rgb,
    read_text_file,
    read_tum_trajectory,
    register_dataset,
    require_dir,
)
from slam.errors import DatasetError
from slam.types import Camera, Frame

logger = logging.getLogger(__name__)


def read_sensor_yaml(path: Path) -> tuple[Camera, np.ndarray]:
    """Read an ASL camera ``sensor.yaml`` (``%YAML:1.0`` header allowed).

    Returns the raw (distorted) ``Camera`` and ``T_body_cam``: (4, 4) float64 (the file's ``T_BS``).
    """
    import yaml

    if not path.is_file():
        raise DatasetError(f"{path}: camera sensor file not found; expected intrinsics, distortion_coefficients, resolution, T_BS")
    lines = read_text_file(path, "an ASL sensor.yaml").splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines = lines[1:]
    try:
        data = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as e:
        raise DatasetError(f"{path}: does not parse as YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a mapping with intrinsics, distortion_coefficients, resolution, T_BS")
    model = data.get("camera_model", "pinhole")
    dist_model = data.get("distortion_model", "radial-tangential")
    if model != "pinhole" or dist_model not in ("radial-tangential", "radtan"):
        raise DatasetError(f"{path}: camera_model {model!r} / distortion_model {dist_model!r}; expected pinhole / radial-tangential")
    try:
        fu, fv, cu, cv = (float(v) for v in data["intrinsics"])
        dist = np.asarray(data.get("distortion_coefficients") or [0, 0, 0, 0], dtype=np.float64).reshape(-1)
        w, h = (int(v) for v in data["resolution"])
        T_bs = np.asarray(data["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{path}: bad or missing camera entry ({type(e).__name__}: {e}); expected intrinsics [fu, fv, cu, cv], "
                           "distortion_coefficients [k1, k2, p1, p2], resolution [w, h], T_BS {rows: 4, cols: 4, data: [16]}") from None
    if dist.size not in (4, 5):
        raise DatasetError(f"{path}: distortion_coefficients has {dist.size} values; expected 4 (k1 k2 p1 p2) or 5")
    if not (fu > 0 and fv > 0 and w > 0 and h > 0 and np.all(np.isfinite([fu, fv, cu, cv])) and np.all(np.isfinite(dist))):
        raise DatasetError(f"{path}: intrinsics {[fu, fv, cu, cv]} / resolution {[w, h]}; expected finite fu, fv > 0 and a positive size")
    if not (np.all(np.isfinite(T_bs)) and is_rotation(T_bs[:3, :3])):
        raise DatasetError(f"{path}: T_BS is not a rigid transform (its top-left 3x3 must be a rotation)")
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]], dtype=np.float64)
    return Camera(K=K, width=w, height=h, dist=dist), T_bs


def read_asl_csv(path: Path) -> tuple[np.ndarray, list[str]]:
    """Read a camera ``data.csv`` (``timestamp_ns,filename``) as (N,) int64 ns and N file names."""
    if not path.is_file():
        raise DatasetError(f"{path}: not found; expected '#timestamp [ns],filename' lines")
    stamps: list[int] = []
    names: list[str] = []
    for n, line in enumerate(read_text_file(path, "'#timestamp [ns],filename' lines").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        try:
            stamp = int(fields[0])
        except ValueError:
            stamp = -1
        if len(fields) < 2 or stamp < 0:
            raise DatasetError(f"{path}: line {n} is not 'timestamp_ns,filename': {line[:80]!r}")
        stamps.append(stamp)
        names.append(fields[1])
    if not names:
        raise DatasetError(f"{path}: lists no images")
    ns = np.asarray(stamps, dtype=np.int64)
    check_timestamps(ns.astype(np.float64), path)
    return ns, names


def read_asl_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``state_groundtruth_estimate0/data.csv``: (N,) float64 seconds, (N, 4, 4) ``T_world_body``."""
    try:
        data = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except ValueError as e:
        raise DatasetError(f"{path}: does not parse as comma-separated numbers ({e})") from None
    if data.shape[0] == 0 or data.shape[1] < 8:
        raise DatasetError(f"{path}: has {data.shape[1]} columns; expected timestamp, p_RS_R x y z, q_RS w x y z, ...")
    t = check_timestamps(data[:, 0] * 1e-9, path)
    xyz_quat_xyzw = np.concatenate([data[:, 1:4], data[:, 5:8], data[:, 4:5]], axis=1)
    return t, poses_from_tum_rows(xyz_quat_xyzw)


@register_dataset("euroc")
class Euroc(Dataset):
    """EuRoC MAV / ASL sequence: 20 Hz gray stereo, Vicon or Leica GT.

    PATH is the folder holding ``mav0/`` (or ``mav0`` itself, or PATH/SEQUENCE holds ``mav0``).

    Options: ``rectify``: stereo-rectify (or, mono, undistort) the images with OpenCV; when False
    the raw cam0 images are returned with their radial-tangential ``dist`` (mono only).
    ``stereo``: also return the rectified cam1 image (needs ``rectify``).
    ``gt_file``: a TUM-format body trajectory to use instead of the ASL ground truth; by default
    ``mav0/state_groundtruth_estimate0/data.csv``, else ``groundtruth_tum.txt`` beside or above ``mav0``.
    ``max_dt_s``: GT association tolerance at the trajectory ends, seconds.

    ``camera``: the rectified left camera (P1 of ``cv2.stereoRectify`` with alpha=0, dist zeros,
    ``baseline_m`` = |Tx|), the undistorted cam0 (same K, mono with ``rectify``) or the raw cam0. ``gt_poses``: (N, 4, 4) float64 ``T_world_cam`` of that
    camera (frames outside the GT are dropped with a warning), or None without GT.
    """

    def __init__(
        self,
        path: str | Path | None,
        sequence: str | None = None,
        *,
        rectify: bool = True,
        stereo: bool = True,
        gt_file: str | Path | None = None,
        max_dt_s: float = 0.01,
    ):
        import cv2

        path = require_dir(path, "an EuRoC/ASL folder with mav0/")
        if sequence is not None and (path / sequence / "mav0").is_dir():
            path = path / sequence
        mav0 = path if path.name == "mav0" else path / "mav0"
        if not mav0.is_dir():
            raise DatasetError(f"{mav0}: no such folder; expected the ASL layout mav0/cam0/data.csv")
        root = mav0.parent
        self.sequence = root.name

        cam0, T_b_c0 = read_sensor_yaml(mav0 / "cam0" / "sensor.yaml")
        ns0, names0 = read_asl_csv(mav0 / "cam0" / "data.csv")
        use_stereo = stereo and rectify and (mav0 / "cam1").is_dir()
        self._raw_cams = [cam0]

        # Pair cam0 and cam1 frames by identical timestamp.
        files1: list[Path] | None = None
        if use_stereo:
            cam1, T_b_c1 = read_sensor_yaml(mav0 / "cam1" / "sensor.yaml")
            if (cam1.width, cam1.height) != (cam0.width, cam0.height):
                raise DatasetError(f"{mav0 / 'cam1' / 'sensor.yaml'}: resolution {cam1.width}x{cam1.height} differs from cam0's {cam0.width}x{cam0.height}")
            ns1, names1 = read_asl_csv(mav0 / "cam1" / "data.csv")
            by_stamp = dict(zip(ns1.tolist(), names1))
            paired = [k for k, s in enumerate(ns0.tolist()) if s in by_stamp]
            if not paired:
                raise DatasetError(f"{mav0 / 'cam1' / 'data.csv'}: no timestamp equal to one in cam0/data.csv; expected synchronised stereo")
            if len(paired) < len(ns0):
                logger.warning("%s: %d cam0 frames have no cam1 frame, dropped", mav0, len(ns0) - len(paired))
            files1 = [mav0 / "cam1" / "data" / by_stamp[int(ns0[k])] for k in paired]
            ns0, names0 = ns0[paired], [names0[k] for k in paired]
            self._raw_cams.append(cam1)
        files0 = [mav0 / "cam0" / "data" / n for n in names0]
        for files in (files0, files1 or []):
            missing = [f for f in files if not f.is_file()]
            if missing:
                raise DatasetError(f"{missing[0]}: listed in {missing[0].parent.parent / 'data.csv'} but not found ({len(missing)} missing)")

        # Rectification maps and the camera the frames are returned in.
        size = (cam0.width, cam0.height)
        T_c0_rect = np.eye(4)
        self._maps: list[tuple[np.ndarray, np.ndarray]] | None = None
        if use_stereo:
            T_c1_c0 = np.linalg.inv(T_b_c1) @ T_b_c0
            R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
                cam0.K, cam0.dist, cam1.K, cam1.dist, size, T_c1_c0[:3, :3].copy(), T_c1_c0[:3, 3].reshape(3, 1).copy(),
                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
            baseline = float(-P2[0, 3] / P2[0, 0])
            self._maps = [
                cv2.initUndistortRectifyMap(cam0.K, cam0.dist, R1, P1, size, cv2.CV_32FC1),
                cv2.initUndistortRectifyMap(cam1.K, cam1.dist, R2, P2, size, cv2.CV_32FC1),
            ]
            self.camera = Camera(K=P1[:3, :3].copy(), width=cam0.width, height=cam0.height, dist=np.zeros(5), baseline_m=abs(baseline))
            T_c0_rect[:3, :3] = R1.T
        elif rectify:
            # Undistort to the same K: the image centre keeps its scale, the widest corners are cut.
            self._maps = [cv2.initUndistortRectifyMap(cam0.K, cam0.dist, np.eye(3), cam0.K, size, cv2.CV_32FC1)]
            self.camera = Camera(K=cam0.K.copy(), width=cam0.width, height=cam0.height, dist=np.zeros(5))
        else:
            self.camera = cam0
        self.has_stereo = use_stereo
        self.has_depth = False

        # GT: body poses interpolated at the image times, moved to the (rectified) left camera.
        t = check_timestamps(ns0.astype(np.float64) * 1e-9, mav0 / "cam0" / "data.csv")
        self.gt_poses = None
        self.gt_source: Path | None = None
        gt_path = self._find_gt(mav0, gt_file)
        if gt_path is not None:
            if gt_path.suffix == ".csv":
                t_gt, T_w_b = read_asl_groundtruth(gt_path)
            else:
                t_gt, T_w_b = read_tum_trajectory(gt_path)
            T_gt, ok = interpolate_poses(t, t_gt, T_w_b, max_dt_s=max_dt_s, max_gap_s=0.1)
            if not ok.any():
                raise DatasetError(f"{gt_path}: no GT pose near any image time ({t[0]:.3f}..{t[-1]:.3f} s); GT spans {t_gt[0]:.3f}..{t_gt[-1]:.3f} s")
            if not ok.all():
                logger.warning("%s: %d frames have no GT pose within the GT time range, dropped", root, int((~ok).sum()))
            t, T_gt = t[ok], T_gt[ok]
            files0 = [f for f, k in zip(files0, ok) if k]
            files1 = None if files1 is None else [f for f, k in zip(files1, ok) if k]
            self.gt_poses = T_gt @ T_b_c0 @ T_c0_rect
            self.gt_source = gt_path
        self.timestamps_s = t
        self._files0, self._files1 = files0, files1
        logger.info("euroc %s: %d frames, %s, GT %s", self.sequence, len(self), "stereo" if use_stereo else "mono", gt_path)

    @staticmethod
    def _find_gt(mav0: Path, gt_file: str | Path | None) -> Path | None:
        """The GT file to use: the option, the ASL csv, or groundtruth_tum.txt beside/above mav0."""
        if gt_file is not None:
            p = Path(gt_file).expanduser()
            if not p.is_file():
                raise DatasetError(f"{p}: GT file not found; expected a TUM-format trajectory 'timestamp tx ty tz qx qy qz qw'")
            return p
        for p in (mav0 / "state_groundtruth_estimate0" / "data.csv", mav0.parent / "groundtruth_tum.txt",
                  mav0.parent.parent / "groundtruth_tum.txt"):
            if p.is_file():
                return p
        return None

    def __len__(self) -> int:
        return len(self._files0)

    def _read(self, path: Path, cam: int) -> np.ndarray:
        import cv2

        img = read_image_rgb(path)
        check_image_size(img, self._raw_cams[cam], path)
        if self._maps is not None:
            img = cv2.remap(img, *self._maps[cam], interpolation=cv2.INTER_LINEAR)
        return img

    def _load(self, i: int) -> Frame:
        rgb = self._read(self._files0[i], 0)
        right = None if self._files1 is None else self._read(self._files1[i], 1)
        T = None if self.gt_poses is None else self.gt_poses[i].copy()
        return Frame(index=i, timestamp_s=float(self.timestamps_s[i]), rgb=rgb, T_world_cam=T, rgb_right=right)
