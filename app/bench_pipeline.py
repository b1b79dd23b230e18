"""``semslam bench pipeline``: whole-pipeline speed, concurrent against ``--sync``, on real and synthetic data.

Each case runs ``Pipeline`` as ``semslam run`` does (default configuration: semantic map, loop
closing and results writing on), once concurrent and once ``--sync`` on the same frames, and
reports fps, the frame time (on the tracking thread) p50 / p99, ATE and keyframes. The floor is
ORB extraction plus one brute-force descriptor match per frame, measured on the same frames in
the same command right after the runs; the ratio is the mean frame time over it. The long case
(the synthetic loop at many frames) also gives the p99 frame time over its last 1000 frames
against frames 500-1500, the slowest keyframe task of the first and last blocks, and peak RSS.

``repeat`` runs each case's pair (and its floor) that many times in turn. This machine's speed moves by
30 % within minutes (KITTI 07 concurrent: 6.5 to 9.8 fps for the same code in one hour), so one run's
fps is not a figure: the report gives every repetition, each ratio against its own floor, and the
medians; the run tables show the repetition of median concurrent fps.
"""

from __future__ import annotations

import json
import logging
import resource
import time
from pathlib import Path

import cv2
import numpy as np
from rich.table import Table

from app.config import load_config
from app.console import rich_console
from slam.paths import shared_dataset

log = logging.getLogger(__name__)

CASES = ("kitti06", "kitti07", "demo", "long")
ROOT = Path(__file__).resolve().parents[1]


def case_config(case: str, out_dir: str, concurrent: bool, n_frames: int | None = None):
    """The ``RunConfig`` of a case (None: its data is not on this machine)."""
    over: dict = {"output": {"out_dir": out_dir, "plots": False}, "slam": {"concurrent": concurrent}}
    preset = None
    if case == "kitti06":
        path = shared_dataset("kitti_odometry_06_f0000-0050_stereo")
        if path is None:
            return None
        over["dataset"] = {"loader": "kitti", "path": str(path), "sequence": "06"}
        preset = ROOT / "configs" / "kitti_stereo.yaml"
    elif case == "kitti07":
        path = shared_dataset("kitti_odometry_07_f0000-0159")
        if path is None:
            return None
        over["dataset"] = {"loader": "kitti", "path": str(path), "sequence": "07"}
        over["slam"]["depth"] = {"source": "net"}  # the shipped network
        preset = ROOT / "configs" / "kitti_mono.yaml"
    else:
        n = n_frames or (300 if case == "demo" else 5000)
        over["dataset"] = {"loader": "synthetic", "options": {"n_frames": n}}
        over["slam"]["depth"] = {"source": "sensor"}
    if n_frames is not None and case in ("kitti06", "kitti07"):
        over["dataset"]["n_frames"] = n_frames
    return load_config(preset, over)


def floor_ms(cfg) -> float:
    """Mean ms of ORB extraction + one descriptor match to the previous frame, over the case's frames."""
    from slam.datasets import build_dataset
    from slam.features import OrbExtractor, extract_features

    d = cfg.dataset
    ds = build_dataset(d.loader, d.path, d.sequence, **d.options)
    stop = len(ds) if d.n_frames is None else min(len(ds), d.start + d.n_frames)
    idx = list(range(d.start, stop))[:300]  # a long synthetic run: its first 300 frames are as costly
    ext = OrbExtractor(cfg.slam.frontend.features)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    prev, ms = None, []
    for i in idx:
        rgb = ds[i].rgb
        t0 = time.perf_counter()
        f = extract_features(ext, rgb, None, ds.camera)
        if prev is not None:
            bf.match(f.desc, prev)
            ms.append((time.perf_counter() - t0) * 1000.0)
        prev = f.desc
    return float(np.mean(ms))


