"""Sparse stereo depth at the left ORB keypoints: ORB-SLAM2's stereo frontend.

Instead of a dense disparity map (``slam.depth.StereoDepth``, SGBM), each left keypoint is matched
to ORB keypoints of the right image of a rectified pair, as in Mur-Artal & Tardos 2017,
"ORB-SLAM2: an Open-Source SLAM System for Monocular, Stereo and RGB-D Cameras", Sec. III-A, and
its ``Frame::ComputeStereoMatches``:

1. ORB on the right image with the left image's extractor settings (``OrbExtractor``).
2. Candidates: right keypoints within +-``row_radius_px * scale_factor**octave`` rows of the left
   keypoint, the octave being the left keypoint's (ORB-SLAM2 scales the band by the right
   keypoint's octave; with octaves within +-1 the two differ by one scale factor at most), with a
   disparity u_L - u_R in [fx b / max_depth, fx b / min_depth] (ORB-SLAM2: [0, fx]) and a pyramid
   level within +-``octave_tolerance`` of the left one (``ComputeStereoMatches``: ``vRowIndices``,
   ``minD``/``maxD``, ``levelL``).
3. The candidate with the least Hamming distance, kept if <= ``max_hamming``
   (``thOrbDist = (TH_HIGH + TH_LOW) / 2 = 75``); no ratio test, as in ORB-SLAM2.
4. Sub-pixel refinement on the left keypoint's pyramid level (images resized like OpenCV's ORB
   pyramid): SAD of a (2w+1)^2 window, each window minus its centre pixel, at (u_L, v_L) on the
   left against (u_R + d, v_L) on the right for d in -L..L; a parabola through the SAD at the best
   d and its neighbours; rejected when the best d is at the border of the search or the parabola
   moves it by more than one pixel (``ComputeStereoMatches``' ``bestincR``/``deltaR``). Unlike
   ORB-SLAM2, which takes the disparity against the unrounded u_L, the left position is the rounded
   level pixel the window was centred on (OpenCV keypoints of higher levels sit on level pixels, so
   the two agree to a fraction of a level pixel).
5. Outliers: matches whose SAD exceeds ``sad_outlier_factor`` (1.5 * 1.4) times the median SAD are
   dropped (the ``vDistIdx`` step of ``ComputeStereoMatches``).
6. depth = fx b / (disparity + offset), 0 outside [min_depth, max_depth]; the offset is the pair's
   ``DepthConfig.disparity_offset_px`` (0 by default).

Everything after the right image's ORB is vectorised over keypoints (numpy; one loop over the
pyramid levels and none over keypoints).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from pydantic import BaseModel, ConfigDict, Field

from slam.errors import DepthError
from slam.features import FeatureConfig, Features, OrbExtractor, hamming
from slam.types import Camera


class SparseStereoConfig(BaseModel):
    """ORB-SLAM2's stereo matching at keypoints (``slam.stereo_sparse``)."""

    model_config = ConfigDict(extra="forbid")

    row_radius_px: float = Field(2.0, gt=0)
    """Row band of the candidates at level 0, in pixels; times scale_factor**octave of the left keypoint."""
    octave_tolerance: int = Field(1, ge=0)
    """A right keypoint's pyramid level may differ from the left one's by at most this."""
    max_hamming: int = Field(75, ge=0, le=256)
    """Largest accepted ORB distance of the best candidate (ORB-SLAM2: (100 + 50) / 2)."""
    sad_half_window: int = Field(5, ge=1)
    """Half size w of the SAD window ((2w + 1)^2 pixels of the keypoint's pyramid level)."""
    sad_search_px: int = Field(5, ge=1)
    """SAD search of the right position over -L..L level pixels around the matched keypoint."""
    sad_outlier_factor: float = Field(2.1, gt=0)
    """Matches whose SAD exceeds this times the median SAD are dropped (ORB-SLAM2: 1.5 * 1.4)."""


