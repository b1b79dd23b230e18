"""ORB features with an even spatial spread, lifted to 3D with the frame's depth."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.spatial import cKDTree

from slam.types import Camera


Extractor = Literal["opencv", "orbslam"]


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
    extractor: Extractor = "opencv"
    """``opencv``: OpenCV's ORB detector (FAST at ``fast_threshold``, the best by Harris score), then the
    grid bucketing above. ``orbslam``: ORB-SLAM's extractor (``OrbExtractor._detect_orbslam``): FAST per
    pyramid level, a lower threshold in cells without a corner, each level's share spread over it.
    KITTI 07 frames 0-159, ``--depth mono --sync``, starts 0-4, ATE Sim(3): 0.338 0.282 0.367 1.910 0.364 m
    (opencv; start 3 loses tracking in the first turn) against 0.364 0.335 0.308 0.306 0.312 (orbslam),
    and 0.336 0.316 0.330 0.284 0.309 with ORB-SLAM's triangulation settings as well
    (``configs/kitti_mono_triangulation.yaml``). Not the default: with the shipped depth network on the
    same frames 0.162-0.184 m at scale 0.90-0.92 against 0.138-0.176 at 1.00-1.02; on the synthetic room
    (320 x 240, rendered) monocular initialisation waits until frame 12 instead of 2 and its loop is
    not closed (the faint corners the lower threshold adds make the two-view motion ambiguous there)."""
    orbslam_fast_thresholds: tuple[int, int] = (20, 7)
    """``orbslam``: FAST threshold, and the lower one for cells without a corner (ORB-SLAM's
    iniThFAST, minThFAST)."""
    orbslam_cell_px: int = Field(30, ge=8)
    """``orbslam``: cell size of the threshold fallback, pixels of the level (ORB-SLAM: 30)."""

    @field_validator("orbslam_fast_thresholds")
    @classmethod
    def _thresholds_decrease(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not 1 <= v[1] <= v[0]:
            raise ValueError(f"expected (threshold, lower threshold) with 1 <= lower <= threshold, got {v}")
        return v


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


_HALF_PATCH = 15
"""Half the ORB patch (31 px): the radius of the intensity centroid's disc."""
_EDGE_PX = 19
"""Keypoints keep this far from each level's edge (ORB's edgeThreshold, as the detector is created below)."""


def _disc_moments() -> np.ndarray:
    """(961, 2) float32 weights (u, v) over the 31 x 31 patch, zero outside the disc of radius 15."""
    r = np.arange(-_HALF_PATCH, _HALF_PATCH + 1)
    u, v = np.meshgrid(r, r)
    inside = u * u + v * v <= _HALF_PATCH ** 2
    return np.stack([(u * inside).ravel(), (v * inside).ravel()], 1).astype(np.float32)


_DISC = _disc_moments()


