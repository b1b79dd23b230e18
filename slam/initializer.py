"""Monocular map initialisation from two views (ORB-SLAM, Mur-Artal et al. 2015, Sec. IV).

With no depth, the first map comes from the relative motion of two frames:

1. ORB matches between the reference frame and the current one (a window around each reference
   keypoint, Hamming distance and ratio test, one match per keypoint);
2. a homography H and a fundamental matrix F (from the calibrated five-point essential matrix,
   F = K^-T E K^-1, where ORB-SLAM uses eight points) are estimated with RANSAC, and each is
   scored on all matches with the symmetric transfer error (ORB-SLAM Eq. 1:
   S_M = sum of rho(d2_cr) + rho(d2_rc), rho(d2) = Gamma - d2 when d2 < T_M, else 0, with
   T_H = Gamma = 5.99 and T_F = 3.84, errors in units of the keypoint sigma);
3. model selection by R_H = S_H / (S_H + S_F) (Eq. 2): the homography when R_H > 0.45 (a planar
   or low-parallax scene), else the fundamental matrix;
4. motion hypotheses: the four (R, t) of the essential matrix, or the decompositions of H; each is
   tested by triangulating the inliers (positive depth in both views, reprojection error under
   2 sigma, parallax); the best must be clearly better than the second (0.7 of its count), and
   have enough points and enough parallax; when the selected model fails, the other is tried on
   the same pair (a homography's decompositions are often two-fold ambiguous), else the attempt
   fails and the next frame is tried;
5. the map's scale is arbitrary: the points are scaled so that their median depth is 1.

No I/O; ``TwoViewInitializer.try_initialize`` is called by the frontend on each new frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from slam.features import Features, hamming, select_matches

T_H, T_F, GAMMA = 5.991, 3.841, 5.991


class InitializerConfig(BaseModel):
    """Two-view initialisation of a monocular map."""

    model_config = ConfigDict(extra="forbid")

    window_px: float = Field(120.0, gt=0)
    """Search radius for a reference keypoint's match in the current frame (ORB-SLAM: 100)."""
    max_hamming: int = Field(50, ge=1, le=256)
    """Largest accepted descriptor distance (ORB-SLAM's TH_LOW)."""
    ratio: float = Field(0.9, gt=0, le=1)
    """Best/second-best descriptor distance ratio."""
    min_matches: int = Field(100, ge=8)
    """Fewer matches to the reference than this: the current frame becomes the new reference."""
    min_triangulated: int = Field(60, ge=8)
    """Points the chosen motion must triangulate."""
    min_good_fraction: float = Field(0.9, gt=0, le=1)
    """The chosen motion must explain this fraction of the model's inliers (ORB-SLAM: 0.9)."""
    min_parallax_deg: float = Field(1.0, gt=0)
    """Parallax the chosen motion's points need (the 50th largest, as ORB-SLAM)."""
    homography_ratio: float = Field(0.45, gt=0, lt=1)
    """R_H above this selects the homography (ORB-SLAM Eq. 2)."""
    max_reference_age: int = Field(30, ge=2)
    """Frames after which a reference that never initialised is replaced by the current frame."""


@dataclass
class TwoViewResult:
    """A successful initialisation.

    T_cur_ref: (4, 4) float64 pose of the reference camera in the current camera's frame, with
    the translation scaled to the map's units (median point depth 1 in the reference).
    kp_ref, kp_cur: (P,) int64 matched keypoint indices of the triangulated points.
    xyz_ref: (P, 3) float64 the points in the reference camera frame. model: "H" or "F".
    r_h: the score ratio. parallax_deg: the parallax the check used.
    """

    T_cur_ref: np.ndarray
    kp_ref: np.ndarray
    kp_cur: np.ndarray
    xyz_ref: np.ndarray
    model: str
    r_h: float
    parallax_deg: float


