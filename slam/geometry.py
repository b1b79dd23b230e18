"""Small rigid-body helpers on 4x4 float64 poses."""

from __future__ import annotations

import cv2
import numpy as np


def inv_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4) float64."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points (N, 3) -> (N, 3)."""
    return pts @ T[:3, :3].T + T[:3, 3]


def rvec_tvec_to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV (rvec, tvec) of ``T_cam_world`` to a 4x4 matrix."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def T_to_rvec_tvec(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4x4 ``T_cam_world`` to OpenCV (rvec (3, 1), tvec (3, 1))."""
    return cv2.Rodrigues(T[:3, :3])[0], T[:3, 3].reshape(3, 1).copy()


def project(K: np.ndarray, T_cam_world: np.ndarray, xyz_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) -> (uv (N, 2) float64 pixels, z (N,) metres in the camera)."""
    p = transform(T_cam_world, xyz_world)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)
    return uv, z


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix (3, 3) in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
