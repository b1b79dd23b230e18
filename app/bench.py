"""Benchmarks that print figures (not timed tests): tracking speed and frontend accuracy."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
from rich.table import Table

from app.config import load_config
from app.console import rich_console
from slam.baseline import FrameToFrameOdometry
from slam.datasets import build_dataset
from slam.depth import DepthConfig, SensorDepth, build_depth_source
from slam.features import extract_features
from slam.frontend import Frontend, FrontendConfig
from slam.geometry import inv_se3
from slam.metrics import evaluate, path_length, rpe_percent_over_distance

TRACKING_PARTS = ("features", "matching", "pnp", "refine")


def bench_tracking(path: Path, sequence: str, n_frames: int, depth: str, weights: str | None = None) -> dict:
    """Per-module ms per frame; tracking (features+matching+PnP+refine, depth excluded) against
    ORB extraction plus one brute-force descriptor match on the same frame, in the same run."""
    ds = build_dataset("kitti", path, sequence)
    if depth == "stereo" and not ds.has_stereo:
        raise SystemExit(f"{path}: no stereo pairs; use a stereo sequence or --depth net")
    dcfg = DepthConfig(source=depth, weights=weights)
    predictor = None
    if depth == "net":
        from nets.depth import load_depth_predictor

        predictor = load_depth_predictor(weights)
    source = build_depth_source(dcfg, ds.camera, predictor)
    fe = Frontend(FrontendConfig(), ds.camera, depth_kind=depth)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    rows, ref_ms, prev_desc = [], [], None
    n = min(n_frames, len(ds))
    for i in range(n):
        frame = ds[i]
        t0 = time.perf_counter()
        d = source.depth(frame)
        t_depth = (time.perf_counter() - t0) * 1000
        res = fe.track(i, frame.timestamp_s, frame.rgb, d)
        rows.append({"depth": t_depth, **res.timings_ms})
        # Reference on the same frame: ORB extraction + one descriptor match to the previous frame.
        t0 = time.perf_counter()
        feats = extract_features(fe.extractor, frame.rgb, None, ds.camera)
        if prev_desc is not None:
            bf.match(feats.desc, prev_desc)
        if i > 0:
            ref_ms.append((time.perf_counter() - t0) * 1000)
        prev_desc = feats.desc
    rows = rows[1:]
    keys = sorted({k for r in rows for k in r})
    mean = {k: float(np.mean([r.get(k, 0.0) for r in rows])) for k in keys}
    tracking = float(np.mean([sum(r.get(k, 0.0) for k in TRACKING_PARTS) for r in rows]))
    ref = float(np.mean(ref_ms))
    ba = np.asarray(fe.mapper.ba_ms) if fe.mapper.ba_ms else np.zeros(1)
    out = {"frames": len(rows), "ms_per_frame": mean, "tracking_ms": tracking, "orb_plus_match_ms": ref, "ratio": tracking / ref,
           "keyframes": len(fe.keyframes), "ba_ms_median": float(np.median(ba))}
    t = Table(title=f"tracking speed, {ds.description}, depth {depth} (first frame excluded)")
    t.add_column("module")
    t.add_column("ms / frame", justify="right")
    for k, v in mean.items():
        t.add_row(k, f"{v:.2f}")
    t.add_row("tracking (features+matching+pnp+refine)", f"{tracking:.2f}")
    t.add_row("ORB extraction + one descriptor match", f"{ref:.2f}")
    t.add_row("ratio (target <= 2)", f"{tracking / ref:.2f}")
    t.add_row(f"local BA per keyframe, median ({len(fe.keyframes)} keyframes; inside 'mapping')", f"{np.median(ba):.2f}")
    rich_console().print(t)
    return out


def bench_frontend(path: Path, sequence: str, ba: bool = True) -> dict:
    """The frontend (with or without local BA) against frame-to-frame PnP odometry on the same stereo frames and depth.

    The frontend's trajectory is the final one: each frame relative to the keyframe it was
    tracked from, composed with that keyframe's pose after local mapping (as ORB-SLAM writes it).
    """
    ds = build_dataset("kitti", path, sequence)
    if not ds.has_stereo or ds.gt_poses is None:
        raise SystemExit(f"{path}: needs stereo pairs and GT poses")
    # The KITTI stereo preset's depth (SGBM on the half-size pair) for both methods, and its frontend
    # (a keyframe every 1.5 m), as a run uses them.
    preset = load_config(Path(__file__).resolve().parents[1] / "configs" / "kitti_stereo.yaml",
                         {"slam": {"frontend": {"mapping": {"ba": {"enabled": ba}}}}}).slam
    source = build_depth_source(preset.depth, ds.camera)
    cfg = preset.frontend
    fe = Frontend(cfg, ds.camera, depth_kind="stereo")
    base = FrameToFrameOdometry(ds.camera)
    traj, bl, states, ms = _FinalTrajectory(fe), [], [], []
    for i in range(len(ds)):
        frame = ds[i]
        d = source.depth(frame)
        t0 = time.perf_counter()
        r = fe.track(i, frame.timestamp_s, frame.rgb, d)
        ms.append((time.perf_counter() - t0) * 1000)
        traj.add(r)
        states.append(r.state)
        bl.append(base.track(frame.rgb, d))
    est = traj.poses()
    t, gt = ds.timestamps_s, ds.gt_poses
    out = {}
    label = "semslam frontend"
    tab = Table(title=f"frontend ({'with' if ba else 'without'} local BA) vs frame-to-frame PnP, {ds.description}, stereo depth and frontend of configs/kitti_stereo.yaml")
    for c in ("method", "frames tracked", "ATE SE(3) m", "ATE Sim(3) m", "scale", "path length / GT's", "rel. trans. err / 10 m %",
              "end-point err m"):
        tab.add_column(c)
    for name, P in ((label, est), ("frame-to-frame PnP", np.array(bl))):
        m = evaluate(t, P, t, gt)
        r10 = rpe_percent_over_distance(P, gt, delta_m=10.0)
        end = float(np.linalg.norm(P[-1, :3, 3] - gt[-1, :3, 3]))
        length = path_length(P) / path_length(gt)
        tracked = sum(s in ("OK", "INIT", "RELOCALIZED") for s in states) if name.startswith("semslam") else len(P)
        out[name] = {"ate_se3": m["ate_se3"]["rmse"], "ate_sim3": m["ate_sim3"]["rmse"], "scale": m["ate_sim3"]["scale"],
                     "path_length_ratio": length, "rel_trans_10m_percent": r10["rmse"] if r10 else None, "end_err_m": end, "tracked": tracked}
        tab.add_row(name, f"{tracked}/{len(P)}", f"{m['ate_se3']['rmse']:.4f}", f"{m['ate_sim3']['rmse']:.4f}", f"{m['ate_sim3']['scale']:.4f}", f"{length:.4f}",
                    f"{r10['rmse']:.3f}" if r10 else "-", f"{end:.3f}")
    rich_console().print(tab)
    mapper = fe.mapper
    ba_ms = np.array(mapper.ba_ms) if mapper.ba_ms else np.zeros(1)
    ba_cpu = np.array(mapper.ba_cpu_ms) if mapper.ba_cpu_ms else np.zeros(1)
    out["cost"] = {"frame_ms_median": float(np.median(ms)), "keyframes": len(fe.keyframes),
                   "culled_keyframes": mapper.n_culled_keyframes, "ba_ms_median": float(np.median(ba_ms)),
                   "ba_ms_p90": float(np.percentile(ba_ms, 90)), "ba_cpu_ms_median": float(np.median(ba_cpu)),
                   "map_points": fe.map.n_alive}
    rich_console().print(f"keyframes {len(fe.keyframes)} (culled {mapper.n_culled_keyframes}), map points {fe.map.n_alive}, "
                    f"tracking+mapping {np.median(ms):.0f} ms/frame median, local BA {np.median(ba_ms):.0f} ms wall "
                    f"({np.percentile(ba_ms, 90):.0f} ms p90), {np.median(ba_cpu):.0f} ms CPU, median per keyframe")
    return out


class _FinalTrajectory:
    """Each frame relative to the newest keyframe when it was tracked, composed with that keyframe's
    final pose (what ``Backend.trajectory`` does in a run, without a pose graph)."""

    def __init__(self, fe: Frontend):
        self.fe, self._rel = fe, []

    def add(self, result) -> None:
        kf = self.fe.keyframes[-1]
        self._rel.append((kf.id, inv_se3(kf.T_world_cam) @ result.T_world_cam))

    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 T_world_cam of every frame added."""
        return np.array([self.fe.keyframes[k].T_world_cam @ T for k, T in self._rel])


