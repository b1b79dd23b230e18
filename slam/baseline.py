"""Frame-to-frame PnP odometry: the plain baseline the frontend is measured against.

ORB matches to the previous frame (brute force, ratio test), the previous frame's depth lifts its
keypoints to 3D, PnP + RANSAC gives the motion. No local map, no refinement, no keyframes.
"""

from __future__ import annotations

import cv2
import numpy as np

from slam.features import FeatureConfig, Features, OrbExtractor, extract_features
from slam.geometry import inv_se3, rvec_tvec_to_T
from slam.types import Camera


class FrameToFrameOdometry:
    """Chains PnP + RANSAC between consecutive frames; a failed frame repeats the last motion."""

    def __init__(self, camera: Camera, features: FeatureConfig | None = None, reproj_px: float = 3.0):
        self.camera, self.reproj_px = camera, reproj_px
        self.extractor = OrbExtractor(features or FeatureConfig())
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._prev: Features | None = None
        self._T = np.eye(4)
        self._motion = np.eye(4)

    def track(self, rgb: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Pose T_world_cam (4, 4) float64 of this frame; the first frame is the world origin."""
        feats = extract_features(self.extractor, rgb, depth_m, self.camera)
        if self._prev is not None:
            motion = self._estimate(self._prev, feats)
            if motion is not None:
                self._motion = motion
            self._T = self._T @ self._motion
        self._prev = feats
        return self._T.copy()

    def _estimate(self, prev: Features, cur: Features) -> np.ndarray | None:
        knn = self._bf.knnMatch(prev.desc, cur.desc, k=2)
        pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
        pairs = [(i, j) for i, j in pairs if prev.depth_m[i] > 0]
        if len(pairs) < 6:
            return None
        i, j = np.array(pairs).T
        ok, rvec, tvec, inl = cv2.solvePnPRansac(prev.xyz_cam[i], cur.uv[j], self.camera.K, None,
                                                 reprojectionError=self.reproj_px, iterationsCount=100, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < 6:
            return None
        # PnP gives T_cur_prev; the motion of the camera is its inverse.
        return inv_se3(rvec_tvec_to_T(rvec, tvec))


