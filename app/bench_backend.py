"""Back-end benchmark (``semslam bench backend``): pose-graph updates and loop verification, in ms.

Targets (issue 3): a graph update with 5000 keyframes and 100 loops under 1 s; geometric
verification of one candidate under 30 ms. Wall times are the minimum and median of repeats
(the machine may be shared); CPU times count every thread of this process.
"""

from __future__ import annotations

import math
import time

import numpy as np
from rich.table import Table

from app.console import rich_console


def _circuit(n: int, step_m: float = 1.0, radius_m: float = 80.0) -> np.ndarray:
    """(n, 4, 4) poses driving round a circle again and again (about 500 m a lap), camera looking ahead."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        th = k * step_m / radius_m
        c, s = math.cos(th), math.sin(th)
        # Camera x right, y down, z forward (tangent); world z up.
        fwd, up = np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
        right = np.cross(fwd, up)
        poses[k, :3, :3] = np.stack([right, -up, fwd], axis=1)
        poses[k, :3, 3] = (radius_m * c, radius_m * s, 0.0)
    return poses


def _timed(fn, repeats: int) -> tuple[float, float, float, object]:
    """(min wall ms, median wall ms, min CPU ms, last result) of ``fn()``."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append((time.perf_counter() - t) * 1000.0)
        cpu.append((time.process_time() - c) * 1000.0)
    return float(np.min(wall)), float(np.median(wall)), float(np.min(cpu)), out


