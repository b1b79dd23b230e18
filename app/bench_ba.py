"""``semslam bench ba``: local BA's two solvers on the same synthetic windows, time and agreement.

A window like a KITTI run's (the car driving forward about 1 m a keyframe, points 4-40 m ahead on
both sides of the road, each tracked over 2-8 consecutive keyframes, a keypoint depth on most
observations as the depth network gives them, 2 % outliers): ``n`` free keyframes after
``fixed`` fixed ones, about 100 points a keyframe. Both solvers get the same problem from the same
perturbed start (0.3 deg, 5 cm per pose; 10 cm per point) and the preset's iterations (2 + 1);
reported per window size: the median wall time of ``repeats`` solves each (alternating), the
largest pose difference between the two results, and each result's chi-square.
"""

from __future__ import annotations

import time

import numpy as np
import threadpoolctl
from rich.table import Table

from app.console import rich_console
from slam.bundle_adjustment import BAProblem, BundleAdjustmentConfig, bundle_adjust
from slam.geometry import inv_se3, project

K = np.array([[718.856, 0.0, 607.19], [0.0, 718.856, 185.22], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 1241, 376
VIRTUAL_BASELINE_M = 0.1


def _rot(rng: np.random.Generator, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rng.normal(size=3) * np.radians(deg)).as_matrix()


def window(n_free: int, n_fixed: int = 5, points_per_kf: int = 100, seed: int = 0) -> tuple[BAProblem, dict[int, np.ndarray], np.ndarray]:
    """A perturbed synthetic window (module docstring): (problem, true poses, true points)."""
    rng = np.random.default_rng(seed)
    n_kf = n_free + n_fixed
    poses = {}
    for k in range(n_kf):  # forward along z with a slow left turn and a little wobble
        T = np.eye(4)
        yaw = 0.01 * k
        T[:3, :3] = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]) @ _rot(rng, 0.2)
        T[:3, 3] = [5.0 * np.sin(yaw), 0.02 * rng.normal(), 1.0 * k]
        poses[k] = T
    T_cw = {k: inv_se3(T) for k, T in poses.items()}
    obs_kf, obs_pt, uv, ur, sig, sig_d, pts = [], [], [], [], [], [], []
    for k in range(n_kf):
        for _ in range(points_per_kf):
            z = rng.uniform(4, 40)
            c = np.array([rng.uniform(-0.9, 0.9) * z * WIDTH / (2 * K[0, 0]), rng.uniform(-0.9, 0.9) * z * HEIGHT / (2 * K[1, 1]), z])
            X = poses[k][:3, :3] @ c + poses[k][:3, 3]
            track = range(k, min(n_kf, k + int(rng.integers(2, 9))))
            seen = []
            for j in track:
                p, zj = project(K, T_cw[j], X[None])
                if zj[0] > 1 and 0 <= p[0, 0] < WIDTH and 0 <= p[0, 1] < HEIGHT:
                    seen.append((j, p[0], zj[0]))
            if len(seen) < 2:
                continue
            i = len(pts)
            pts.append(X)
            for j, p, zj in seen:
                octave = int(rng.integers(0, 4))
                s = 1.2 ** octave
                q = p + rng.normal(size=2) * s
                if rng.random() < 0.02:
                    q = q + rng.uniform(10, 30, 2) * rng.choice([-1, 1], 2)
                obs_kf.append(j)
                obs_pt.append(i)
                uv.append(q)
                sig.append(s)
                if rng.random() < 0.9:  # a learned depth, 20 % noise, as a disparity on the virtual baseline
                    zd = zj * (1 + 0.2 * rng.normal())
                    sd = K[0, 0] * VIRTUAL_BASELINE_M * 0.2 / max(zd, 1.0)
                    ur.append(q[0] - K[0, 0] * VIRTUAL_BASELINE_M / max(zd, 1.0))
                    sig_d.append(sd)
                else:
                    ur.append(np.nan)
                    sig_d.append(1.0)
    pts = np.array(pts)
    start = {k: (T if k < n_fixed else T @ _pert(rng)) for k, T in poses.items()}
    pb = BAProblem(poses=start, fixed=set(range(n_fixed)), points=pts + rng.normal(size=pts.shape) * 0.1,
                   obs_kf=np.array(obs_kf, np.int64), obs_pt=np.array(obs_pt, np.int64), uv=np.array(uv),
                   sigma_px=np.array(sig), u_right=np.array(ur), sigma_disp_px=np.array(sig_d))
    return pb, poses, pts


def _pert(rng: np.random.Generator) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3] = _rot(rng, 0.3)
    D[:3, 3] = rng.normal(size=3) * 0.05
    return D


def _max_pose_diff(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> float:
    return max(float(np.linalg.norm(a[k][:3, 3] - b[k][:3, 3])) for k in a)


def bench_ba(sizes: tuple[int, ...] = (5, 15, 25), repeats: int = 5) -> dict:
    """Print and return the figures of the module docstring for windows of ``sizes`` free keyframes."""
    console = rich_console()
    tab = Table(title="local BA: gtsam against the numpy Schur solver, the same problem, 2 + 1 iterations (ms: median of repeats)")
    for c in ("free kf", "points", "obs", "gtsam ms", "schur ms", "x", "pose diff m", "chi2 gtsam / schur"):
        tab.add_column(c, no_wrap=True)
    out = {}
    cfg = BundleAdjustmentConfig(iterations=2, refine_iterations=1)
    with threadpoolctl.threadpool_limits(1, user_api="blas"):  # as in a run (RunConfig.blas_threads)
        for n in sizes:
            out[n] = _one_size(n, repeats, cfg, tab)
    console.print(tab)
    return out


def _one_size(n: int, repeats: int, cfg: BundleAdjustmentConfig, tab: Table) -> dict:
    """Both solvers on one window of ``n`` free keyframes, alternating; its row added to ``tab``."""
    pb, _, _ = window(n, seed=n)
    times: dict[str, list[float]] = {"gtsam": [], "schur": []}
    res = {}
    for r in range(repeats):
        for solver in (("gtsam", "schur") if r % 2 == 0 else ("schur", "gtsam")):
            t0 = time.perf_counter()
            res[solver] = bundle_adjust(pb, K, VIRTUAL_BASELINE_M, cfg.model_copy(update={"solver": solver}))
            times[solver].append((time.perf_counter() - t0) * 1000.0)
    ms = {s: float(np.median(v)) for s, v in times.items()}
    chi2 = {s: res[s].chi2_after for s in res}
    diff = _max_pose_diff(res["gtsam"].poses, res["schur"].poses)
    row = {"points": len(pb.points), "observations": len(pb.obs_kf), "ms": ms, "max_pose_diff_m": diff, "chi2_after": chi2}
    tab.add_row(str(n), str(len(pb.points)), str(len(pb.obs_kf)), f"{ms['gtsam']:.1f}", f"{ms['schur']:.1f}",
                f"{ms['gtsam'] / ms['schur']:.2f}", f"{diff:.1e}", f"{chi2['gtsam']:.1f} / {chi2['schur']:.1f}")
    return row
