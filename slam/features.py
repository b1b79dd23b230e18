"""ORB features with an even spatial spread, lifted to 3D with the frame's depth."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from slam.types import Camera


class FeatureConfig(BaseModel):
    """ORB extraction and grid bucketing."""

    model_config = ConfigDict(extra="forbid")

    n_features: int = Field(1500, ge=50)
    """Keypoints kept per frame after bucketing."""
    scale_factor: float = Field(1.2, gt=1.0)
    """Pyramid scale between levels."""
    n_levels: int = Field(8, ge=1)
    """Pyramid levels."""
    fast_threshold: int = Field(12, ge=1)
    """FAST corner threshold (lower finds corners in low-contrast regions)."""
    grid_cols: int = Field(12, ge=1)
    """Bucketing grid columns: keypoints are spread evenly over the image."""
    grid_rows: int = Field(8, ge=1)
    """Bucketing grid rows."""


@dataclass
class Features:
    """Keypoints of one frame.

    uv: (N, 2) float64 undistorted pixel coordinates. uv_raw: (N, 2) float32 detected pixel
    coordinates. octave: (N,) int pyramid level. desc: (N, 32) uint8 ORB descriptors.
    depth_m: (N,) float32 metres at each keypoint, 0 = no valid depth. xyz_cam: (N, 3) float64
    metres, camera frame (NaN rows where depth is invalid).
    """

    uv: np.ndarray
    uv_raw: np.ndarray
    octave: np.ndarray
    desc: np.ndarray
    depth_m: np.ndarray
    xyz_cam: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)

    @property
    def has_depth(self) -> np.ndarray:
        return self.depth_m > 0


class OrbExtractor:
    """ORB on a pyramid, then grid bucketing so every image region contributes keypoints."""

    def __init__(self, cfg: FeatureConfig):
        self.cfg = cfg
        self._orb = cv2.ORB_create(
            nfeatures=cfg.n_features * 3, scaleFactor=cfg.scale_factor, nlevels=cfg.n_levels,
            edgeThreshold=19, patchSize=31, fastThreshold=cfg.fast_threshold,
        )

    def detect(self, gray: np.ndarray) -> tuple[list, np.ndarray]:
        """ORB keypoints spread over a grid, with descriptors (K, 32) uint8."""
        kps = self._orb.detect(gray, None)
        kps = self._bucket(kps, gray.shape)
        kps, desc = self._orb.compute(gray, kps)
        if desc is None:
            return [], np.zeros((0, 32), np.uint8)
        return list(kps), desc

    def _bucket(self, kps, shape) -> list:
        """Keep the strongest keypoints of each grid cell, then fill the budget with the best rest."""
        cfg = self.cfg
        if len(kps) <= cfg.n_features:
            return list(kps)
        h, w = shape[:2]
        pts = cv2.KeyPoint.convert(kps).reshape(-1, 2)  # the same floats as [k.pt ...], 60 times faster
        resp = np.fromiter((k.response for k in kps), np.float32, len(kps))
        cell = (np.minimum(pts[:, 1] * cfg.grid_rows // h, cfg.grid_rows - 1) * cfg.grid_cols
                + np.minimum(pts[:, 0] * cfg.grid_cols // w, cfg.grid_cols - 1)).astype(np.int64)
        per_cell = max(1, cfg.n_features // (cfg.grid_rows * cfg.grid_cols))
        # Rank of each keypoint inside its cell by response.
        order = np.lexsort((-resp, cell))
        sorted_cell = cell[order]
        first = np.searchsorted(sorted_cell, sorted_cell, side="left")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order)) - first
        keep = rank < per_cell
        chosen = np.nonzero(keep)[0]
        if len(chosen) < cfg.n_features:
            rest = np.nonzero(~keep)[0]
            rest = rest[np.argsort(-resp[rest])][: cfg.n_features - len(chosen)]
            chosen = np.concatenate([chosen, rest])
        elif len(chosen) > cfg.n_features:
            chosen = chosen[np.argsort(-resp[chosen])][: cfg.n_features]
        return [kps[i] for i in chosen]


def extract_features(extractor: OrbExtractor, rgb: np.ndarray, depth_m: np.ndarray | None, camera: Camera) -> Features:
    """Detect ORB keypoints on ``rgb`` and lift them with ``depth_m``.

    rgb: (H, W, 3) uint8. depth_m: (H, W) float32 metres (0 = invalid) registered to ``rgb``, or None.
    """
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    kps, desc = extractor.detect(gray)
    n = len(kps)
    uv_raw = cv2.KeyPoint.convert(kps).reshape(n, 2) if n else np.zeros((0, 2), np.float32)
    octave = np.fromiter((k.octave for k in kps), np.int32, n)
    if n and np.any(camera.dist):
        uv = cv2.undistortPoints(uv_raw.reshape(-1, 1, 2), camera.K, camera.dist, P=camera.K).reshape(n, 2).astype(np.float64)
    else:
        uv = uv_raw.astype(np.float64)
    d = depth_at_keypoints(depth_m, uv_raw) if depth_m is not None else np.zeros(n, np.float32)
    return Features(uv=uv, uv_raw=uv_raw, octave=octave, desc=desc, depth_m=d, xyz_cam=backproject(uv, d, camera.K))


def depth_at_keypoints(depth_m: np.ndarray, uv_raw: np.ndarray) -> np.ndarray:
    """The depth map's value at each keypoint (nearest pixel, clipped to the image).

    depth_m: (H, W) float32 metres, 0 = invalid; uv_raw: (N, 2) keypoint pixels as detected
    (distorted, registered to the depth map). Returns (N,) float32 metres."""
    h, w = depth_m.shape
    ui = np.clip(np.rint(uv_raw[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.rint(uv_raw[:, 1]).astype(int), 0, h - 1)
    return depth_m[vi, ui].astype(np.float32)


def backproject(uv: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels to camera-frame points.

    uv: (N, 2) float64 undistorted pixels; depth_m: (N,) metres (0 = invalid). Returns (N, 3)
    float64 metres in the camera frame, NaN rows where depth is invalid.
    """
    z = np.where(depth_m > 0, depth_m, np.nan).astype(np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


class KeypointTrees:
    """KD-trees of keypoint sets (``Features.uv``) for radius searches, the last ``size`` kept.

    Fusion projects the points of up to ten neighbours into each keyframe and tracking searches a
    frame's keypoints twice, each search with a tree of the keypoints; built once instead, a third of
    each search's time is gone. The tree is what ``cKDTree(feats.uv)`` builds, so the pairs found
    are the same, in the same order.
    """

    def __init__(self, size: int):
        self.size = size
        self._trees: OrderedDict = OrderedDict()

    def get(self, key, feats: Features) -> cKDTree:
        """The tree of ``feats.uv``, ``key`` naming the set (a keyframe id); rebuilt if ``feats`` is another object."""
        hit = self._trees.get(key)
        if hit is None or hit[0] is not feats:
            hit = self._trees[key] = (feats, cKDTree(feats.uv))
        self._trees.move_to_end(key)
        while len(self._trees) > self.size:
            self._trees.popitem(last=False)
        return hit[1]


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distance of two (N, 32) uint8 descriptor arrays -> (N,) int."""
    # Popcounts of 64-bit words: 3x fewer than of bytes (which were 3x faster than a 256-entry table).
    x = np.bitwise_xor(np.ascontiguousarray(a).view(np.uint64), np.ascontiguousarray(b).view(np.uint64))
    return np.bitwise_count(x).sum(axis=1, dtype=np.int32)


def select_matches(q: np.ndarray, t: np.ndarray, dist: np.ndarray, max_hamming: int, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matches from candidate pairs (query ``q[k]``, target ``t[k]``, Hamming ``dist[k]``).

    Each query keeps its nearest target if it is within ``max_hamming`` and below ``ratio`` times its
    second-nearest candidate; then each target keeps its nearest query. Returns (q, t) index arrays.
    """
    # Stable sorts on one int64 key (Hamming distances are below 512): the order of lexsort((dist, q)),
    # and of lexsort((db, tb)) below, at a fraction of its cost.
    dist = np.asarray(dist, np.int64)
    order = np.argsort(np.asarray(q, np.int64) << 9 | dist, kind="stable")
    q, t, dist = q[order], t[order], dist[order]
    first = np.ones(len(q), bool)
    first[1:] = q[1:] != q[:-1]
    best = np.nonzero(first)[0]
    second = np.minimum(best + 1, len(q) - 1)
    has_second = (best + 1 < len(q)) & (q[second] == q[best])
    d2 = np.where(has_second, dist[second], 256)
    good = (dist[best] <= max_hamming) & (dist[best] < ratio * d2)
    qb, tb, db = q[best][good], t[best][good], dist[best][good]
    order = np.argsort(np.asarray(tb, np.int64) << 9 | db, kind="stable")
    qb, tb = qb[order], tb[order]
    keep = np.ones(len(tb), bool)
    keep[1:] = tb[1:] != tb[:-1]
    return qb[keep], tb[keep]
