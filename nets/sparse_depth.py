"""Sparse metric depth from a posed image sequence: ORB matches triangulated with known poses.

For each target frame i, neighbours j are picked at about ``baselines_m`` of camera travel before
and after i (forward driving gives little parallax between consecutive frames, and a vehicle's
speed varies, so baselines are chosen in metres, not frames), inside the given frames. ORB keypoints of i are matched to j (Hamming, Lowe ratio test); matches far from the
epipolar line of the known relative pose are dropped; the rest are triangulated linearly
(``cv2.triangulatePoints``) and kept when the point is in front of both cameras, reprojects within
``max_reproj_px`` in both, and the rays meet at ``min_parallax_deg`` or more (forward motion
leaves points near the focus of expansion without parallax; their depth would be noise). A
keypoint seen from several neighbours keeps the parallax-weighted mean of the estimates that lie
within ``max_spread`` of their median; a keypoint seen from only one neighbour needs twice the
parallax. The poses are ground truth, so the depths are metric.

This is supervision for ``nets.train_depth``; it needs only OpenCV and numpy.
"""

from __future__ import annotations

import logging

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger(__name__)


class SparseDepthConfig(BaseModel):
    """How sparse depth is triangulated from a posed sequence."""

    model_config = ConfigDict(extra="forbid")

    n_features: int = Field(3000, ge=100)
    """ORB keypoints per image."""
    baselines_m: tuple[float, ...] = (1.5, 3.0, 6.0)
    """Neighbours of frame i are the frames closest to these travel distances before and after it."""
    ratio: float = Field(0.8, gt=0, le=1)
    """Lowe ratio test on the two nearest Hamming distances."""
    max_epipolar_px: float = Field(2.0, gt=0)
    """Matches farther than this from the epipolar line of the known pose are dropped."""
    max_reproj_px: float = Field(2.0, gt=0)
    """Triangulated points must reproject within this in both images."""
    min_parallax_deg: float = Field(0.75, ge=0)
    """Minimum angle between the two viewing rays."""
    max_spread: float = Field(0.1, gt=0)
    """Estimates of one keypoint farther than this fraction from their median are dropped."""
    min_depth_m: float = Field(0.5, gt=0)
    max_depth_m: float = Field(60.0, gt=0)