def bench_graph(n_keyframes: int = 5000, n_loops: int = 100, seed: int = 0) -> dict:
    """Build a 5000-keyframe SE(3) graph through ISAM2, then time the updates the back end makes.

    - ``isam_ms_per_keyframe``: mean time of one keyframe (odometry factor + ISAM2 update) while
      the 5000 are added;
    - ``loops_solve_ms``: adding 100 loops between laps at once and the full re-solve (gating,
      graduated LM, chi-square pruning);
    - ``one_loop_ms``: one more loop on the finished 5000 + 100 graph (the online case);
    - ``keyframe_after_loop_ms``: the next keyframe, whose ISAM2 restarts from the LM solution.

    Each ``*_ms`` has a ``*_cpu_ms`` twin (process CPU time, all threads).
    """
    from slam.pose_graph import PoseGraph, PoseGraphConfig
    import gtsam

    rng = np.random.default_rng(seed)
    gt = _circuit(n_keyframes + 2)
    lap = int(round(2 * math.pi * 80.0))

    def noisy(T: np.ndarray, rot: float, trans: float) -> np.ndarray:
        return T @ np.asarray(gtsam.Pose3.Expmap(np.r_[rng.normal(0, rot, 3), rng.normal(0, trans, 3)]).matrix())

    g = PoseGraph(PoseGraphConfig())
    t0 = time.perf_counter()
    g.add_keyframe(0, gt[0])
    for k in range(1, n_keyframes):
        g.add_keyframe(k, np.eye(4), T_prev_kf=noisy(np.linalg.inv(gt[k - 1]) @ gt[k], 0.002, 0.01))
    build_s = time.perf_counter() - t0

    js = np.linspace(lap + 10, n_keyframes - 1, n_loops + 1).astype(int)
    for j in js[:-1]:
        i = int(j - lap * rng.integers(1, max(2, j // lap + 1)))
        g.add_loop(i, int(j), noisy(np.linalg.inv(gt[i]) @ gt[j], 0.002, 0.02), optimize=False)

    def timed(fn):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        return (time.perf_counter() - t) * 1000.0, (time.process_time() - c) * 1000.0, out

    loops_ms, loops_cpu, res = timed(g.optimize)
    j = int(js[-1])
    one_ms, one_cpu, _ = timed(lambda: g.add_loop(j - lap, j, noisy(np.linalg.inv(gt[j - lap]) @ gt[j], 0.002, 0.02)))
    k = n_keyframes
    after_ms, after_cpu, _ = timed(lambda: g.add_keyframe(k, np.eye(4), T_prev_kf=np.linalg.inv(gt[k - 1]) @ gt[k]))
    next_ms, next_cpu, _ = timed(lambda: g.add_keyframe(k + 1, np.eye(4), T_prev_kf=np.linalg.inv(gt[k]) @ gt[k + 1]))
    return {
        "keyframes": n_keyframes, "loops": len(g.active_loops), "loops_pruned": len(res.pruned),
        "isam_ms_per_keyframe": build_s * 1000.0 / n_keyframes, "loops_solve_ms": loops_ms,
        "loops_solve_cpu_ms": loops_cpu, "loops_solve_lm_iterations": res.iterations, "one_loop_ms": one_ms,
        "one_loop_cpu_ms": one_cpu, "keyframe_after_loop_ms": after_ms, "keyframe_after_loop_cpu_ms": after_cpu,
        "keyframe_ms": next_ms, "keyframe_cpu_ms": next_cpu,
    }


def bench_verification(repeats: int = 20, width: int = 640, height: int = 480) -> dict:
    """Geometric verification of one true candidate (two synthetic-room views 18 deg apart), SE(3) PnP and Sim(3)."""
    from slam.datasets import build_dataset
    from slam.features import FeatureConfig, OrbExtractor, extract_features
    from slam.frontend import Keyframe
    from slam.loop_closing import LoopCloser, LoopClosingConfig

    ds = build_dataset("synthetic", None, n_frames=120, trajectory="loop", depth_noise_m=0.01, width=width, height=height)
    ex = OrbExtractor(FeatureConfig())
    kfs = []
    for i, f in enumerate((ds[0], ds[6])):
        feats = extract_features(ex, f.rgb, f.depth_m, ds.camera)
        kfs.append(Keyframe(i, f.index, 0.0, f.T_world_cam, feats, np.full(len(feats), -1, np.int64)))
    out = {"keypoints": int(len(kfs[0].features))}
    for mode in ("se3", "sim3"):
        lc = LoopCloser(LoopClosingConfig(), ds.camera, mode=mode)
        wmin, wmed, cmin, v = _timed(lambda: lc.verify(kfs[1], kfs[0]), repeats)
        out[mode] = {"ok": bool(v.ok), "inliers": v.n_inliers, "wall_min_ms": wmin, "wall_median_ms": wmed, "cpu_min_ms": cmin}
    return out


def bench_backend(n_keyframes: int = 5000, n_loops: int = 100, repeats: int = 20, show: bool = True) -> dict:
    """Both benchmarks; prints a table unless ``show`` is False. Returns {"graph": ..., "verification": ...}."""
    graph = bench_graph(n_keyframes, n_loops)
    verif = bench_verification(repeats)
    if show:
        t = Table(title=f"back end: pose graph ({graph['keyframes']} keyframes, {graph['loops']} loops) and loop verification")
        t.add_column("step")
        t.add_column("ms", justify="right")
        t.add_column("target", justify="right")
        t.add_row("ISAM2 keyframe update (mean over the build)", f"{graph['isam_ms_per_keyframe']:.2f}", "")
        t.add_row(f"{n_loops} loops added + full re-solve ({graph['loops_solve_lm_iterations']} LM it.), wall / CPU",
                  f"{graph['loops_solve_ms']:.0f} / {graph['loops_solve_cpu_ms']:.0f}", "< 1000")
        t.add_row("one more loop + full re-solve, wall / CPU", f"{graph['one_loop_ms']:.0f} / {graph['one_loop_cpu_ms']:.0f}", "< 1000")
        t.add_row("next keyframe (ISAM2 restarts from LM), wall / CPU",
                  f"{graph['keyframe_after_loop_ms']:.0f} / {graph['keyframe_after_loop_cpu_ms']:.0f}", "")
        t.add_row("keyframe after that, wall / CPU", f"{graph['keyframe_ms']:.1f} / {graph['keyframe_cpu_ms']:.1f}", "")
        for mode in ("se3", "sim3"):
            v = verif[mode]
            t.add_row(f"verification {mode} ({v['inliers']} inliers, {verif['keypoints']} keypoints), wall min / median",
                      f"{v['wall_min_ms']:.1f} / {v['wall_median_ms']:.1f}", "< 30")
            t.add_row(f"verification {mode}, CPU (all threads)", f"{v['cpu_min_ms']:.1f}", "")
        rich_console().print(t)
    return {"graph": graph, "verification": verif}