class OrbExtractor:
    """ORB on a pyramid, spread over the image: OpenCV's detector plus grid bucketing, or ORB-SLAM's
    extractor (``FeatureConfig.extractor``)."""

    def __init__(self, cfg: FeatureConfig):
        self.cfg = cfg
        self._orb = cv2.ORB_create(
            nfeatures=cfg.n_features * 3, scaleFactor=cfg.scale_factor, nlevels=cfg.n_levels,
            edgeThreshold=_EDGE_PX, patchSize=2 * _HALF_PATCH + 1, fastThreshold=cfg.fast_threshold,
        )
        self._fast_lo = cv2.FastFeatureDetector_create(cfg.orbslam_fast_thresholds[1], True)
        # Keypoints per level, decreasing with the level's area (ORB-SLAM's mnFeaturesPerLevel).
        f = 1.0 / cfg.scale_factor
        share = cfg.n_features * (1 - f) / (1 - f ** cfg.n_levels) * f ** np.arange(cfg.n_levels)
        self._per_level = np.round(share).astype(int)
        self._per_level[-1] = max(cfg.n_features - int(self._per_level[:-1].sum()), 0)

    def detect(self, gray: np.ndarray) -> tuple[list, np.ndarray]:
        """ORB keypoints spread over the image, with descriptors (K, 32) uint8."""
        if self.cfg.extractor == "orbslam":
            kps = self._detect_orbslam(gray)
        else:
            kps = self._bucket(self._orb.detect(gray, None), gray.shape)
        kps, desc = self._orb.compute(gray, kps)
        if desc is None:
            return [], np.zeros((0, 32), np.uint8)
        return list(kps), desc

    def _detect_orbslam(self, gray: np.ndarray) -> list:
        """ORB-SLAM's keypoints (Mur-Artal et al. 2015, Sec. IV-A): FAST corners on each of the pyramid's
        levels; in each ``orbslam_cell_px`` cell of a level without a corner at the first threshold,
        those at the lower one; the level's share of ``n_features`` (decreasing with its area) spread
        over it: the best corner of each cell of a grid sized for that share first, then the second
        best, and so on (in place of ORB-SLAM's quadtree, which also keeps one corner per node); the
        orientation by the intensity centroid over a disc of radius 15 (Rublee et al. 2011), as ORB's.
        Keypoints are in level-0 pixels with their octave, as OpenCV's ORB gives them, so its
        ``compute`` finds each on its own level."""
        cfg = self.cfg
        h, w = gray.shape[:2]
        cell = cfg.orbslam_cell_px
        out: list = []
        img = gray
        for level in range(cfg.n_levels):
            s = cfg.scale_factor ** level
            if level:
                # OpenCV's ORB resizes each level from the one before, the same way (its compute uses it).
                img = cv2.resize(img, (int(round(w / s)), int(round(h / s))), interpolation=cv2.INTER_LINEAR_EXACT)
            lh, lw = img.shape
            if lh <= 2 * _EDGE_PX or lw <= 2 * _EDGE_PX or self._per_level[level] <= 0:
                break
            pts, resp = self._fast_with_fallback(img, cell)
            if not len(pts):
                continue
            n = int(self._per_level[level])
            if len(pts) > n:
                side = max(np.sqrt((lw - 2 * _EDGE_PX) * (lh - 2 * _EDGE_PX) / n), 4.0)
                cid = (pts[:, 1] // side).astype(np.int64) * (int(lw // side) + 1) + (pts[:, 0] // side).astype(np.int64)
                keep = np.lexsort((-resp, _rank_in_group(cid, resp)))[:n]
                pts, resp = pts[keep], resp[keep]
            ang = _ic_angle(img, pts)
            out.extend(cv2.KeyPoint(float(x) * s, float(y) * s, 31.0 * s, float(a), float(r), level)
                       for (x, y), a, r in zip(pts.tolist(), ang.tolist(), resp.tolist()))
        return out

    def _fast_with_fallback(self, img: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray]:
        """FAST corners (N, 2) float32 and scores (N,) of one level, ``_EDGE_PX`` from its edges: those
        scoring at least the first threshold, plus those of the lower one in cells that have none
        (ORB-SLAM's iniThFAST / minThFAST). One detection at the lower threshold gives both: a FAST score
        does not depend on the threshold, and non-maximum suppression keeps a corner only against a
        neighbour that scores higher, so the corners scoring at least the first threshold are the ones
        a detection at that threshold gives."""
        lh, lw = img.shape
        inner = np.zeros_like(img)
        inner[_EDGE_PX:lh - _EDGE_PX, _EDGE_PX:lw - _EDGE_PX] = 255
        kp = self._fast_lo.detect(img, inner)
        if not kp:
            return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        pts = cv2.KeyPoint.convert(kp).reshape(-1, 2)
        resp = np.fromiter((k.response for k in kp), np.float32, len(kp))
        cid = (pts[:, 1] // cell).astype(np.int64) * (lw // cell + 1) + (pts[:, 0] // cell).astype(np.int64)
        hi = resp >= self.cfg.orbslam_fast_thresholds[0]
        cell_has_hi = np.zeros(int(cid.max()) + 1, bool)
        cell_has_hi[cid[hi]] = True
        keep = hi | ~cell_has_hi[cid]
        return pts[keep], resp[keep]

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
        keep = _rank_in_group(cell, resp) < per_cell
        chosen = np.nonzero(keep)[0]
        if len(chosen) < cfg.n_features:
            rest = np.nonzero(~keep)[0]
            rest = rest[np.argsort(-resp[rest])][: cfg.n_features - len(chosen)]
            chosen = np.concatenate([chosen, rest])
        elif len(chosen) > cfg.n_features:
            chosen = chosen[np.argsort(-resp[chosen])][: cfg.n_features]
        return [kps[i] for i in chosen]


def _rank_in_group(group: np.ndarray, score: np.ndarray) -> np.ndarray:
    """(N,) rank of each element inside its group by decreasing score (0: the group's best)."""
    order = np.lexsort((-score, group))
    sorted_group = group[order]
    first = np.searchsorted(sorted_group, sorted_group, side="left")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order)) - first
    return rank


def _ic_angle(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ORB's orientation (Rublee et al. 2011, Eq. 1-3): the angle in degrees [0, 360) of the intensity
    centroid of the disc of radius 15 around each pixel of ``pts`` (N, 2) (all 15 px inside ``img``)."""
    x = np.rint(pts[:, 0]).astype(np.intp) - _HALF_PATCH
    y = np.rint(pts[:, 1]).astype(np.intp) - _HALF_PATCH
    patches = np.lib.stride_tricks.sliding_window_view(img, (2 * _HALF_PATCH + 1,) * 2)[y, x]
    m = patches.reshape(len(pts), -1).astype(np.float32) @ _DISC
    return np.degrees(np.arctan2(m[:, 1], m[:, 0])) % 360.0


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
