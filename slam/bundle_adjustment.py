"""Local bundle adjustment: keyframe poses and map points on reprojection, with depth.

The problem is ORB-SLAM's ``LocalBundleAdjustment`` (Mur-Artal and Tardos 2017, Sec. IV): the
window's keyframe poses and the points they observe are variables; keyframes outside the window
that also observe those points are held fixed (a tight prior). Every observation is a
reprojection factor with sigma = scale_factor ** octave and a Huber kernel (delta = sqrt of the
95 % chi-square bound: 5.991 for 2 dof, 7.815 for 3 dof). An observation whose keypoint has a
depth also constrains the point along the ray: it becomes a stereo factor whose right-image
coordinate is u_R = u - f b / z (ORB-SLAM2's stereo/RGB-D edge; b is the real baseline of a
stereo camera or a virtual one). The disparity f b / z carries the depth source's noise model
(the caller converts a depth sigma to pixels: sigma_d = f b sigma_z / z^2), and since u_R is
measured as u - d, its error shares the keypoint's: the covariance of (u, u_R, v) is
[[s^2, s^2, 0], [s^2, s^2 + sigma_d^2, 0], [0, 0, s^2]] rather than ORB-SLAM2's diagonal,
so an exact depth sensor constrains depth exactly and a noisy one loosely. After a robust
solve, observations whose chi-square exceeds the bound (or whose point is behind the camera) are
dropped and the solve repeats once, as ORB-SLAM does; the observations that still fail are
reported as outliers for the map to erase.

Two solvers of the same problem (``BundleAdjustmentConfig.solver``): ``_SchurLM``, Levenberg-Marquardt
on the reduced camera system in vectorised numpy (the default), and ``_GtsamLM``, the problem as gtsam
factors solved by gtsam's Levenberg-Marquardt. The first takes the second's steps, at 0.3-0.5 of its
time on KITTI windows (``semslam bench ba``).

Poses are ``T_world_cam`` (4, 4) float64, points world metres. This module and
``slam.pose_graph`` are the homes of gtsam.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger(__name__)

CHI2_MONO, CHI2_STEREO = 5.991, 7.815
WIDE_WINDOW_KEYFRAMES = 25
"""The default BA window of monocular mode (``BundleAdjustmentConfig.window_keyframes``)."""
SCHUR_MAX_DENSE_BYTES = 512 * 2**20
"""The numpy solver keeps the Schur product's factor dense, 6 (C + 1) x 3 P float64 for C free keyframes and P
points (about 10 MB for KITTI 07's 25-keyframe windows); a window beyond this goes to gtsam's sparse elimination."""


class BundleAdjustmentConfig(BaseModel):
    """Local bundle adjustment settings."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    """Run local BA on every new keyframe (off: points are only fused, poses only tracked)."""
    window_keyframes: int | None = Field(None, ge=1)
    """Keyframes optimised together: the new one and its strongest covisible keyframes. None: 5 where
    keypoints have depth, and ``WIDE_WINDOW_KEYFRAMES`` in monocular mode, where only the overlap of
    the window's keyframes carries the scale (ORB-SLAM's window is every covisible keyframe). On KITTI
    07 frames 0-159 (``--depth mono``, starts 0-4, ``--sync``) ATE Sim(3) was 0.400 0.406 0.502 1.367
    0.418 m with 5, 0.376 0.346 0.374 1.207 0.366 with 15 and 0.341 0.332 0.364 1.199 0.334 with 25.
    With the shipped network there: 0.245 0.246 0.290 0.402 0.316 m at scale 0.81-0.87 with 5,
    0.198 0.311 0.332 0.295 0.218 (0.91-0.96) with 15, 0.226 0.185 0.328 0.279 0.239 (0.92-0.97) with
    25, so ``configs/kitti_mono.yaml`` sets 25; on the synthetic loop with learned-like drifting depth
    (``semslam bench mapping``) 10 or more lose a third of BA's gain (ATE Sim(3) 0.024 -> 0.035 m), so
    learned depth keeps 5 elsewhere. KITTI 06 stereo: 5, 10 and 15 give ATE SE(3) 0.0785, 0.0847 and
    0.0783 m."""
    min_covisibility: int = Field(15, ge=1)
    """Covisibility weight (shared points) for a keyframe to enter the window."""
    max_fixed_keyframes: int = Field(5, ge=0)
    """Keyframes outside the window that see its points are held fixed; at most this many, most shared first."""
    iterations: int = Field(2, ge=1)
    """Levenberg-Marquardt iterations of the robust solve."""
    refine_iterations: int = Field(1, ge=0)
    """Iterations of the second solve, without the outliers (0 skips it)."""
    solver: Literal["schur", "gtsam"] = "schur"
    """``schur``: Levenberg-Marquardt on the reduced camera system in vectorised numpy (``_SchurLM``);
    ``gtsam``: the same problem as gtsam factors, solved by gtsam's Levenberg-Marquardt with the same
    parameters (and schur hands a window past ``SCHUR_MAX_DENSE_BYTES`` to gtsam). Both reach the same minimum; on the 71 windows of a KITTI 07 run (up to 25 free
    keyframes, 12k observations) schur took 142 against gtsam's 394 ms a window, alternating, on one
    BLAS thread (gtsam 258-450 ms and schur 120-180 ms as the host's speed moved)."""
    depth_max_baselines: float = Field(40.0, ge=0)
    """A keypoint's depth enters BA only closer than this many (real or virtual) baselines (ORB-SLAM2: 35-40)."""


@dataclass
class BAProblem:
    """One local BA problem.

    poses: keyframe id -> T_world_cam (4, 4) float64, every keyframe observed below; fixed: the
    ids held fixed. points: (P, 3) float64 world metres. Observations (O of them): obs_kf (O,)
    keyframe ids, obs_pt (O,) rows of ``points``, uv (O, 2) float64 undistorted pixels, sigma_px
    (O,) keypoint sigma, u_right (O,) float64 right-image u (NaN: monocular observation),
    sigma_right_px (O,) sigma of u_right.
    """

    poses: dict[int, np.ndarray]
    fixed: set[int]
    points: np.ndarray
    obs_kf: np.ndarray
    obs_pt: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    u_right: np.ndarray
    sigma_disp_px: np.ndarray


@dataclass
class BAResult:
    """poses: id -> optimised T_world_cam of the free keyframes. points: (P, 3). inlier: (O,) bool."""

    poses: dict[int, np.ndarray]
    points: np.ndarray
    inlier: np.ndarray
    chi2_before: float
    chi2_after: float
    time_ms: float
    stats: dict = field(default_factory=dict)


def residual_chi2(poses: dict[int, np.ndarray], points: np.ndarray, pb: BAProblem, K: np.ndarray,
                  bf: float) -> tuple[np.ndarray, np.ndarray]:
    """Whitened squared error (O,) of every observation, and whether its point is in front (O,) bool."""
    ids, kfi = np.unique(pb.obs_kf, return_inverse=True)
    T = np.stack([poses[k] for k in ids.tolist()] + [np.eye(4)])
    R, t = T[kfi.reshape(-1), :3, :3], T[kfi.reshape(-1), :3, 3]
    p = np.einsum("nji,nj->ni", R, points[pb.obs_pt] - t)
    z = p[:, 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u = K[0, 0] * p[:, 0] / zs + K[0, 2]
    v = K[1, 1] * p[:, 1] / zs + K[1, 2]
    chi2 = ((u - pb.uv[:, 0]) ** 2 + (v - pb.uv[:, 1]) ** 2) / pb.sigma_px ** 2
    st = ~np.isnan(pb.u_right)
    # Disparity residual: e_uR - e_u, independent of the keypoint error (module docstring).
    e_d = (u - bf / zs - np.nan_to_num(pb.u_right)) - (u - pb.uv[:, 0])
    chi2 = chi2 + np.where(st, e_d ** 2 / pb.sigma_disp_px ** 2, 0.0)
    return chi2, z > 1e-3


_NOISE_MODELS: dict[tuple[int, int], object] = {}
"""Robust noise models by quantised (log keypoint sigma, log disparity sigma), kept across solves:
building them was a fifth of a KITTI 07 BA's CPU, and consecutive windows share most sigmas."""


def _noise_model(q_s: int, q_d: int):
    """The Huber-robust model of sigma exp(q_s / 1000) px (and disparity sigma exp(q_d / 1000) px;
    q_d = -10**9: a monocular observation)."""
    model = _NOISE_MODELS.get((q_s, q_d))
    if model is None:
        if len(_NOISE_MODELS) >= 100_000:
            _NOISE_MODELS.clear()
        s = float(np.exp(q_s / 1000))
        if q_d == -10**9:
            base = gtsam.noiseModel.Isotropic.Sigma(2, s)
        else:
            sd = float(np.exp(q_d / 1000))
            base = gtsam.noiseModel.Gaussian.Covariance(np.array([[s * s, s * s, 0], [s * s, s * s + sd * sd, 0], [0, 0, s * s]]))
        delta = np.sqrt(CHI2_MONO if q_d == -10**9 else CHI2_STEREO)
        model = _NOISE_MODELS[(q_s, q_d)] = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(delta), base)
    return model


def bundle_adjust(pb: BAProblem, K: np.ndarray, baseline_m: float, cfg: BundleAdjustmentConfig) -> BAResult:
    """Solve ``pb`` (module docstring). K: (3, 3) float64; baseline_m: of the stereo factors (real or virtual)."""
    t0 = time.perf_counter()
    bf = K[0, 0] * baseline_m
    bound = np.where(np.isnan(pb.u_right), CHI2_MONO, CHI2_STEREO)
    chi2_0, _ = residual_chi2(pb.poses, pb.points, pb, K, bf)

    n_free = sum(k not in pb.fixed for k in pb.poses)
    solver = cfg.solver
    if solver == "schur" and 6 * (n_free + 1) * 3 * len(pb.points) * 8 > SCHUR_MAX_DENSE_BYTES:
        log.info("local BA: %d keyframes and %d points are too many for the dense Schur product; solved by gtsam", n_free, len(pb.points))
        solver = "gtsam"
    try:
        solve = _SchurLM(pb, K, bf).solve if solver == "schur" else _GtsamLM(pb, K, baseline_m).solve
        t_build = (time.perf_counter() - t0) * 1000.0
        poses, pts, iterations = solve(np.ones(len(pb.obs_kf), bool), cfg.iterations, pb.poses, pb.points)
        chi2, front = residual_chi2(poses, pts, pb, K, bf)
        inlier = front & (chi2 < bound)
        if cfg.refine_iterations and inlier.sum() >= 6:
            poses, pts, it2 = solve(inlier, cfg.refine_iterations, poses, pts)
            iterations += it2
            chi2, front = residual_chi2(poses, pts, pb, K, bf)
            inlier = front & (chi2 < bound)
    except (RuntimeError, np.linalg.LinAlgError):
        # An indeterminate system (a point seen once, without depth): keep the input unchanged.
        return BAResult({k: T for k, T in pb.poses.items() if k not in pb.fixed}, pb.points.copy(),
                        np.ones(len(pb.obs_kf), bool), float(chi2_0.sum()), float(chi2_0.sum()),
                        (time.perf_counter() - t0) * 1000.0, {"failed": True})
    free = {k: T for k, T in poses.items() if k not in pb.fixed}
    return BAResult(free, pts, inlier, float(chi2_0.sum()), float(chi2[inlier].sum()),
                    (time.perf_counter() - t0) * 1000.0,
                    {"solver": solver, "iterations": iterations, "build_ms": t_build, "observations": len(pb.obs_kf), "outliers": int((~inlier).sum()),
                     "free_keyframes": len(free), "fixed_keyframes": len(pb.fixed), "points": len(pb.points)})


class _GtsamLM:
    """The problem as gtsam factors (``GenericStereoFactor3D`` / ``GenericProjectionFactorCal3_S2``, a
    Huber-robust noise model each), solved by gtsam's Levenberg-Marquardt with points ordered first."""

    def __init__(self, pb: BAProblem, K: np.ndarray, baseline_m: float):
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        cal_m = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
        cal_s = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, max(baseline_m, 1e-6))
        stereo = ~np.isnan(pb.u_right)
        # One noise model per distinct (keypoint sigma, disparity sigma), sigmas rounded to 0.1 %.
        q_s = np.round(np.log(pb.sigma_px) * 1000).astype(np.int64)
        q_d = np.where(stereo, np.round(np.log(np.where(stereo, pb.sigma_disp_px, 1.0)) * 1000), -10**9).astype(np.int64)
        # One int64 per pair, q_s * 2**41 + q_d + 2**40 (|q_d| < 2**40): a 1-D unique, 12 ms less than the rows' one.
        codes, key_of = np.unique(q_s << 41 | (q_d + (1 << 40)), return_inverse=True)
        keys = np.stack([codes >> 41, (codes & ((1 << 41) - 1)) - (1 << 40)], 1)
        key_of = key_of.reshape(-1)
        # The factors are built once; the second solve reuses those of the inliers. Inside the Huber
        # threshold the kernel is quadratic, so with the outliers gone it is the plain least squares
        # that ORB-SLAM's second pass solves.
        models = [_noise_model(q_s_, q_d_) for q_s_, q_d_ in keys.tolist()]
        fixed_noise = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        # Integer keys computed once (gtsam's Symbol is chr << 56 | index): a third cheaper than X() / L() per factor.
        xk = (np.int64(ord("x")) << 56 | pb.obs_kf.astype(np.int64)).tolist()
        lk = (np.int64(ord("l")) << 56 | pb.obs_pt.astype(np.int64)).tolist()
        st = stereo.tolist()
        uv, ur, ko = pb.uv.tolist(), pb.u_right.tolist(), key_of.tolist()
        self.factors = []
        for o in range(len(xk)):
            if st[o]:
                self.factors.append(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(uv[o][0], ur[o], uv[o][1]), models[ko[o]],
                                                                xk[o], lk[o], cal_s))
            else:
                self.factors.append(gtsam.GenericProjectionFactorCal3_S2(pb.uv[o], models[ko[o]], xk[o], lk[o], cal_m))
        self.priors = [gtsam.PriorFactorPose3(X(k), gtsam.Pose3(pb.poses[k]), fixed_noise) for k in pb.fixed]
        # Points first, then poses: the elimination is then the Schur complement on the poses.
        self.ordering = gtsam.Ordering()
        for i in range(len(pb.points)):
            self.ordering.push_back(L(i))
        for k in pb.poses:
            self.ordering.push_back(X(k))
        self.pb = pb

    def solve(self, use: np.ndarray, iters: int, poses: dict[int, np.ndarray], points: np.ndarray
              ) -> tuple[dict[int, np.ndarray], np.ndarray, int]:
        g = gtsam.NonlinearFactorGraph()
        for f in self.priors:
            g.add(f)
        for o in np.nonzero(use)[0].tolist():
            g.add(self.factors[o])
        initial = gtsam.Values()
        for k, T in poses.items():
            initial.insert(X(k), gtsam.Pose3(T))
        for i, p in enumerate(points):
            initial.insert(L(i), p)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(iters)
        params.setOrdering(self.ordering)
        # Sequential Cholesky: the same solution as the multifrontal default on these problems
        # (a few poses, ~1000 points eliminated first), 13 % less CPU on a KITTI 06 window.
        params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
        opt = gtsam.LevenbergMarquardtOptimizer(g, initial, params)
        v = opt.optimize()
        out = {k: (self.pb.poses[k] if k in self.pb.fixed else v.atPose3(X(k)).matrix()) for k in poses}
        # extractPoint3 returns every Point3 of the values in key order, i.e. L(0), L(1), ...
        return out, np.asarray(gtsam.utilities.extractPoint3(v)).reshape(-1, 3), int(opt.iterations())


