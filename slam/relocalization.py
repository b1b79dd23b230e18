"""Relocalisation against every keyframe of the map: place recognition, descriptor matching, PnP RANSAC.

ORB-SLAM2's ``Tracking::Relocalization`` (Mur-Artal & Tardos 2017, Sec. III; ORB-SLAM 2015,
Sec. V-D) in our terms: when tracking has no pose (a loaded map, a lost frame), the place
database (``PlaceMemory``) proposes the keyframes that look most like the frame; for each, the
frame's ORB descriptors are matched to the descriptors of the keypoints through which the
keyframe observes map points, and EPnP + RANSAC on those 3D-2D pairs gives a pose hypothesis.
The frontend then confirms a hypothesis by tracking the candidate's covisibility window from it
(projection matching, refinement, its usual inlier count), so the relocalised pose is as good as
a tracked one. Without a place database every keyframe is a candidate, best match count first.

No I/O; the frontend calls ``hypotheses`` (``Frontend.relocalizer``).
"""

from __future__ import annotations

import logging
from typing import Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from slam.features import Features
from slam.geometry import inv_se3
from slam.map import Keyframe, MapPoints
from slam.place_memory import PlaceMemory
from slam.registration import match_descriptors, pnp_ransac
from slam.types import Camera

log = logging.getLogger(__name__)


class RelocalizationConfig(BaseModel):
    """Global relocalisation (place recognition + PnP RANSAC against all keyframes)."""

    model_config = ConfigDict(extra="forbid")

    n_candidates: int = Field(5, ge=1)
    """Keyframes proposed by the place database that are tried, best score first."""
    max_keyframes_without_places: int = Field(50, ge=1)
    """Without a place database: this many keyframes (most descriptor matches first) are tried."""
    match_ratio: float = Field(0.75, gt=0, le=1)
    """Lowe ratio of the frame-to-keyframe descriptor matches (ORB-SLAM's relocalisation uses 0.75)."""
    max_hamming: int = Field(64, ge=1, le=256)
    """Largest accepted descriptor distance."""
    min_matches: int = Field(15, ge=6)
    """A candidate with fewer matches to its map points is skipped (ORB-SLAM: 15)."""
    min_pnp_inliers: int = Field(12, ge=6)
    """PnP RANSAC inliers a hypothesis needs before the frontend tries to track from it."""
    reproj_px: float = Field(4.0, gt=0)
    """RANSAC inlier threshold (pixels)."""
    ransac_iterations: int = Field(300, ge=10)
    """EPnP RANSAC iterations per candidate."""


class Relocalizer:
    """Pose hypotheses for a frame from the keyframes of a map (module docstring).

    keyframes / points: the frontend's own (shared, read only). places: the map's place database,
    or None (every keyframe is a candidate).
    """

    def __init__(self, cfg: RelocalizationConfig, camera: Camera, keyframes: list[Keyframe], points: MapPoints,
                 places: PlaceMemory | None = None):
        self.cfg, self.keyframes, self.points, self.places = cfg, keyframes, points, places
        self.K = camera.K.astype(np.float64)
        self.n_calls = 0
        self.n_success_hypotheses = 0

    def candidates(self, rgb: np.ndarray, feats: Features) -> list[int]:
        """Keyframe ids to try for image rgb (H, W, 3) uint8, most promising first."""
        cfg = self.cfg
        live = [kf.id for kf in self.keyframes if not kf.culled]
        if self.places is not None and len(self.places):
            culled = {kf.id for kf in self.keyframes if kf.culled}
            return self.places.candidates(rgb, cfg.n_candidates, exclude=culled)
        scored = []
        for k in live[-cfg.max_keyframes_without_places * 4:]:
            _, kp = self._pairs(feats, self.keyframes[k])
            scored.append((len(kp), k))
        scored.sort(reverse=True)
        return [k for _, k in scored[: cfg.max_keyframes_without_places]]

    def hypotheses(self, rgb: np.ndarray, feats: Features) -> Iterator[tuple[int, np.ndarray]]:
        """(candidate keyframe id, T_world_cam (4, 4) float64) per candidate whose PnP RANSAC succeeds.

        rgb: (H, W, 3) uint8 the frame (for place recognition); feats: its features (uv undistorted pixels).
        """
        cfg = self.cfg
        self.n_calls += 1
        for k in self.candidates(rgb, feats):
            kf = self.keyframes[k]
            if kf.culled:
                continue
            iq, pt = self._pairs(feats, kf)
            if len(iq) < cfg.min_matches:
                continue
            res = pnp_ransac(self.points.xyz[pt], feats.uv[iq], self.K, cfg.reproj_px, cfg.ransac_iterations)
            if res is None or res[1].sum() < cfg.min_pnp_inliers:
                continue
            self.n_success_hypotheses += 1
            log.debug("relocalisation: keyframe %d gives a hypothesis with %d PnP inliers", k, int(res[1].sum()))
            yield k, inv_se3(res[0])

    def _pairs(self, feats: Features, kf: Keyframe) -> tuple[np.ndarray, np.ndarray]:
        """Frame keypoint indices (M,) and the map point ids (M,) their matched keyframe keypoints observe."""
        cfg, mp = self.cfg, self.points
        ids = kf.point_ids
        kk = np.nonzero(ids >= 0)[0]
        kk = kk[mp.alive[ids[kk]]]
        if len(kk) < 2 or len(feats) < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        iq, ik = match_descriptors(feats.desc, kf.features.desc[kk], cfg.match_ratio, cfg.max_hamming, "bf")
        return iq, ids[kk[ik]]