class TwoViewInitializer:
    """ORB-SLAM's monocular initialiser (module docstring)."""

    def __init__(self, cfg: InitializerConfig, K: np.ndarray, scale_factor: float):
        self.cfg, self.K, self.scale_factor = cfg, K.astype(np.float64), scale_factor
        self.last_reason = ""
        """Why the last attempt failed (for the log)."""
        self.too_few_matches = False
        """The last attempt had too few matches: the reference should be replaced."""

    def match(self, ref: Features, cur: Features) -> tuple[np.ndarray, np.ndarray]:
        """Keypoint pairs (kp_ref, kp_cur) within ``window_px`` of each other, best descriptor, ratio test."""
        cfg = self.cfg
        if len(ref) == 0 or len(cur) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        pairs = cKDTree(ref.uv).sparse_distance_matrix(cKDTree(cur.uv), cfg.window_px, output_type="ndarray")
        if len(pairs) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        i, j = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        # Same or adjacent pyramid level only (ORB-SLAM searches the reference's level).
        near = np.abs(ref.octave[i] - cur.octave[j]) <= 1
        i, j = i[near], j[near]
        d = hamming(ref.desc[i], cur.desc[j])
        return select_matches(i, j, d, cfg.max_hamming, cfg.ratio)

    def try_initialize(self, ref: Features, cur: Features) -> TwoViewResult | None:
        """Estimate the motion between ``ref`` and ``cur`` and triangulate; None (with ``last_reason``) on failure."""
        cfg = self.cfg
        a, b = self.match(ref, cur)
        self.too_few_matches = len(a) < cfg.min_matches
        if self.too_few_matches:
            self.last_reason = f"{len(a)} matches to the reference (need {cfg.min_matches})"
            return None
        p1, p2 = ref.uv[a], cur.uv[b]
        sigma2 = (self.scale_factor ** ref.octave[a].astype(np.float64)) ** 2
        H, _ = cv2.findHomography(p1, p2, cv2.RANSAC, np.sqrt(T_H), maxIters=200, confidence=0.99)
        # The calibrated five-point solver (Nister 2004) instead of ORB-SLAM's eight-point F: the
        # camera is calibrated, and E has the right structure by construction. F = K^-T E K^-1.
        E, _ = cv2.findEssentialMat(p1, p2, self.K, cv2.RANSAC, 0.999, np.sqrt(T_F))
        F = None
        if E is not None and E.shape[0] >= 3:
            Kinv = np.linalg.inv(self.K)
            F = Kinv.T @ E[:3] @ Kinv
        s_h, in_h = (0.0, None) if H is None else _score_h(H, p1, p2, sigma2)
        s_f, in_f = (0.0, None) if F is None else _score_f(F, p1, p2, sigma2)
        if s_h + s_f <= 0:
            self.last_reason = "no homography or fundamental matrix"
            return None
        r_h = s_h / (s_h + s_f)
        models = [("H", in_h, H), ("F", in_f, F)]
        if r_h <= cfg.homography_ratio:
            models.reverse()
        # The selected model first (ORB-SLAM Eq. 2); when its motion fails the checks (a two-fold
        # ambiguous homography decomposition, most often), the other model is tried on the same pair.
        reasons = []
        for model, inl, M in models:
            if M is None:
                continue
            hyps = _motions_from_h(M, self.K) if model == "H" else _motions_from_f(M, self.K)
            out = self._select_motion(model, hyps, np.nonzero(inl)[0], p1, p2, sigma2)
            if isinstance(out, str):
                reasons.append(out)
                continue
            valid, good, X, parallax, R, t, idx = out
            break
        else:
            self.last_reason = "; ".join(reasons)
            return None
        Xg = X[good]
        scale = 1.0 / float(np.median(Xg[:, 2]))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t * scale
        sel = idx[good]
        self.last_reason = ""
        return TwoViewResult(T, a[sel], b[sel], Xg * scale, model, float(r_h), parallax)

    def _select_motion(self, model: str, hyps, idx: np.ndarray, p1, p2, sigma2):
        """The hypothesis that explains most inliers ``idx``, if clearly best with enough points and parallax; else why not (str)."""
        cfg = self.cfg
        best, counts = None, []
        for R, t in hyps:
            valid, good, X, par = self._check_rt(R, t, p1[idx], p2[idx], sigma2[idx])
            counts.append(int(valid.sum()))
            if best is None or valid.sum() > best[0].sum():
                best = (valid, good, X, par, R, t)
        if best is None:
            return f"{model}: no motion hypothesis"
        counts.sort(reverse=True)
        valid, good, X, par, R, t = best
        n_valid = int(valid.sum())
        need = max(cfg.min_triangulated, int(cfg.min_good_fraction * len(idx)))
        if n_valid < need:
            return f"{model}: best motion explains {n_valid} of {len(idx)} inliers (need {need})"
        if len(counts) > 1 and counts[1] > 0.7 * n_valid:
            return f"{model}: ambiguous motion ({counts[0]} vs {counts[1]} points)"
        # The 50th largest parallax (ORB-SLAM sorts the cosines ascending and takes index 50).
        par_sorted = np.sort(par[valid])[::-1]
        parallax = float(par_sorted[min(50, len(par_sorted) - 1)])
        if parallax < cfg.min_parallax_deg:
            return f"{model}: parallax {parallax:.2f} deg (need {cfg.min_parallax_deg})"
        if good.sum() < cfg.min_triangulated:
            return f"{model}: {int(good.sum())} points with parallax (need {cfg.min_triangulated})"
        return valid, good, X, parallax, R, t, idx

    def _check_rt(self, R: np.ndarray, t: np.ndarray, p1: np.ndarray, p2: np.ndarray, sigma2: np.ndarray):
        """Triangulate with P1 = K[I|0], P2 = K[R|t]: (valid (N,), good (N,), X (N, 3), parallax_deg (N,)) (ORB-SLAM CheckRT)."""
        K = self.K
        P1 = K @ np.c_[np.eye(3), np.zeros(3)]
        P2 = K @ np.c_[R, t.reshape(3, 1)]
        Xh = cv2.triangulatePoints(P1, P2, p1.T.astype(np.float64), p2.T.astype(np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            X = (Xh[:3] / Xh[3]).T
        finite = np.all(np.isfinite(X), axis=1)
        X = np.where(finite[:, None], X, 0.0)
        X2 = X @ R.T + t
        C2 = -R.T @ t
        r1 = X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)
        r2 = X - C2
        r2 /= np.maximum(np.linalg.norm(r2, axis=1, keepdims=True), 1e-12)
        cos = np.clip(np.sum(r1 * r2, axis=1), -1, 1)
        par = np.degrees(np.arccos(cos))
        with np.errstate(divide="ignore", invalid="ignore"):
            u1 = X @ K.T
            u1 = u1[:, :2] / u1[:, 2:3]
            u2 = X2 @ K.T
            u2 = u2[:, :2] / u2[:, 2:3]
        e1 = np.sum((u1 - p1) ** 2, axis=1)
        e2 = np.sum((u2 - p2) ** 2, axis=1)
        # ORB-SLAM CheckRT: a point counts for the hypothesis when its reprojection errors are under
        # the 2-dof chi-square (ORB-SLAM: 4 sigma^2) and it is in front of both cameras, or its
        # rays are nearly parallel (cos >= 0.99998: a far point says nothing of the sign); only the
        # points with parallax are triangulated.
        low = cos >= 0.99998
        valid = finite & ((X[:, 2] > 0) & (X2[:, 2] > 0) | low) & (e1 < T_H * sigma2) & (e2 < T_H * sigma2)
        return valid, valid & ~low & (X[:, 2] > 0) & (X2[:, 2] > 0), X, par


def _score_h(H: np.ndarray, p1: np.ndarray, p2: np.ndarray, sigma2: np.ndarray) -> tuple[float, np.ndarray]:
    """ORB-SLAM CheckHomography: symmetric transfer error score and inliers."""
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return 0.0, np.zeros(len(p1), bool)

    def transfer(M, p):
        q = np.c_[p, np.ones(len(p))] @ M.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return q[:, :2] / q[:, 2:3]

    d21 = np.sum((transfer(H, p1) - p2) ** 2, axis=1) / sigma2
    d12 = np.sum((transfer(Hinv, p2) - p1) ** 2, axis=1) / sigma2
    d21, d12 = np.nan_to_num(d21, nan=np.inf), np.nan_to_num(d12, nan=np.inf)
    inl = (d21 < T_H) & (d12 < T_H)
    score = np.where(d21 < T_H, GAMMA - d21, 0).sum() + np.where(d12 < T_H, GAMMA - d12, 0).sum()
    return float(score), inl


def _score_f(F: np.ndarray, p1: np.ndarray, p2: np.ndarray, sigma2: np.ndarray) -> tuple[float, np.ndarray]:
    """ORB-SLAM CheckFundamental: point-to-epipolar-line distances in both images."""
    x1 = np.c_[p1, np.ones(len(p1))]
    x2 = np.c_[p2, np.ones(len(p2))]
    l2 = x1 @ F.T          # lines in image 2
    l1 = x2 @ F            # lines in image 1
    num2 = np.sum(l2 * x2, axis=1) ** 2
    num1 = np.sum(l1 * x1, axis=1) ** 2
    d2 = num2 / np.maximum(l2[:, 0] ** 2 + l2[:, 1] ** 2, 1e-12) / sigma2
    d1 = num1 / np.maximum(l1[:, 0] ** 2 + l1[:, 1] ** 2, 1e-12) / sigma2
    inl = (d1 < T_F) & (d2 < T_F)
    # The score uses Gamma (the homography's threshold) so both models are on one scale (ORB-SLAM).
    score = np.where(d2 < T_F, GAMMA - d2, 0).sum() + np.where(d1 < T_F, GAMMA - d1, 0).sum()
    return float(score), inl


def _motions_from_f(F: np.ndarray, K: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four (R, t) of E = K^T F K (Hartley & Zisserman, Result 9.19)."""
    E = K.T @ F @ K
    R1, R2, t = cv2.decomposeEssentialMat(E)
    t = t.reshape(3)
    return [(R1, t), (R1, -t), (R2, t), (R2, -t)]


def _motions_from_h(H: np.ndarray, K: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (R, t) of the homography's decompositions (Malis & Vargas; ORB-SLAM uses Faugeras'), t up to scale."""
    n, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
    return [(Rs[i], ts[i].reshape(3)) for i in range(n)]