def _huber(n2: np.ndarray, k2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Huber's loss of the whitened error norm and its IRLS weight (gtsam's ``mEstimator.Huber``)."""
    n = np.sqrt(n2)
    k = np.sqrt(k2)
    inside = n <= k
    return np.where(inside, 0.5 * n2, k * n - 0.5 * k2), np.where(inside, 1.0, k / np.maximum(n, 1e-300))


class _SchurLM:
    """Levenberg-Marquardt on the reduced camera system, vectorised over observations.

    The normal equations of BA are [[Hcc, Hcp], [Hpc, Hpp]] with Hpp block-diagonal (one 3 x 3 block a
    point), so the points are eliminated first, S = Hcc - Hcp Hpp^-1 Hpc (the Schur complement of
    Triggs et al., "Bundle adjustment: a modern synthesis", 2000, Sec. 6.1; what ORB-SLAM's g2o and
    gtsam's points-first ordering do), S solved by Cholesky, the points back-substituted. The steps
    are gtsam's ``LevenbergMarquardtOptimizer`` with default parameters: damping H + lambda I,
    lambda from 1e-5, divided by 10 after a step that lowers the error and multiplied by 10 after one
    that does not (given up past 1e5), a step accepted when its error decrease is at least 1e-3 of
    the linear model's, stopping when the error falls by less than 1e-5 of itself. Robust kernels by
    reweighting (gtsam's ``Robust`` noise model), poses retracted as T Exp(xi), xi = (omega, v) (gtsam's
    ``Pose3.retract``). Whitened residuals per observation: (e_u / s, e_v / s, (d - d_meas) / sigma_d)
    with d = f b / z the disparity: the same chi-square as the correlated (u, u_R, v) model of the
    module docstring.
    """

    LAMBDA0 = 1e-5
    """gtsam's ``lambdaInitial``."""

    def __init__(self, pb: BAProblem, K: np.ndarray, bf: float):
        self.pb, self.bf = pb, bf
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.ids = list(pb.poses)
        self.free = [k for k in self.ids if k not in pb.fixed]
        lut = np.full(max(self.ids) + 1, -1, np.int64)
        lut[self.ids] = np.arange(len(self.ids))
        self.kf_index = lut[pb.obs_kf]
        free_of = np.full(len(self.ids), -1, np.int64)
        free_of[lut[self.free]] = np.arange(len(self.free))
        self.free_index = free_of[self.kf_index]

    def solve(self, use: np.ndarray, iters: int, poses: dict[int, np.ndarray], points: np.ndarray
              ) -> tuple[dict[int, np.ndarray], np.ndarray, int]:
        """Up to ``iters`` LM steps on the observations ``use`` (O,) bool from ``poses`` and ``points``;
        returns the poses (the fixed ones unchanged), the points and the steps taken.

        Per-observation quantities are laid out structure-of-arrays, (rows, cols, n) with the
        observation last, so that each small product is one vectorised pass (a sixth of the time
        of (n, rows, cols) batches). Observations of fixed keyframes go to a dummy camera C whose
        rows are dropped, so nothing is gathered per step."""
        pb, bf = self.pb, self.bf
        o = np.flatnonzero(use)
        o = o[np.argsort(pb.obs_pt[o], kind="stable")]  # sorted by point: the point sums are contiguous
        C, P, n = len(self.free), len(points), len(o)
        kfi, pt = self.kf_index[o], pb.obs_pt[o]
        cam = np.where(self.free_index[o] >= 0, self.free_index[o], C)
        p_starts, p_keys = _runs(pt)
        onehot = np.zeros((n, C + 1))  # camera sums as one product
        onehot[np.arange(n), cam] = 1.0
        # Flat positions of Z's (6, 3) block of each observation in the (6 (C + 1), 3 P) matrix.
        flat = ((cam[:, None, None] * 6 + np.arange(6)[None, :, None]) * (3 * P)
                + pt[:, None, None] * 3 + np.arange(3)[None, None, :]).reshape(-1)
        stereo = ~np.isnan(pb.u_right[o])
        k2 = np.where(stereo, CHI2_STEREO, CHI2_MONO)
        s = pb.sigma_px[o]
        sd = np.where(stereo, pb.sigma_disp_px[o], 1.0)
        u_m, v_m = pb.uv[o, 0], pb.uv[o, 1]
        d_m = np.where(stereo, u_m - np.nan_to_num(pb.u_right[o]), 0.0)
        T = np.stack([poses[k] for k in self.ids])
        R, t, X = T[:, :3, :3].copy(), T[:, :3, 3].copy(), points.copy()
        index_of = {k: i for i, k in enumerate(self.ids)}

        def evaluate(R, t, X):
            Ro = np.ascontiguousarray(np.moveaxis(R[kfi], 0, -1))  # (3, 3, n), contiguous for the products below
            pc = np.einsum("jin,jn->in", Ro, (X[pt] - t[kfi]).T)  # R^T (X - t)
            z = pc[2]
            iz = 1.0 / np.where(np.abs(z) > 1e-9, z, 1e-9)
            xz, yz = pc[0] * iz, pc[1] * iz
            r = np.stack([(self.fx * xz + self.cx - u_m) / s, (self.fy * yz + self.cy - v_m) / s,
                          np.where(stereo, (bf * iz - d_m) / sd, 0.0)])
            rho, w = _huber(np.einsum("in,in->n", r, r), k2)
            return float(rho.sum()), (r, w, xz, yz, iz, Ro)

        E, lin = evaluate(R, t, X)
        lam, it = self.LAMBDA0, 0
        diag = np.arange(6 * C)
        # Buffers written in place each step (fresh large arrays cost page faults on every step):
        # Jc's structural zeros stay zero, and Z always fills the same entries of Zd.
        Jc, Jpr = np.zeros((3, 6, n)), np.zeros((3, 4, n))
        Zd_flat = np.zeros(6 * (C + 1) * 3 * P)
        Zd = Zd_flat.reshape(6 * (C + 1), 3 * P)[:6 * C]
        while it < iters:
            it += 1
            r, w, xz, yz, iz, Ro = lin
            sw = np.sqrt(w)
            a, b = sw * self.fx / s, sw * self.fy / s  # d(r_u)/d(x/z), d(r_v)/d(y/z), whitened and weighted
            c = np.where(stereo, -sw * bf / sd, 0.0)   # d(r_d)/d(1/z)
            # Jc (3 residuals, 6 = omega, v, n): d p_c / d omega = [p_c]x, d p_c / d v = -I, and
            # d p_c / d X = R^T, each times the projection's Jacobian row.
            Jc[0, 0], Jc[0, 1], Jc[0, 2] = a * xz * yz, -a * (1 + xz * xz), a * yz
            Jc[1, 0], Jc[1, 1], Jc[1, 2] = b * (1 + yz * yz), -b * xz * yz, -b * xz
            Jc[2, 0], Jc[2, 1] = -c * iz * yz, c * iz * xz
            Jc[0, 3], Jc[0, 5] = -a * iz, a * iz * xz
            Jc[1, 4], Jc[1, 5] = -b * iz, b * iz * yz
            Jc[2, 5] = -c * iz * iz
            # Jpr: the point's Jacobian and the weighted residual.
            Jpr[:, :3] = -np.einsum("kmn,jmn->kjn", np.ascontiguousarray(Jc[:, 3:]), Ro)
            Jpr[:, 3] = r * sw
            Hc6 = np.einsum("kin,kjn->ijn", Jc, Jc)
            Hcpr = np.einsum("kin,kjn->ijn", Jc, Jpr)  # (6, 4, n): Hcp and the camera gradient
            Hc = (np.concatenate([Hc6, Hcpr[:, 3:]], 1).reshape(42, n) @ onehot).reshape(6, 7, C + 1)[:, :, :C]
            Hcc, bc = np.moveaxis(Hc[:, :6], 2, 0), Hc[:, 6].T.reshape(-1)
            Hcp = np.ascontiguousarray(np.moveaxis(Hcpr[:, :3], 2, 0))  # (n, 6, 3)
            Hp = np.zeros((P, 3, 4))
            if n:
                Hp[p_keys] = np.moveaxis(np.add.reduceat(np.einsum("kin,kjn->ijn", Jpr[:, :3], Jpr), p_starts, axis=2), 2, 0)
            Hpp, bp = Hp[:, :, :3], Hp[:, :, 3]
            while True:
                try:
                    # S = Hcc - Hcp Hpp^-1 Hpc = Hcc - Z Z^T with Z = Hcp M^-T, Hpp + lam I = M M^T (Cholesky).
                    Minv = np.linalg.inv(np.linalg.cholesky(Hpp + lam * np.eye(3)))
                    Z = Hcp @ np.transpose(Minv, (0, 2, 1))[pt]  # (n, 6, 3)
                    Zd_flat[flat] = Z.reshape(-1)
                    S = -(Zd @ Zd.T)
                    S[diag, diag] += lam
                    for j in range(C):
                        S[6 * j:6 * j + 6, 6 * j:6 * j + 6] += Hcc[j]
                    g = bc - Zd @ np.einsum("pij,pj->pi", Minv, bp).reshape(-1)
                    dc = -_cho_solve(S, g)
                    dcs = np.zeros((C + 1, 6))
                    dcs[:C] = dc.reshape(C, 6)
                    dc_obs = dcs[cam]  # (n, 6)
                    dco = dc_obs.T
                    hd = np.zeros((P, 3))
                    if n:
                        hd[p_keys] = np.add.reduceat(np.einsum("nij,ni->nj", Hcp, dc_obs), p_starts, axis=0)
                    dX = np.einsum("pji,pj->pi", Minv, np.einsum("pij,pj->pi", Minv, -bp - hd))
                    if not (np.isfinite(dc).all() and np.isfinite(dX).all()):
                        raise np.linalg.LinAlgError("a non-finite step")
                except np.linalg.LinAlgError:
                    # Not positive definite at this damping (gtsam: an indeterminant system): damp more.
                    lam *= 10.0
                    if lam > 1e5:
                        converged = True
                        break
                    continue
                Rn, tn = R.copy(), t.copy()
                for j, k in enumerate(self.free):
                    i = index_of[k]
                    Tn = gtsam.Pose3(_se3(R[i], t[i])).retract(dcs[j]).matrix()
                    Rn[i], tn[i] = Tn[:3, :3], Tn[:3, 3]
                Xn = X + dX
                En, lin_n = evaluate(Rn, tn, Xn)
                # The linear model's decrease -(g . delta + |J delta|^2 / 2), J delta per observation.
                Jd = np.einsum("kjn,jn->kn", Jc, dco) + np.einsum("kjn,jn->kn", Jpr[:, :3], dX[pt].T)
                predicted = -(float(np.einsum("kn,kn->", Jpr[:, 3], Jd)) + 0.5 * float(np.einsum("kn,kn->", Jd, Jd)))
                if En < E and E - En >= 1e-3 * predicted:
                    converged = E - En < 1e-5 * E
                    R, t, X, E, lin = Rn, tn, Xn, En, lin_n
                    lam /= 10.0
                    break
                lam *= 10.0
                if lam > 1e5:
                    converged = True
                    break
            if converged:
                break
        out = {k: (poses[k] if k in pb.fixed else _se3(R[i], t[i])) for i, k in enumerate(self.ids)}
        return out, X, it


def _runs(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and values of the runs of equal values in the sorted ``key``, for ``np.add.reduceat``."""
    if not len(key):
        return np.zeros(0, np.int64), key
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    return starts, key[starts]


def _cho_solve(S: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve S x = g, S symmetric positive definite (``np.linalg.LinAlgError`` if it is not)."""
    from scipy.linalg import cho_factor, cho_solve

    if S.shape[0] == 0:
        return np.zeros(0)
    return cho_solve(cho_factor(S, overwrite_a=True, check_finite=False), g, check_finite=False)


def _se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T

