"""Core value types shared by every part of semslam: the camera and one frame.

Poses are 4x4 float64 ``T_<to>_<from>``; ``T_world_cam`` maps camera points into the world.
Images are ``rgb: uint8 (H, W, 3)``; depth is ``depth_m: float32 (H, W)`` with 0 meaning invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A pinhole camera, optionally one of a rectified stereo pair.

    K: (3, 3) float64, pixels. dist: (k,) float64 OpenCV distortion coefficients (zeros when the
    images are already undistorted/rectified). baseline_m: stereo baseline in metres, right camera
    at +x of the left one, or None for a monocular camera.
    """

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    baseline_m: float | None = None

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def scaled(self, s: float) -> "Camera":
        """The same camera for images resized by factor ``s``."""
        K = self.K.copy()
        K[:2] *= s
        return Camera(K, int(round(self.width * s)), int(round(self.height * s)), self.dist, self.baseline_m)


@dataclass
class Frame:
    """One image of a sequence and what the dataset knows about it.

    rgb: (H, W, 3) uint8. depth_m: (H, W) float32 metres, 0 = invalid, or None.
    T_world_cam: (4, 4) float64 ground-truth pose, or None. rgb_right: (H, W, 3) uint8 rectified
    right image of a stereo pair, or None. annotations: dataset-specific extras (the synthetic scene
    puts ``boxes_xyxy`` (K, 4), ``labels`` (K,) names, ``instance_ids`` (K,) and ``instance_mask``
    (H, W) int32 here).
    """

    index: int
    timestamp_s: float
    rgb: np.ndarray
    depth_m: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None
    rgb_right: np.ndarray | None = None
    annotations: dict[str, Any] | None = None