def _orb(gray: np.ndarray, n: int):
    import cv2

    orb = cv2.ORB_create(nfeatures=n, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    kps, desc = orb.detectAndCompute(gray, None)
    pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
    return pts, desc


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def triangulate_pair(pts_i: np.ndarray, pts_j: np.ndarray, K: np.ndarray, T_j_i: np.ndarray,
                     cfg: SparseDepthConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate matched pixels of frames i and j with the known relative pose.

    pts_i, pts_j: (N, 2) float64 pixels. K: (3, 3). T_j_i: (4, 4) maps camera-i points into camera j.
    Returns (keep (N,) bool, depth_i (N,) float64 metres in camera i, parallax_deg (N,) float64);
    depth and parallax are meaningful only where keep is True.
    """
    import cv2

    n = len(pts_i)
    R, t = T_j_i[:3, :3], T_j_i[:3, 3]
    if n == 0 or np.linalg.norm(t) < 1e-6:
        return np.zeros(n, bool), np.zeros(n), np.zeros(n)
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ _skew(t) @ R @ Kinv
    hi = np.c_[pts_i, np.ones(n)]
    hj = np.c_[pts_j, np.ones(n)]
    l_j = hi @ F.T  # epipolar lines in j
    d_epi = np.abs(np.sum(l_j * hj, 1)) / np.maximum(np.hypot(l_j[:, 0], l_j[:, 1]), 1e-12)
    P_i = K @ np.eye(3, 4)
    P_j = K @ T_j_i[:3]
    X = cv2.triangulatePoints(P_i, P_j, pts_i.T, pts_j.T)
    X = (X[:3] / np.where(np.abs(X[3]) < 1e-12, 1e-12, X[3])).T  # (N, 3) camera i
    Xj = X @ R.T + t
    z_i, z_j = X[:, 2], Xj[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pi = (X @ K.T)[:, :2] / z_i[:, None]
        pj = (Xj @ K.T)[:, :2] / z_j[:, None]
        err = np.maximum(np.linalg.norm(pi - pts_i, axis=1), np.linalg.norm(pj - pts_j, axis=1))
        # Angle between the ray from camera i and the ray from camera j's centre (in camera i).
        c_j = -R.T @ t
        r1 = X / np.linalg.norm(X, axis=1, keepdims=True)
        r2 = (X - c_j) / np.linalg.norm(X - c_j, axis=1, keepdims=True)
        parallax = np.degrees(np.arccos(np.clip(np.sum(r1 * r2, 1), -1, 1)))
    keep = ((d_epi < cfg.max_epipolar_px) & (z_i > cfg.min_depth_m) & (z_j > 0) & (z_i < cfg.max_depth_m)
            & (err < cfg.max_reproj_px) & (parallax >= cfg.min_parallax_deg) & np.isfinite(err))
    return keep, z_i, parallax


def neighbour_frames(travel_m: np.ndarray, i: int, baselines_m: tuple[float, ...]) -> list[int]:
    """Frames closest to ``travel_m[i] -+ b`` for each b (travel_m: (N,) cumulative path length,
    metres), excluding i itself and frames whose travel differs from the target by under half of b."""
    out: list[int] = []
    for b in baselines_m:
        for target in (travel_m[i] - b, travel_m[i] + b):
            j = int(np.argmin(np.abs(travel_m - target)))
            if j != i and abs(travel_m[j] - travel_m[i]) >= 0.5 * b and j not in out:
                out.append(j)
    return out


def sparse_depth_sequence(grays: list[np.ndarray], T_world_cam: np.ndarray, K: np.ndarray,
                          cfg: SparseDepthConfig | None = None) -> list[np.ndarray]:
    """Sparse depth of every frame of a posed sequence, triangulated only among its own frames.

    grays: N images (H, W) uint8. T_world_cam: (N, 4, 4) float64 poses. K: (3, 3) pixels.
    Returns N arrays (M_i, 3) float32 of [u, v, depth_m] (pixels, metres in that frame's camera).
    """
    import cv2

    cfg = cfg or SparseDepthConfig()
    n = len(grays)
    feats = [_orb(g, cfg.n_features) for g in grays]
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    T_cam_world = np.linalg.inv(T_world_cam)
    travel = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1))]
    out = []
    for i in range(n):
        pts_i, desc_i = feats[i]
        est: dict[int, list[tuple[float, float]]] = {}
        for j in neighbour_frames(travel, i, cfg.baselines_m):
            if desc_i is None or feats[j][1] is None or len(feats[j][0]) < 2:
                continue
            pts_j, desc_j = feats[j]
            knn = matcher.knnMatch(desc_i, desc_j, k=2)
            good = [m[0] for m in knn if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance]
            if not good:
                continue
            qi = np.array([m.queryIdx for m in good])
            qj = np.array([m.trainIdx for m in good])
            keep, z, par = triangulate_pair(pts_i[qi], pts_j[qj], K, T_cam_world[j] @ T_world_cam[i], cfg)
            for q, zz, pp in zip(qi[keep], z[keep], par[keep]):
                est.setdefault(int(q), []).append((float(zz), float(pp)))
        rows = []
        for q, e in est.items():
            z = np.array([a for a, _ in e])
            p = np.array([b for _, b in e])
            if len(e) == 1:
                if p[0] >= 2 * cfg.min_parallax_deg:
                    rows.append((*pts_i[q], z[0]))
                continue
            med = np.median(z)
            ok = np.abs(z - med) <= cfg.max_spread * med
            if ok.sum() >= 2:
                rows.append((*pts_i[q], float(np.sum(z[ok] * p[ok]) / np.sum(p[ok]))))
        out.append(np.array(rows, dtype=np.float32).reshape(-1, 3))
        log.debug("frame %d: %d sparse depths", i, len(rows))
    return out