class DriftingDepth:
    """Stand-in for learned depth (not a network): the synthetic scene's depth, noisy as the scene's
    ``depth_noise_m`` makes it, times a scale that drifts linearly from 1 to 1 + ``drift`` over
    ``n`` frames, the way a monocular depth network drifts."""

    name = "drifting"

    def __init__(self, n: int, drift: float):
        self.inner, self.n, self.drift = SensorDepth(DepthConfig()), n, drift

    def scale(self, index: int) -> float:
        return 1.0 + self.drift * min(index, self.n - 1) / (self.n - 1)

    def depth(self, frame) -> np.ndarray:
        return (self.inner.depth(frame) * np.float32(self.scale(frame.index))).astype(np.float32)


def track_synthetic(n_frames: int, depth_noise_m: float, drift: float, ba: bool, size: tuple[int, int] = (320, 240)) -> dict:
    """Track the synthetic loop with sensor depth (noisy, optionally drifting like a learned net), BA on or off.

    Returns ATE SE(3) and Sim(3) (m) of the final trajectory (frames through their keyframes), the
    local-BA ms per keyframe (median) and the frame count tracked.
    """
    ds = build_dataset("synthetic", None, n_frames=n_frames, width=size[0], height=size[1], depth_noise_m=depth_noise_m)
    src = DriftingDepth(n_frames, drift) if drift else SensorDepth(DepthConfig())
    cfg = FrontendConfig.model_validate({"mapping": {"ba": {"enabled": ba}}})
    fe = Frontend(cfg, ds.camera, depth_kind="net" if drift else "sensor")
    traj, states = _FinalTrajectory(fe), []
    for f in ds:
        r = fe.track(f.index, f.timestamp_s, f.rgb, src.depth(f))
        traj.add(r)
        states.append(r.state)
    est = traj.poses()
    m = evaluate(ds.timestamps_s, est, ds.timestamps_s, ds.gt_poses)
    return {"ate_se3": m["ate_se3"]["rmse"], "ate_sim3": m["ate_sim3"]["rmse"], "scale": m["ate_sim3"]["scale"],
            "tracked": sum(s in ("OK", "INIT") for s in states), "frames": len(states), "keyframes": len(fe.keyframes),
            "culled_keyframes": fe.mapper.n_culled_keyframes,
            "ba_ms_median": float(np.median(fe.mapper.ba_ms)) if fe.mapper.ba_ms else 0.0}