def run_case(cfg) -> dict:
    from app.pipeline import Pipeline

    p = Pipeline(cfg)
    s = p.run(progress=False)
    m = s.metrics or {}
    lat = np.asarray(p.latency_ms)
    traj = m.get("trajectory") or {}
    out = {"status": s.status, "frames": s.n_frames, "keyframes": s.n_keyframes, "fps": s.fps,
           "frame_ms_mean": float(lat.mean()), "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
           "ate_se3_m": (traj.get("ate_se3") or {}).get("rmse"), "ate_sim3_m": (traj.get("ate_sim3") or {}).get("rmse"),
           "loops": (m.get("loops") or {}).get("loops_accepted"), "concurrency": m.get("concurrency"),
           "timings_ms_per_frame": m.get("timings_ms_per_frame"), "run_dir": str(s.run_dir)}
    if len(lat) >= 2000:
        mid, last = lat[500:1500], lat[-1000:]
        out["p99_ms_frames_500_1500"] = float(np.percentile(mid, 99))
        out["p99_ms_last_1000"] = float(np.percentile(last, 99))
        out["p99_growth"] = out["p99_ms_last_1000"] / out["p99_ms_frames_500_1500"]
        if p.system.worker is not None:
            # The keyframe's work off the tracking thread: its local mapping plus its listeners.
            w, li = p.system.worker.task_ms, p.system.listener_worker.task_ms
            kf_ms = np.asarray(w[:len(li)]) + np.asarray(li[:len(w)])
        else:
            kf_frames = {kf.frame_index for kf in p.system.keyframes}
            kf_ms = np.asarray([t for t, (i, _, _) in zip(lat, p.trajectory) if i in kf_frames])
        if len(kf_ms) >= 50:
            out["slowest_keyframe_ms_first_25"] = float(kf_ms[:25].max())
            out["slowest_keyframe_ms_last_25"] = float(kf_ms[-25:].max())
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def bench_pipeline(cases: list[str], out_dir: str, sync: bool = True, n_frames: int | None = None,
                   json_out: Path | None = None, repeat: int = 1) -> dict:
    """Run ``cases`` (``CASES``) concurrent, and ``--sync`` too when ``sync``, ``repeat`` times in turn;
    print and return the figures (module docstring)."""
    results: dict = {}
    for case in cases:
        cfg = case_config(case, out_dir, True, n_frames)
        if cfg is None:
            log.warning("bench pipeline: %s skipped (its data is not in ../shared/data)", case)
            continue
        reps = [_repetition(case, cfg, out_dir, sync, n_frames) for _ in range(repeat)]
        by_fps = sorted(range(repeat), key=lambda i: reps[i]["concurrent"]["fps"])
        res = dict(reps[by_fps[(repeat - 1) // 2]])
        if repeat > 1:
            res["repeats"] = [{"fps_concurrent": r["concurrent"]["fps"], "ratio_concurrent": r["concurrent"]["ratio_to_floor"],
                               "fps_sync": (r.get("sync") or {}).get("fps"), "floor_ms": r["floor_ms"],
                               "ate_se3_m_concurrent": r["concurrent"].get("ate_se3_m"),
                               "ate_change_vs_sync": r.get("ate_change_vs_sync")} for r in reps]
            res["median"] = {k: float(np.median([r[k] for r in res["repeats"]]))
                             for k in ("fps_concurrent", "ratio_concurrent", "fps_sync", "floor_ms") if sync or k != "fps_sync"}
        results[case] = res
        if json_out is not None:
            json_out.write_text(json.dumps(results, indent=1))
    _print(results)
    return results


def _repetition(case: str, cfg, out_dir: str, sync: bool, n_frames: int | None) -> dict:
    """One concurrent run, the ``--sync`` run when ``sync``, and the floor measured right after them."""
    res = {"concurrent": run_case(cfg)}
    if sync:
        res["sync"] = run_case(case_config(case, out_dir, False, n_frames))
    res["floor_ms"] = floor_ms(cfg)
    for r in (res["concurrent"], res.get("sync")):
        if r is not None:
            r["ratio_to_floor"] = r["frame_ms_mean"] / res["floor_ms"]
    a, b = res["concurrent"].get("ate_se3_m"), (res.get("sync") or {}).get("ate_se3_m")
    if a is not None and b:
        res["ate_change_vs_sync"] = a / b - 1.0
    return res


def _print(results: dict) -> None:
    t = Table(title="whole pipeline (semantic map, loops, results writing on); frame time on the tracking thread")
    for c in ("case", "mode", "frames", "kf", "fps", "mean ms", "p50 ms", "p99 ms", "floor ms", "ratio", "ATE SE(3) m", "ATE vs sync", "worker"):
        t.add_column(c, justify="right" if c not in ("case", "mode") else "left")
    for case, res in results.items():
        for mode in ("concurrent", "sync"):
            r = res.get(mode)
            if r is None:
                continue
            ate = r.get("ate_se3_m")
            conc = r.get("concurrency") or {}
            worker = f"{conc['done']}/{conc['submitted']} kf, {conc['dropped']} dropped" if conc.get("mode") == "concurrent" else ""
            change = res.get("ate_change_vs_sync") if mode == "concurrent" else None
            t.add_row(case, mode, str(r["frames"]), str(r["keyframes"]), f"{r['fps']:.1f}", f"{r['frame_ms_mean']:.0f}",
                      f"{r['p50_ms']:.0f}", f"{r['p99_ms']:.0f}", f"{res['floor_ms']:.1f}", f"{r['ratio_to_floor']:.1f}",
                      "-" if ate is None else f"{ate:.4f}", "" if change is None else f"{100 * change:+.1f} %", worker)
    rich_console().print(t)
    if any("repeats" in res for res in results.values()):
        t = Table(title="repetitions in turn (each ratio against the floor measured right after it); median")
        for c in ("case", "fps concurrent", "ratio", "fps sync", "floor ms", "ATE vs sync"):
            t.add_column(c, justify="left" if c == "case" else "right")
        for case, res in results.items():
            rows = [(case, r) for r in res.get("repeats", [])]
            for label, r in rows + ([(f"{case} median", res["median"])] if rows else []):
                ch = r.get("ate_change_vs_sync")
                t.add_row(label, f"{r['fps_concurrent']:.1f}", f"{r['ratio_concurrent']:.2f}",
                          "" if r.get("fps_sync") is None else f"{r['fps_sync']:.1f}", f"{r['floor_ms']:.1f}",
                          "" if ch is None else f"{100 * ch:+.1f} %")
        rich_console().print(t)
    for case, res in results.items():
        r = res["concurrent"]
        if "p99_growth" in r:
            rich_console().print(f"{case}: p99 frame time frames 500-1500 {r['p99_ms_frames_500_1500']:.0f} ms, last 1000 "
                            f"{r['p99_ms_last_1000']:.0f} ms (x{r['p99_growth']:.2f}); slowest keyframe task first 25 "
                            f"{r.get('slowest_keyframe_ms_first_25', float('nan')):.0f} ms, last 25 "
                            f"{r.get('slowest_keyframe_ms_last_25', float('nan')):.0f} ms; peak RSS {r['peak_rss_mb']:.0f} MB")
