"""Benchmark: what the rerun viewer adds to a run (a command that prints figures, not a timed test).

The same synthetic loop runs with ``NullViewer`` (``--no-viz``) and with ``RerunViewer('rrd')``
(``--rrd``), interleaved in one process (null, rrd, rrd, null, ... so that drifts in machine load
hit both alike), over one shared dataset whose texture atlas is built before the first timed run.
Reports the wall-time ratio (target at most 1.2) of the medians and of each back-to-back pair, the
process CPU-time ratio (which counts rerun's background encoding and writing threads too and is
less sensitive to other processes), and the share of the wall time spent in ``viewer.update``.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from rich.table import Table

from app.config import load_config
from app.console import rich_console
from app.pipeline import Pipeline
from app.viewer import NullViewer
from slam.datasets import build_dataset


def _one_run(cfg, dataset, viewer) -> tuple[float, float, object]:
    c0, t0 = time.process_time(), time.perf_counter()
    summary = Pipeline(cfg, viewer=viewer, dataset=dataset).run(progress=False)
    return time.perf_counter() - t0, time.process_time() - c0, summary


def bench_viewer(n_frames: int = 150, width: int = 640, height: int = 480, repeats: int = 1, lean: bool = False,
                 out_dir: str | Path | None = None) -> dict:
    """Wall and CPU time of the synthetic loop with ``--rrd`` against ``--no-viz``.

    The pipeline is the demo's (default detector and loop closing) or, with ``lean``, tracking
    alone (no detector, no loop encoder): the viewer's worst case, as the rest costs less.
    Runs ``2 * repeats`` times per viewer; ratios use the medians. Returns the figures as a dict
    (seconds, ratios, the recording's size in MB, frames, keyframes) and prints a table.
    """
    from app.viewer_rerun import RerunViewer  # rerun's import (about 1 s) stays out of the timings

    tmp = Path(out_dir or tempfile.mkdtemp(prefix="semslam_bench_viewer_"))
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": n_frames, "width": width, "height": height}},
                             "slam": {"depth": {"source": "sensor"}}, "output": {"out_dir": str(tmp / "results")},
                             **({"detector": {"name": "none"}, "loops": {"encoder": "none"}} if lean else {})})
    d = cfg.dataset
    dataset = build_dataset(d.loader, d.path, d.sequence, **d.options)
    dataset[0]  # texture atlas (about 1 s) before any timed run
    warm = RerunViewer("rrd", rrd_path=tmp / "warmup.rrd")  # rerun's lazy imports (blueprint classes): once
    warm.start(dataset.camera, None)
    warm.close()

    times: dict[str, list[tuple[float, float]]] = {"null": [], "rrd": []}
    pair_ratios, shares = [], []
    rrd_path, summary = tmp / "bench.rrd", None
    for order in [("null", "rrd"), ("rrd", "null")] * repeats:
        pair = {}
        for kind in order:
            viewer = NullViewer() if kind == "null" else RerunViewer("rrd", rrd_path=rrd_path)
            wall, cpu, summary = _one_run(cfg, dataset, viewer)
            times[kind].append((wall, cpu))
            pair[kind] = wall
            if kind == "rrd":
                shares.append(viewer.update_s / wall)
        pair_ratios.append(pair["rrd"] / pair["null"])
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in times.items()}
    out = {
        "n_frames": summary.n_frames, "n_keyframes": summary.n_keyframes, "n_map_points": summary.n_map_points,
        "image_size": f"{width}x{height}", "runs_per_viewer": len(times["rrd"]), "pipeline": "lean (tracking only)" if lean else "demo",
        "wall_s_null": med["null"][0], "wall_s_rrd": med["rrd"][0], "wall_ratio": med["rrd"][0] / med["null"][0],
        "cpu_s_null": med["null"][1], "cpu_s_rrd": med["rrd"][1], "cpu_ratio": med["rrd"][1] / med["null"][1],
        "pair_wall_ratios": [round(r, 3) for r in pair_ratios], "pair_wall_ratio_median": statistics.median(pair_ratios),
        "viewer_update_share": statistics.median(shares),
        "rrd_mb": rrd_path.stat().st_size / 1e6, "rrd_path": str(rrd_path),
        "all_wall_s": {k: [round(w, 3) for w, _ in v] for k, v in times.items()},
    }
    t = Table(title=f"viewer overhead: synthetic loop, {out['pipeline']} pipeline, {out['n_frames']} frames {out['image_size']}, "
                    f"{out['n_keyframes']} keyframes", show_header=True)
    for col in ("", "--no-viz", "--rrd", "ratio"):
        t.add_column(col)
    t.add_row("wall s (median)", f"{out['wall_s_null']:.2f}", f"{out['wall_s_rrd']:.2f}", f"{out['wall_ratio']:.3f}")
    t.add_row("CPU s (median)", f"{out['cpu_s_null']:.2f}", f"{out['cpu_s_rrd']:.2f}", f"{out['cpu_ratio']:.3f}")
    t.add_row("recording", "", f"{out['rrd_mb']:.1f} MB", "")
    t.add_row("back-to-back pairs", "", "", " ".join(f"{r:.3f}" for r in pair_ratios))
    t.add_row("viewer.update share of wall", "", f"{100 * out['viewer_update_share']:.1f} %", "")
    t.add_row("each run, wall s", " ".join(f"{w:.1f}" for w in out["all_wall_s"]["null"]), " ".join(f"{w:.1f}" for w in out["all_wall_s"]["rrd"]), "")
    console = rich_console()
    console.print(t)
    console.print(f"wall-time ratio --rrd / --no-viz: {out['wall_ratio']:.3f} (target <= 1.2)")
    return out


if __name__ == "__main__":
    import sys

    args = [a for a in sys.argv[1:] if a != "--lean"]
    bench_viewer(*(int(a) for a in args), lean="--lean" in sys.argv)