class SparseStereo:
    """Depth of the left ORB keypoints of a rectified pair by matching right ORB keypoints (module docstring)."""

    def __init__(self, camera: Camera, feature_cfg: FeatureConfig, cfg: SparseStereoConfig,
                 min_depth_m: float, max_depth_m: float, disparity_offset_px: float = 0.0):
        if not camera.baseline_m:
            raise DepthError("sparse stereo depth needs a stereo camera with a baseline; this dataset has none")
        self.camera, self.feature_cfg, self.cfg = camera, feature_cfg, cfg
        self.min_depth_m, self.max_depth_m = min_depth_m, max_depth_m
        self.disparity_offset_px = disparity_offset_px
        self.bf = camera.fx * camera.baseline_m
        """fx * baseline: pixels times metres."""
        self.extractor = OrbExtractor(feature_cfg)
        self.timings_ms: dict[str, float] = {}
        """The last call's ms per step: ``orb_right``, ``match``, ``sad``."""

    def keypoint_depth(self, left_gray: np.ndarray, right_gray: np.ndarray, feats: Features) -> np.ndarray:
        """Depth of each left keypoint.

        left_gray, right_gray: (H, W) uint8 rectified pair. feats: the left image's ``Features``
        (uv_raw (N, 2) float32 pixels, octave (N,), desc (N, 32) uint8). Returns depth_m (N,)
        float32 metres, 0 where no match survived.
        """
        n = len(feats)
        depth = np.zeros(n, np.float32)
        t0 = time.perf_counter()
        kps_r, desc_r = self.extractor.detect(right_gray)
        t1 = time.perf_counter()
        self.timings_ms = {"orb_right": (t1 - t0) * 1000.0, "match": 0.0, "sad": 0.0}
        if n == 0 or len(kps_r) == 0:
            return depth
        uv_r = cv2.KeyPoint_convert(kps_r).reshape(-1, 2)
        oct_r = np.array([k.octave for k in kps_r], dtype=np.int32)
        il, ir = self._match(feats.uv_raw, feats.octave.astype(np.int32), feats.desc, uv_r, oct_r, desc_r)
        t2 = time.perf_counter()
        self.timings_ms["match"] = (t2 - t1) * 1000.0
        if len(il):
            il, disp = self._refine(left_gray, right_gray, feats.uv_raw[il], feats.octave[il].astype(np.int32),
                                    uv_r[ir, 0], il)
            disp = disp + self.disparity_offset_px
            with np.errstate(divide="ignore"):
                z = self.bf / disp
            ok = (disp > 0) & (z >= self.min_depth_m) & (z <= self.max_depth_m)
            depth[il[ok]] = z[ok]
        self.timings_ms["sad"] = (time.perf_counter() - t2) * 1000.0
        return depth

    def _match(self, uv_l: np.ndarray, oct_l: np.ndarray, desc_l: np.ndarray, uv_r: np.ndarray, oct_r: np.ndarray,
               desc_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Best right keypoint per left one (steps 2-3). uv_*: (N, 2) / (M, 2) pixels; oct_*: levels; desc_*: (., 32) uint8.

        Returns (left index, right index) int arrays of the accepted matches.
        """
        cfg = self.cfg
        order = np.argsort(uv_r[:, 1], kind="stable")
        v_sorted = uv_r[order, 1]
        r = cfg.row_radius_px * self.feature_cfg.scale_factor ** oct_l
        lo = np.searchsorted(v_sorted, uv_l[:, 1] - r, side="left")
        hi = np.searchsorted(v_sorted, uv_l[:, 1] + r, side="right")
        count = hi - lo
        # Every (left, right) pair of a row band, flattened: left index repeated, right positions lo..hi-1.
        q = np.repeat(np.arange(len(uv_l)), count)
        start = np.repeat(np.cumsum(count) - count, count)
        t = order[np.repeat(lo, count) + np.arange(len(q)) - start]
        disp = uv_l[q, 0] - uv_r[t, 0]
        ok = ((disp >= self.bf / self.max_depth_m) & (disp <= self.bf / self.min_depth_m)
              & (np.abs(oct_r[t] - oct_l[q]) <= cfg.octave_tolerance))
        q, t = q[ok], t[ok]
        if len(q) == 0:
            return q, t
        dist = hamming(desc_l[q], desc_r[t])
        best = np.lexsort((dist, q))
        first = np.ones(len(best), bool)
        first[1:] = q[best[1:]] != q[best[:-1]]
        best = best[first]
        keep = dist[best] <= cfg.max_hamming
        return q[best[keep]], t[best[keep]]

    def _refine(self, left: np.ndarray, right: np.ndarray, uv_l: np.ndarray, oct_l: np.ndarray, u_r: np.ndarray,
                idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SAD sub-pixel refinement and the SAD outlier test (steps 4-5), per pyramid level.

        uv_l: (K, 2) left pixels, oct_l: (K,) their levels, u_r: (K,) matched right columns (pixels),
        idx: (K,) the left keypoint indices. Returns (kept indices, disparity (.,) float64 pixels > 0).
        """
        cfg = self.cfg
        w, L = cfg.sad_half_window, cfg.sad_search_px
        sf = self.feature_cfg.scale_factor
        keep_idx, keep_disp, keep_sad = [], [], []
        for level in np.unique(oct_l):
            sel = np.nonzero(oct_l == level)[0]
            s = sf ** int(level)
            if level == 0:
                img_l, img_r = left, right
            else:
                size = (int(round(left.shape[1] / s)), int(round(left.shape[0] / s)))
                img_l = cv2.resize(left, size, interpolation=cv2.INTER_LINEAR)
                img_r = cv2.resize(right, size, interpolation=cv2.INTER_LINEAR)
            h, wd = img_l.shape
            ul = np.rint(uv_l[sel, 0] / s).astype(np.int64)
            vl = np.rint(uv_l[sel, 1] / s).astype(np.int64)
            ur = np.rint(u_r[sel] / s).astype(np.int64)
            inside = ((vl - w >= 0) & (vl + w < h) & (ul - w >= 0) & (ul + w < wd)
                      & (ur - L - w >= 0) & (ur + L + w < wd))
            sel, ul, vl, ur = sel[inside], ul[inside], vl[inside], ur[inside]
            if len(sel) == 0:
                continue
            dy = np.arange(-w, w + 1)
            rows = (vl[:, None] + dy)[:, :, None]                                        # (K, 2w+1, 1)
            patch_l = img_l[rows, ul[:, None, None] + dy].astype(np.float32)             # (K, 2w+1, 2w+1)
            patch_l -= patch_l[:, w:w + 1, w:w + 1]
            strip = img_r[rows, ur[:, None, None] + np.arange(-L - w, L + w + 1)].astype(np.float32)  # (K, 2w+1, 2L+2w+1)
            wins = sliding_window_view(strip, 2 * w + 1, axis=2)                         # (K, 2w+1, 2L+1, 2w+1)
            wins = wins - wins[:, w:w + 1, :, w:w + 1]
            sad = np.abs(wins - patch_l[:, :, None, :]).sum(axis=(1, 3))                 # (K, 2L+1)
            b = np.argmin(sad, axis=1)
            interior = (b > 0) & (b < 2 * L)
            k = np.nonzero(interior)[0]
            d1, d2, d3 = sad[k, b[k] - 1], sad[k, b[k]], sad[k, b[k] + 1]
            denom = 2.0 * (d1 + d3 - 2.0 * d2)
            with np.errstate(divide="ignore", invalid="ignore"):
                delta = np.where(denom > 0, (d1 - d3) / denom, 0.0)
            good = np.abs(delta) <= 1.0
            k, delta = k[good], delta[good]
            disp = s * (ul[k] - (ur[k] + b[k] - L + delta))
            pos = disp > 0
            keep_idx.append(idx[sel[k[pos]]])
            keep_disp.append(disp[pos].astype(np.float64))
            keep_sad.append(d2[good][pos])
        if not keep_idx:
            return np.zeros(0, np.int64), np.zeros(0)
        kept, disp, sad_best = np.concatenate(keep_idx), np.concatenate(keep_disp), np.concatenate(keep_sad)
        if len(kept) == 0:
            return kept, disp
        inlier = sad_best <= cfg.sad_outlier_factor * np.median(sad_best)
        return kept[inlier], disp[inlier]
