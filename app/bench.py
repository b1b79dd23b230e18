"""Benchmarks that print figures (not timed tests): tracking speed and frontend accuracy."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from slam.baseline import FrameToFrameOdometry
from slam.datasets import build_dataset
from slam.depth import DepthConfig, build_depth_source
from slam.features import extract_features
from slam.frontend import Frontend, FrontendConfig
from slam.metrics import evaluate, rpe_percent_over_distance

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
    fe = Frontend(FrontendConfig(), ds.camera)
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
    out = {"frames": len(rows), "ms_per_frame": mean, "tracking_ms": tracking, "orb_plus_match_ms": ref, "ratio": tracking / ref}
    t = Table(title=f"tracking speed, {ds.description}, depth {depth} (first frame excluded)")
    t.add_column("module")
    t.add_column("ms / frame", justify="right")
    for k, v in mean.items():
        t.add_row(k, f"{v:.2f}")
    t.add_row("tracking (features+matching+pnp+refine)", f"{tracking:.2f}")
    t.add_row("ORB extraction + one descriptor match", f"{ref:.2f}")
    t.add_row("ratio (target <= 2)", f"{tracking / ref:.2f}")
    Console().print(t)
    return out


def bench_frontend(path: Path, sequence: str) -> dict:
    """The frontend against frame-to-frame PnP odometry on the same stereo frames and depth."""
    ds = build_dataset("kitti", path, sequence)
    if not ds.has_stereo or ds.gt_poses is None:
        raise SystemExit(f"{path}: needs stereo pairs and GT poses")
    source = build_depth_source(DepthConfig(source="stereo"), ds.camera)
    fe = Frontend(FrontendConfig(), ds.camera)
    base = FrameToFrameOdometry(ds.camera)
    est, bl, states = [], [], []
    for i in range(len(ds)):
        frame = ds[i]
        d = source.depth(frame)
        r = fe.track(i, frame.timestamp_s, frame.rgb, d)
        est.append(r.T_world_cam)
        states.append(r.state)
        bl.append(base.track(frame.rgb, d))
    t, gt = ds.timestamps_s, ds.gt_poses
    out = {}
    tab = Table(title=f"frontend vs frame-to-frame PnP, {ds.description}, stereo depth (SGBM)")
    for c in ("method", "frames tracked", "ATE SE(3) m", "ATE Sim(3) m", "scale", "rel. trans. err / 10 m %", "end-point err m"):
        tab.add_column(c)
    for name, P in (("semslam frontend", np.array(est)), ("frame-to-frame PnP", np.array(bl))):
        m = evaluate(t, P, t, gt)
        r10 = rpe_percent_over_distance(P, gt, delta_m=10.0)
        end = float(np.linalg.norm(P[-1, :3, 3] - gt[-1, :3, 3]))
        tracked = sum(s in ("OK", "INIT", "RELOCALIZED") for s in states) if name.startswith("semslam") else len(P)
        out[name] = {"ate_se3": m["ate_se3"]["rmse"], "ate_sim3": m["ate_sim3"]["rmse"], "scale": m["ate_sim3"]["scale"],
                     "rel_trans_10m_percent": r10["rmse"] if r10 else None, "end_err_m": end, "tracked": tracked}
        tab.add_row(name, f"{tracked}/{len(P)}", f"{m['ate_se3']['rmse']:.4f}", f"{m['ate_sim3']['rmse']:.4f}", f"{m['ate_sim3']['scale']:.4f}",
                    f"{r10['rmse']:.3f}" if r10 else "-", f"{end:.3f}")
    Console().print(tab)
    return out
