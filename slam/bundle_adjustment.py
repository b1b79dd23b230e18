"""Local bundle adjustment in GTSAM: keyframe poses and map points on reprojection, with depth.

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

Poses are ``T_world_cam`` (4, 4) float64, points world metres. This module and
``slam.pose_graph`` are the homes of gtsam.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from pydantic import BaseModel, ConfigDict, Field

CHI2_MONO, CHI2_STEREO = 5.991, 7.815
WIDE_WINDOW_KEYFRAMES = 25
"""The default BA window of monocular mode (``BundleAdjustmentConfig.window_keyframes``)."""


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
    ids = np.unique(pb.obs_kf)
    R = np.zeros((len(pb.obs_kf), 3, 3))
    t = np.zeros((len(pb.obs_kf), 3))
    for k in ids.tolist():
        sel = pb.obs_kf == k
        R[sel], t[sel] = poses[k][:3, :3], poses[k][:3, 3]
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
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    bf = fx * baseline_m
    cal_m = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
    cal_s = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, max(baseline_m, 1e-6))
    stereo = ~np.isnan(pb.u_right)
    chi2_0, _ = residual_chi2(pb.poses, pb.points, pb, K, bf)

    values = gtsam.Values()
    for k, T in pb.poses.items():
        values.insert(X(k), gtsam.Pose3(T))
    for i, p in enumerate(pb.points):
        values.insert(L(i), p)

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
    ok_obs = np.ones(len(pb.obs_kf), bool)
    iterations = 0
    # Integer keys computed once (gtsam's Symbol is chr << 56 | index): a third cheaper than X() / L() per factor.
    xk = (np.int64(ord("x")) << 56 | pb.obs_kf.astype(np.int64)).tolist()
    lk = (np.int64(ord("l")) << 56 | pb.obs_pt.astype(np.int64)).tolist()
    st = stereo.tolist()
    uv, ur, ko = pb.uv.tolist(), pb.u_right.tolist(), key_of.tolist()
    factors = []
    for o in range(len(xk)):
        if st[o]:
            factors.append(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(uv[o][0], ur[o], uv[o][1]), models[ko[o]],
                                                       xk[o], lk[o], cal_s))
        else:
            factors.append(gtsam.GenericProjectionFactorCal3_S2(pb.uv[o], models[ko[o]], xk[o], lk[o], cal_m))
    priors = [gtsam.PriorFactorPose3(X(k), gtsam.Pose3(pb.poses[k]), fixed_noise) for k in pb.fixed]
    # Points first, then poses: the elimination is then the Schur complement on the poses.
    ordering = gtsam.Ordering()
    for i in range(len(pb.points)):
        ordering.push_back(L(i))
    for k in pb.poses:
        ordering.push_back(X(k))
    t_build = (time.perf_counter() - t0) * 1000.0

    def solve(use: np.ndarray, iters: int, initial: gtsam.Values) -> gtsam.Values:
        nonlocal iterations
        g = gtsam.NonlinearFactorGraph()
        for f in priors:
            g.add(f)
        for o in np.nonzero(use)[0].tolist():
            g.add(factors[o])
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(iters)
        params.setOrdering(ordering)
        # Sequential Cholesky: the same solution as the multifrontal default on these problems
        # (a few poses, ~1000 points eliminated first), 13 % less CPU on a KITTI 06 window.
        params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
        opt = gtsam.LevenbergMarquardtOptimizer(g, initial, params)
        out = opt.optimize()
        iterations += int(opt.iterations())
        return out

    def read(v: gtsam.Values) -> tuple[dict[int, np.ndarray], np.ndarray]:
        poses = {k: (pb.poses[k] if k in pb.fixed else v.atPose3(X(k)).matrix()) for k in pb.poses}
        # extractPoint3 returns every Point3 of the values in key order, i.e. L(0), L(1), ...
        pts = np.asarray(gtsam.utilities.extractPoint3(v)).reshape(-1, 3)
        return poses, pts

    try:
        v1 = solve(ok_obs, cfg.iterations, values)
        poses, pts = read(v1)
        chi2, front = residual_chi2(poses, pts, pb, K, bf)
        inlier = front & (chi2 < np.where(stereo, CHI2_STEREO, CHI2_MONO))
        if cfg.refine_iterations and inlier.sum() >= 6:
            v2 = solve(inlier, cfg.refine_iterations, v1)
            poses, pts = read(v2)
            chi2, front = residual_chi2(poses, pts, pb, K, bf)
            inlier = front & (chi2 < np.where(stereo, CHI2_STEREO, CHI2_MONO))
    except RuntimeError:
        # An indeterminate system (a point seen once, without depth): keep the input unchanged.
        return BAResult({k: T for k, T in pb.poses.items() if k not in pb.fixed}, pb.points.copy(),
                        np.ones(len(pb.obs_kf), bool), float(chi2_0.sum()), float(chi2_0.sum()),
                        (time.perf_counter() - t0) * 1000.0, {"failed": True})
    free = {k: T for k, T in poses.items() if k not in pb.fixed}
    return BAResult(free, pts, inlier, float(chi2_0.sum()), float(chi2[inlier].sum()),
                    (time.perf_counter() - t0) * 1000.0,
                    {"iterations": iterations, "build_ms": t_build, "observations": len(pb.obs_kf), "outliers": int((~inlier).sum()),
                     "free_keyframes": len(free), "fixed_keyframes": len(pb.fixed), "points": len(pb.points)})
