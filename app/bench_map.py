"""``semslam bench map``: map, save, then localise in the saved map from other start indices (KITTI 06 stereo).

Figures: the mapping run's ATE over all frames and over each localisation's frames, each
localisation's ATE and how many of its frames were localised, the map's size per keyframe, and
the cost of loading it (reading the file, restoring the system), in CPU milliseconds since the
machine is shared (wall time is inflated by load).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from rich.table import Table

from app.config import load_config
from app.console import rich_console
from app.pipeline import Pipeline
from maps.map_file import MAP_FILE, read_map, restore_map
from slam.metrics import evaluate

REPO = Path(__file__).resolve().parents[1]


def _cfg(path: Path, sequence: str, out: Path, start: int = 0, **over):
    data = {"dataset": {"loader": "kitti", "path": str(path), "sequence": sequence, "start": start},
            "output": {"out_dir": str(out), "plots": False}, **over}
    return load_config(REPO / "configs" / "kitti_stereo.yaml", data)


def _ate_on(pipeline: Pipeline, frames: range) -> float:
    """ATE SE(3) RMSE (m) of a finished pipeline's final poses restricted to ``frames``."""
    ts, poses = pipeline.final_poses()
    idx = np.array([i for i, _, _ in pipeline.trajectory])
    sel = np.isin(idx, list(frames))
    ds = pipeline.dataset
    return float(evaluate(ts[sel], poses[sel], ds.timestamps_s[idx[sel]], ds.gt_poses[idx[sel]])["ate_se3"]["rmse"])


def bench_map(path: Path, sequence: str = "06", starts: tuple[int, ...] = (20, 35), out_dir: Path | None = None) -> dict:
    """Map all frames, then ``--localize`` from each start index; returns the figures (and prints them)."""
    out = Path(out_dir or tempfile.mkdtemp(prefix="semslam-bench-map-"))
    mapping = Pipeline(_cfg(path, sequence, out / "map"))
    s = mapping.run(progress=False)
    n = len(mapping.trajectory)
    map_file = s.run_dir / MAP_FILE
    size = map_file.stat().st_size

    # Load cost, alone: read the file, restore a fresh system (CPU time of this thread).
    c0 = time.thread_time()
    saved = read_map(map_file)
    read_ms = (time.thread_time() - c0) * 1000.0
    fresh = Pipeline(_cfg(path, sequence, out / "probe"))
    c0 = time.thread_time()
    restore_map(saved, fresh.system, fresh.backend, fresh.semantic)
    restore_ms = (time.thread_time() - c0) * 1000.0
    n_kf = saved.manifest["counts"]["keyframes"]

    res = {"frames": n, "keyframes": n_kf, "map_points": saved.manifest["counts"]["map_points_alive"],
           "ate_mapping_all_m": s.metrics["trajectory"]["ate_se3"]["rmse"], "map_bytes": size,
           "bytes_per_keyframe": size / n_kf, "read_cpu_ms": read_ms, "restore_cpu_ms": restore_ms,
           "localize": []}
    for start in starts:
        loc = Pipeline(_cfg(path, sequence, out / f"loc{start}", start, map={"load": str(map_file), "localize": True}))
        ls = loc.run(progress=False)
        frames = range(start, start + ls.n_frames)
        states = [line.split(",")[1] for line in (ls.run_dir / "timings.csv").read_text().splitlines()[1:]]
        ate_loc = ls.metrics["trajectory"]["ate_se3"]["rmse"]
        ate_map = _ate_on(mapping, frames)
        res["localize"].append({"start": start, "frames": ls.n_frames, "localised": ls.n_tracked,
                                "relocalised": states.count("RELOCALIZED"), "keyframes_after": ls.n_keyframes,
                                "ate_localize_m": ate_loc, "ate_mapping_same_frames_m": ate_map,
                                "ratio": ate_loc / ate_map, "ms_per_frame": ls.timings_ms.get("total", float("nan"))})

    t = Table(title=f"semslam bench map: KITTI {sequence} stereo, {n} frames, map then --localize")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_row("mapping: keyframes / points", f"{n_kf} / {res['map_points']}")
    t.add_row("mapping: ATE SE(3), all frames", f"{res['ate_mapping_all_m']:.4f} m")
    t.add_row("map file", f"{size / 1e6:.2f} MB, {size / n_kf / 1e3:.1f} kB per keyframe")
    t.add_row("load: read file (CPU)", f"{read_ms:.0f} ms ({read_ms / n_kf:.2f} ms per keyframe)")
    t.add_row("load: restore system (CPU)", f"{restore_ms:.0f} ms ({restore_ms / n_kf:.2f} ms per keyframe)")
    for r in res["localize"]:
        t.add_row(f"--localize from {r['start']}: localised", f"{r['localised']} of {r['frames']} ({r['relocalised']} by relocalisation)")
        t.add_row(f"--localize from {r['start']}: ATE SE(3)", f"{r['ate_localize_m']:.4f} m vs mapping {r['ate_mapping_same_frames_m']:.4f} m "
                  f"on the same frames ({100 * (r['ratio'] - 1):+.1f} %)")
        t.add_row(f"--localize from {r['start']}: keyframes after", str(r["keyframes_after"]))
    rich_console().print(t)
    return res