def bench_mapping(n_frames: int = 150) -> dict:
    """Local BA's effect on the synthetic loop: noisy depth (std 0.004 z^2) and learned-like drifting
    depth (std 0.01 z^2, scale 1 -> 1.3), BA on and off; ATE of the final trajectory and BA cost."""
    cases = {"noisy depth (0.004 z^2)": (0.004, 0.0, "ate_se3"), "drifting depth (0.01 z^2, x1.3)": (0.01, 0.3, "ate_sim3")}
    out = {}
    tab = Table(title=f"local BA on the synthetic loop ({n_frames} frames, 320x240)")
    for c in ("depth", "metric", "no BA m", "local BA m", "gain", "BA ms / keyframe (median)", "keyframes (culled)"):
        tab.add_column(c)
    for name, (noise, drift, metric) in cases.items():
        off = track_synthetic(n_frames, noise, drift, ba=False)
        on = track_synthetic(n_frames, noise, drift, ba=True)
        out[name] = {"no_ba": off, "ba": on, "gain": off[metric] / max(on[metric], 1e-12)}
        tab.add_row(name, metric, f"{off[metric]:.4f}", f"{on[metric]:.4f}", f"{out[name]['gain']:.2f}x",
                    f"{on['ba_ms_median']:.0f}", f"{on['keyframes']} ({on['culled_keyframes']})")
    rich_console().print(tab)
    return out
