"""Local bundle adjustment (GTSAM) on a synthetic problem: perturbed poses and points, outliers."""

import numpy as np
import pytest

from slam.bundle_adjustment import BAProblem, BundleAdjustmentConfig, bundle_adjust, residual_chi2
from slam.geometry import inv_se3, project, rotation_angle_deg

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
BASELINE = 0.1


def _pose(yaw: float, t: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def _perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_m: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * np.radians(rot_deg)).as_matrix()
    D[:3, 3] = rng.normal(size=3) * trans_m
    return T @ D


def _scene(seed: int = 0, n_kf: int = 6, n_pts: int = 400, stereo_fraction: float = 0.5, px_noise: float = 0.5):
    """Keyframes along a 1.5 m sideways arc looking at points 3-8 m away; every point in every view."""
    rng = np.random.default_rng(seed)
    poses = {k: _pose(0.05 * k, np.array([0.3 * k, 0.02 * k, 0.0])) for k in range(n_kf)}
    pts = np.c_[rng.uniform(-3, 4.5, n_pts), rng.uniform(-2, 2, n_pts), rng.uniform(3, 8, n_pts)]
    kfs, pis, uvs, urs = [], [], [], []
    for k, T in poses.items():
        uv, z = project(K, inv_se3(T), pts)
        vis = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
        idx = np.nonzero(vis)[0]
        noisy = uv[idx] + rng.normal(size=(len(idx), 2)) * px_noise
        disp = K[0, 0] * BASELINE / z[idx] + rng.normal(size=len(idx)) * px_noise
        ur = np.where(rng.random(len(idx)) < stereo_fraction, noisy[:, 0] - disp, np.nan)
        kfs.append(np.full(len(idx), k))
        pis.append(idx)
        uvs.append(noisy)
        urs.append(ur)
    obs_kf, obs_pt, uv, ur = (np.concatenate(a) for a in (kfs, pis, uvs, urs))
    n = len(obs_kf)
    return poses, pts, BAProblem(poses={}, fixed={0}, points=pts.copy(), obs_kf=obs_kf.astype(np.int64),
                                 obs_pt=obs_pt.astype(np.int64), uv=uv, sigma_px=np.full(n, px_noise),
                                 u_right=ur, sigma_disp_px=np.full(n, px_noise)), rng


def _errors(poses_gt, poses_est):
    """Largest translation (m) and rotation (deg) error over keyframes."""
    t = max(np.linalg.norm(poses_est[k][:3, 3] - poses_gt[k][:3, 3]) for k in poses_est)
    r = max(rotation_angle_deg(poses_est[k][:3, :3].T @ poses_gt[k][:3, :3]) for k in poses_est)
    return t, r


def test_ba_recovers_perturbed_poses_and_points():
    gt, pts, pb, rng = _scene()
    pb.poses = {k: (T if k == 0 else _perturb(T, rng, 1.0, 0.05)) for k, T in gt.items()}
    pb.points = pts + rng.normal(size=pts.shape) * 0.1
    t0, r0 = _errors(gt, {k: pb.poses[k] for k in gt if k})
    res = bundle_adjust(pb, K, BASELINE, BundleAdjustmentConfig(iterations=10, refine_iterations=5))
    t1, r1 = _errors(gt, res.poses)
    assert t0 > 0.04 and r0 > 0.5  # the perturbation was real
    assert t1 < 0.01 and r1 < 0.2, (t1, r1)
    assert 0 not in res.poses  # the fixed keyframe is not returned as moved
    assert np.median(np.linalg.norm(res.points - pts, axis=1)) < 0.03
    assert res.chi2_after < res.chi2_before
    assert res.inlier.mean() > 0.97


def test_ba_rejects_injected_outliers():
    gt, pts, pb, rng = _scene(seed=1)
    n = len(pb.obs_kf)
    bad = rng.random(n) < 0.2
    bad &= pb.obs_kf != 0
    pb.uv = pb.uv.copy()
    pb.uv[bad] += rng.uniform(15, 40, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    pb.u_right = np.where(bad, pb.uv[:, 0] - 5.0, pb.u_right)
    pb.poses = {k: (T if k == 0 else _perturb(T, rng, 0.5, 0.03)) for k, T in gt.items()}
    res = bundle_adjust(pb, K, BASELINE, BundleAdjustmentConfig(iterations=10, refine_iterations=5))
    # Nearly every injected outlier is flagged, few good observations are.
    assert (~res.inlier[bad]).mean() > 0.97
    assert res.inlier[~bad].mean() > 0.9  # the 95 % chi-square bound drops ~5 % of good ones
    t1, r1 = _errors(gt, res.poses)
    assert t1 < 0.01 and r1 < 0.2, (t1, r1)


def test_residual_chi2_is_zero_at_truth_and_depth_term_counts():
    gt, pts, pb, _ = _scene(seed=2, px_noise=1e-9)
    pb.poses = gt
    pb.sigma_px[:] = pb.sigma_disp_px[:] = 1.0
    chi2, front = residual_chi2(gt, pts, pb, K, K[0, 0] * BASELINE)
    assert front.all() and chi2.max() < 1e-6
    # Moving a point along its ray changes only the disparity term of its stereo observations.
    o = int(np.nonzero(~np.isnan(pb.u_right))[0][0])
    p = pb.obs_pt[o]
    C = gt[pb.obs_kf[o]][:3, 3]
    moved = pts.copy()
    moved[p] = C + (pts[p] - C) * 1.5
    chi2_m, _ = residual_chi2(gt, moved, pb, K, K[0, 0] * BASELINE)
    assert chi2_m[o] > 5.0


@pytest.mark.parametrize("stereo_fraction", [0.0])
def test_monocular_observations_with_two_fixed_keyframes(stereo_fraction):
    """Without any depth the gauge needs scale too: two fixed keyframes, the rest recovered."""
    gt, pts, pb, rng = _scene(seed=3, stereo_fraction=stereo_fraction)
    pb.fixed = {0, 1}
    pb.poses = {k: (T if k in pb.fixed else _perturb(T, rng, 0.5, 0.03)) for k, T in gt.items()}
    pb.points = pts + rng.normal(size=pts.shape) * 0.05
    res = bundle_adjust(pb, K, BASELINE, BundleAdjustmentConfig(iterations=15, refine_iterations=5))
    t1, r1 = _errors(gt, res.poses)
    assert t1 < 0.01 and r1 < 0.2, (t1, r1)


@pytest.mark.parametrize("stereo_fraction,outliers", [(0.5, 0.0), (0.5, 0.15), (0.0, 0.1)])
def test_schur_solver_reaches_gtsam_minimum(stereo_fraction, outliers):
    """The numpy Schur-complement LM and gtsam's LM on the same factors: the same steps, the same answer."""
    gt, pts, pb, rng = _scene(seed=4, stereo_fraction=stereo_fraction)
    if stereo_fraction == 0.0:
        pb.fixed = {0, 1}
    bad = (rng.random(len(pb.obs_kf)) < outliers) & (pb.obs_kf != 0)
    pb.uv = pb.uv + bad[:, None] * rng.uniform(15, 40, (len(bad), 2)) * rng.choice([-1, 1], (len(bad), 2))
    pb.sigma_px = pb.sigma_px * rng.uniform(0.8, 2.0, len(pb.sigma_px))  # per-observation sigmas
    pb.poses = {k: (T if k in pb.fixed else _perturb(T, rng, 0.5, 0.03)) for k, T in gt.items()}
    pb.points = pts + rng.normal(size=pts.shape) * 0.05
    cfg = BundleAdjustmentConfig(iterations=10, refine_iterations=10)  # run to convergence
    a = bundle_adjust(pb, K, BASELINE, cfg.model_copy(update={"solver": "gtsam"}))
    b = bundle_adjust(pb, K, BASELINE, cfg)
    assert cfg.solver == "schur" and "failed" not in a.stats and "failed" not in b.stats
    assert np.array_equal(a.inlier, b.inlier)
    assert abs(a.chi2_after - b.chi2_after) < 1e-3 * a.chi2_after
    t, r = _errors(a.poses, b.poses)
    assert t < 1e-4 and r < 1e-3, (t, r)  # against the 30 mm, 0.5 deg perturbation
    # Points held by two or more inlier observations agree to a small part of their own error (both
    # stop at gtsam's 1e-5 relative decrease); one whose observations all fail the chi-square test is
    # free along its ray in either solver (the map erases those observations).
    held = np.bincount(pb.obs_pt[a.inlier], minlength=len(pts)) >= 2
    d = np.linalg.norm(a.points - b.points, axis=1)[held]
    assert held.mean() > 0.8 and np.median(d) < 1e-4
    assert (d < 0.05 * np.linalg.norm(a.points - pts, axis=1)[held]).all()


def test_bench_ba_solvers_agree_on_a_kitti_like_window():
    from app.bench_ba import bench_ba

    out = bench_ba((4,), repeats=1)[4]
    assert out["observations"] > 1000 and out["max_pose_diff_m"] < 1e-3
    assert abs(out["chi2_after"]["gtsam"] - out["chi2_after"]["schur"]) < 1e-2 * out["chi2_after"]["gtsam"]


def test_a_window_too_large_for_the_dense_schur_product_goes_to_gtsam(monkeypatch):
    import slam.bundle_adjustment as ba

    gt, pts, pb, rng = _scene(seed=5)
    pb.poses = {k: (T if k == 0 else _perturb(T, rng, 0.5, 0.03)) for k, T in gt.items()}
    cfg = BundleAdjustmentConfig(iterations=10, refine_iterations=5)
    assert bundle_adjust(pb, K, BASELINE, cfg).stats["solver"] == "schur"
    monkeypatch.setattr(ba, "SCHUR_MAX_DENSE_BYTES", 1000)
    res = bundle_adjust(pb, K, BASELINE, cfg)
    ref = bundle_adjust(pb, K, BASELINE, cfg.model_copy(update={"solver": "gtsam"}))
    assert res.stats["solver"] == "gtsam" and all(np.array_equal(res.poses[k], ref.poses[k]) for k in ref.poses)
    assert res.chi2_after < 0.5 * res.chi2_before
