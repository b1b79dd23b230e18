"""The ``semslam`` command line. One verb per task; heavy imports happen inside commands."""

from __future__ import annotations

import logging
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from app.viewer_cli import RRD_HELP, SERVE_HELP, VIZ_HELP, bench_viewer_command, view_command
from app.weights_cli import weights_app

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Monocular semantic SLAM: depth-fed ORB tracking, semantic map, learned loops, rerun.")


class DepthChoice(str, Enum):
    auto = "auto"
    sensor = "sensor"
    stereo = "stereo"
    net = "net"
    mono = "mono"


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"semslam {version('semslam')}")
        raise typer.Exit()


_terminal_log: logging.Handler | None = None


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log INFO messages to the terminal."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    global _terminal_log
    handler = logging.StreamHandler()
    handler.setLevel(logging.INFO if verbose else logging.WARNING)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    if _terminal_log is not None:  # a second command in the same process (tests) replaces the first's
        root.removeHandler(_terminal_log)
    _terminal_log = handler
    root.addHandler(handler)
    root.setLevel(logging.INFO)


def _parse_options(opts: list[str]) -> dict:
    import yaml

    from slam.errors import ConfigError

    out = {}
    for o in opts:
        if "=" not in o:
            raise ConfigError(f"--opt {o!r}: expected KEY=VALUE")
        k, v = o.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def _print_summary(summary) -> None:
    from app.console import rich_console
    from rich.table import Table

    t = Table(title="semslam run" + ("" if summary.status == "finished" else f" ({summary.status})"), show_header=False)
    t.add_row("results", str(summary.run_dir))
    t.add_row("status", summary.status + (f" ({summary.signal})" if summary.signal else ""))
    t.add_row("frames", f"{summary.n_frames} ({summary.n_tracked} tracked)")
    t.add_row("frames before initialisation", str(summary.n_before_init))
    t.add_row("lost frames", str(summary.n_lost))
    t.add_row("keyframes", str(summary.n_keyframes))
    t.add_row("map points", str(summary.n_map_points))
    mp = (summary.metrics or {}).get("map")
    if mp and mp.get("loaded"):
        ld = mp["loaded"]
        t.add_row("loaded map", f"{ld['path']} ({ld['keyframes']} keyframes, {ld['map_points']} points, read in {ld['read_ms']:.0f} ms)"
                  + ("; localisation only" if mp["localize_only"] else ""))
    src = (summary.metrics or {}).get("depth_source")
    if src:
        w = (summary.metrics or {}).get("depth_weights")
        t.add_row("depth", src + (f" ({w})" if w else ""))
    sem = (summary.metrics or {}).get("semantic")
    if sem:
        t.add_row("objects", f"{sem['objects']} ({sem['detector']}, {sem['detections']} detections on {sem['keyframes']} keyframes)")
    conc = (summary.metrics or {}).get("concurrency") or {}
    lat = (summary.metrics or {}).get("latency_ms")
    t.add_row("fps", f"{summary.fps:.1f}" + (f" (frame time p50 {lat['p50']:.0f} ms, p99 {lat['p99']:.0f} ms)" if lat else "")
              + ("; sync" if conc.get("mode") == "sync" else
                 f"; concurrent: {conc['done']}/{conc['submitted']} keyframes through the workers, {conc['dropped']} dropped" if conc else ""))
    lp = (summary.metrics or {}).get("loops")
    if lp:
        t.add_row("loops", f"{lp['loops_accepted']} accepted / {lp['loops_rejected']} rejected of {lp['loops_proposed']} proposals")
        if lp.get("maps_merged") or lp.get("maps", 1) > 1:
            t.add_row("maps (atlas)", f"{lp['maps']} at the end; {lp['maps_merged']} merge(s) of "
                      f"{lp['maps'] + lp['maps_merged']} maps started")
    before = (summary.metrics or {}).get("trajectory_before_loops")
    if before:
        t.add_row("ATE SE(3) before loops", f"{before['ate_se3']['rmse']:.4f} m")
    m = (summary.metrics or {}).get("trajectory")
    if m:
        t.add_row("ATE SE(3) rmse", f"{m['ate_se3']['rmse']:.4f} m")
        t.add_row("ATE Sim(3) rmse", f"{m['ate_sim3']['rmse']:.4f} m (scale {m['ate_sim3']['scale']:.4f})")
        t.add_row("RPE trans / rot", f"{m['rpe_trans']['rmse']:.4f} m / {m['rpe_rot']['rmse']:.3f} deg per frame")
        t.add_row("path length", f"{m['path_length_m']:.2f} m")
    ms = summary.timings_ms
    if ms:
        t.add_row("ms per frame", "  ".join(f"{k} {v:.1f}" for k, v in ms.items() if v >= 0.05))
    rich_console().print(t)


def _run_with_viewer(cfg, progress: bool, viz: bool, rrd: Optional[Path], serve: bool):
    """Run the pipeline with the requested viewer (none by default), print the summary."""
    from app.pipeline import Pipeline

    viewer = None
    if rrd is not None:
        from app.results import check_output_file

        check_output_file(rrd, "--rrd")
    if viz or rrd is not None or serve:
        from app.viewer_rerun import build_viewer

        viewer = build_viewer(viz, rrd, serve)
        if serve:
            typer.echo(f"rerun web viewer: {viewer.web_url}")
    summary = Pipeline(cfg, viewer=viewer).run(progress=progress)
    _print_summary(summary)
    if viewer is not None:
        from app.viewer_rerun import finish_viewer

        finish_viewer(viewer, summary.run_dir)
    _raise_for_status(summary)
    return summary


def _raise_for_status(summary) -> None:
    """A failed run is an error; an interrupted one exits 128 + the signal's number, with one line."""
    import signal

    from slam.errors import TrackingLost

    if summary.status == "failed":
        raise TrackingLost(f"{summary.error}; results in {summary.run_dir} (status failed)")
    if summary.status == "interrupted":
        typer.echo(f"semslam: interrupted by {summary.signal} after {summary.n_frames} frames; "
                   f"partial results in {summary.run_dir} (status interrupted)", err=True)
        raise typer.Exit(128 + int(getattr(signal, summary.signal or "SIGINT", signal.SIGINT)))


@app.command()
def run(
    dataloader: str = typer.Argument(..., help="Dataset loader (see `semslam datasets`)."),
    path: Optional[Path] = typer.Argument(None, help="Dataset path."),
    sequence: Optional[str] = typer.Option(None, "--sequence", "-s", help="Sequence (KITTI: 00..21)."),
    depth: Optional[DepthChoice] = typer.Option(None, "--depth", help="Depth source: auto (default: the network when weights are given, else sensor, else stereo, else mono), sensor, stereo, net (without --depth-weights: the shipped weights/depth_mobilenet_kitti.pth) or mono (no depth: two-view initialisation, triangulation)."),
    depth_weights: Optional[Path] = typer.Option(None, "--depth-weights", help="Depth network weights: the run uses this network, whatever the preset's depth source (--depth net without them: the shipped weights/depth_mobilenet_kitti.pth)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config overriding the defaults."),
    n_frames: Optional[int] = typer.Option(None, "--n-frames", "-n", help="Process at most this many frames."),
    start: Optional[int] = typer.Option(None, "--start", help="First frame index."),
    out_dir: Optional[Path] = typer.Option(None, "--out-dir", "-o", help="Results root folder."),
    opt: list[str] = typer.Option([], "--opt", help="Loader option KEY=VALUE (repeatable), e.g. camera=fr1."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    viz: bool = typer.Option(False, "--viz/--no-viz", help=VIZ_HELP),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help=RRD_HELP),
    serve: bool = typer.Option(False, "--serve", help=SERVE_HELP),
    map_: Optional[Path] = typer.Option(None, "--map", help="Start from this saved map (map.npz or its results folder) and keep mapping it."),
    localize: bool = typer.Option(False, "--localize", help="With --map: localisation only (no new keyframes or points)."),
    sync: bool = typer.Option(False, "--sync", help="Run tracking, local mapping, the semantic map and loop closing in order on one thread (deterministic; default: local mapping, with local BA, and the keyframe listeners on worker threads)."),
) -> None:
    """Run SLAM on a dataset and write a results folder (with its map.npz)."""
    from app.config import load_config
    from app.pipeline import Pipeline

    over: dict = {"dataset": {"loader": dataloader, "path": str(path) if path else None}}
    if sequence is not None:
        over["dataset"]["sequence"] = sequence
    if opt:
        over["dataset"]["options"] = _parse_options(opt)
    if n_frames is not None:
        over["dataset"]["n_frames"] = n_frames
    if start is not None:
        over["dataset"]["start"] = start
    if depth is not None or depth_weights is not None:
        over["slam"] = {"depth": {}}
        if depth is not None:
            over["slam"]["depth"]["source"] = depth.value
        if depth_weights is not None:
            if depth is not None and depth.value not in ("auto", "net"):
                from slam.errors import ConfigError
                raise ConfigError(f"--depth-weights {depth_weights}: a depth network, but --depth {depth.value} uses none; "
                                  "expected --depth net (or auto, or no --depth)")
            over["slam"]["depth"]["weights"] = str(depth_weights)
            # Weights mean the network, also over a preset that names another source (configs/kitti_mono_triangulation.yaml: mono).
            over["slam"]["depth"].setdefault("source", "net")
    if out_dir is not None:
        over["output"] = {"out_dir": str(out_dir)}
    if map_ is not None or localize:
        over["map"] = {"load": None if map_ is None else str(map_), "localize": localize}
    if sync:
        over.setdefault("slam", {})["concurrent"] = False
    cfg = load_config(config, over)
    _run_with_viewer(cfg, progress, viz, rrd, serve)


@app.command()
def demo(
    n_frames: int = typer.Option(300, "--n-frames", "-n", help="Frames of the synthetic loop."),
    out_dir: Path = typer.Option(Path("results"), "--out-dir", "-o", help="Results root folder."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    viz: bool = typer.Option(False, "--viz/--no-viz", help=VIZ_HELP),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help=RRD_HELP),
    serve: bool = typer.Option(False, "--serve", help=SERVE_HELP),
    sync: bool = typer.Option(False, "--sync", help="Run tracking, local mapping, the semantic map and loop closing in order on one thread (deterministic; default: local mapping, with local BA, and the keyframe listeners on worker threads)."),
) -> None:
    """The whole pipeline on the built-in synthetic room loop (sensor depth = exact synthetic depth)."""
    from app.config import load_config
    from app.pipeline import Pipeline

    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": n_frames}},
                             "slam": {"depth": {"source": "sensor"}, "concurrent": not sync}, "output": {"out_dir": str(out_dir)}})
    _run_with_viewer(cfg, progress, viz, rrd, serve)


@app.command()
def batch(
    spec: Optional[Path] = typer.Argument(None, help="Batch spec YAML (the matrix of runs; see app/batch.py)."),
    address: Optional[str] = typer.Option(None, "--address", help="A running Ray cluster (ray start --head prints it; 'auto': the local one). Default: start Ray on this machine."),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", min=1, help="CPUs of the local Ray (runs at once = CPUs / each run's num_cpus). Default: all."),
    out_dir: Optional[Path] = typer.Option(None, "--out-dir", "-o", help="Batch folder (overrides the spec's out_dir)."),
    report: Optional[Path] = typer.Option(None, "--report", help="Only rebuild table.csv, table.md and comparison.png of this batch folder."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar over the batch."),
) -> None:
    """Run a matrix of runs as Ray tasks (finished runs are skipped on re-run); one table and one plot."""
    from app.batch import expand, load_spec, run_batch, write_report
    from slam.errors import ConfigError, SemslamError

    if report is not None:
        if spec is not None:
            raise ConfigError("--report DIR rebuilds a batch folder's report: give no SPEC with it")
        if not report.is_dir():
            raise ConfigError(f"--report {report}: no such folder; expected a batch folder (with runs/) or results folders")
        paths = write_report(report)
        typer.echo("\n".join(str(p) for p in paths if p is not None))
        return
    if spec is None:
        raise ConfigError("semslam batch needs SPEC.yaml (or --report DIR)")
    s = load_spec(spec)
    if out_dir is not None:
        s = s.model_copy(update={"out_dir": str(out_dir)})
    tasks = expand(s, spec)
    try:
        res = run_batch(tasks, s.out_dir, address=address, workers=workers, progress=progress)
    except KeyboardInterrupt:
        typer.echo(f"semslam: batch interrupted; what finished is in {s.out_dir} (table.md); "
                   f"run the same command again to run the rest", err=True)
        raise typer.Exit(130) from None
    typer.echo(Path(res.table_md).read_text().rstrip())
    n_bad = len(res.not_finished)
    typer.echo(f"{len(tasks)} runs ({len(res.skipped)} already finished, skipped) in {res.wall_s:.1f} s; "
               f"table: {res.table_csv}, {res.table_md}" + (f"; plot: {res.plot}" if res.plot else ""))
    if n_bad:
        first = next(r for r in res.not_finished)
        raise SemslamError(f"{n_bad} of {len(tasks)} runs did not finish (first: {first.get('run_id')}: "
                           f"{first.get('status')}: {first.get('error')}); see {res.table_md}")


class TrajFormat(str, Enum):
    auto = "auto"
    tum = "tum"
    kitti = "kitti"
    euroc = "euroc"


class AlignChoice(str, Enum):
    se3 = "se3"
    sim3 = "sim3"
    none = "none"


@app.command("eval")
def eval_cmd(
    result: Path = typer.Argument(..., help="A results folder (its poses_tum.txt) or a trajectory file (TUM, KITTI or EuRoC)."),
    gt: Optional[Path] = typer.Option(None, "--gt", help="Reference trajectory (default: the folder's gt_tum.txt)."),
    est_format: TrajFormat = typer.Option(TrajFormat.auto, "--format", help="Format of the estimate (auto: from the file)."),
    gt_format: TrajFormat = typer.Option(TrajFormat.auto, "--gt-format", help="Format of the reference (auto: from the file)."),
    align_mode: AlignChoice = typer.Option(AlignChoice.se3, "--align", help="Alignment of the headline ATE: se3 (evo -a), sim3 (-as) or none."),
    max_dt_s: float = typer.Option(0.01, "--max-dt", help="Timestamp association tolerance, seconds."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the metrics JSON here (default: <results folder>/eval.json; none for a file)."),
    plot: bool = typer.Option(False, "--plot", help="Also write trajectory.png and errors.png (into the results folder, or beside --out)."),
) -> None:
    """Evaluate a trajectory against a reference, like evo: ATE (SE(3), Sim(3) or none), RPE, KITTI drift."""
    import json

    from app.console import rich_console
    from rich.table import Table

    from app.results import read_status
    from slam.errors import EvaluationError, OutputError
    from slam.files import atomic_write_text
    from slam.trajectory_files import evaluate_files

    if not (max_dt_s >= 0 and max_dt_s < float("inf")):
        raise EvaluationError(f"--max-dt {max_dt_s}: expected a tolerance in seconds >= 0")
    if not result.exists():
        raise EvaluationError(f"{result}: no such results folder or trajectory file")
    is_dir = result.is_dir()
    est_file = result / "poses_tum.txt" if is_dir else result
    gt_file = gt or (result / "gt_tum.txt" if is_dir else None)
    if not est_file.is_file():
        raise EvaluationError(f"{est_file}: no trajectory; expected a results folder with poses_tum.txt or a trajectory file")
    if gt_file is None or not gt_file.is_file():
        raise EvaluationError(f"{gt_file or result}: no ground truth; pass --gt FILE (TUM, KITTI or EuRoC)")
    m = evaluate_files(est_file, gt_file, est_format.value, gt_format.value, align_mode.value, max_dt_s)
    status = read_status(result) if is_dir else None
    if status and status.get("status") not in (None, "finished"):
        logging.getLogger("semslam.eval").warning("%s: the run's status is %s%s; these figures cover its %s frames",
                                                  result, status["status"],
                                                  f" ({status['error']})" if status.get("error") else "", status.get("frames", "?"))
    json_out = out or (result / "eval.json" if is_dir else None)
    if json_out is not None:
        try:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(json_out, json.dumps(m, indent=2))
        except (OutputError, OSError) as e:
            logging.getLogger("semslam.eval").warning("%s: cannot write (%s); the figures are printed only", json_out, e)
            json_out = None
    t = Table(title=f"eval {est_file} ({m['est_format']}) vs {gt_file} ({m['ref_format']})", show_header=False)
    t.add_row("poses matched", str(m["n_matched"]))
    t.add_row(f"ATE {align_mode.value} rmse", f"{m['ate']['rmse']:.6f} m (mean {m['ate']['mean']:.6f}, max {m['ate']['max']:.6f})")
    t.add_row("ATE SE(3) rmse", f"{m['ate_se3']['rmse']:.6f} m")
    t.add_row("ATE Sim(3) rmse", f"{m['ate_sim3']['rmse']:.6f} m (scale {m['ate_sim3']['scale']:.6f})")
    t.add_row("RPE trans rmse", f"{m['rpe_trans']['rmse']:.6f} m (delta 1 frame)")
    t.add_row("RPE rot rmse", f"{m['rpe_rot']['rmse']:.6f} deg (delta 1 frame)")
    if m.get("rpe_trans_10m_percent"):
        t.add_row("rel. translation error / 10 m", f"{m['rpe_trans_10m_percent']['rmse']:.3f} %")
    for key in ("kitti_drift", "kitti_drift_short"):
        d = m.get(key)
        if d and d.get("n_segments"):
            t.add_row(f"{key} ({', '.join(str(int(x)) for x in d['lengths_m'])} m)",
                      f"t_rel {d['t_rel_percent']:.3f} %  r_rel {d['r_rel_deg_per_100m']:.3f} deg/100m")
    t.add_row("path length (gt)", f"{m['path_length_m']:.3f} m")
    rich_console().print(t)
    if json_out is not None:
        typer.echo(f"metrics: {json_out}")
    if plot:
        from app.plots import accepted_loops, plot_pair

        plot_dir = result if is_dir else (json_out.parent if json_out is not None else Path("."))
        loops = accepted_loops(result) if is_dir else []
        for png in plot_pair(est_file, gt_file, plot_dir, est_format.value, gt_format.value, align_mode.value, max_dt_s, loops):
            typer.echo(f"plot: {png}")


class ExportFormat(str, Enum):
    ply = "ply"
    pcd = "pcd"
    objects = "objects"
    colmap = "colmap"


@app.command()
def export(
    result_dir: Path = typer.Argument(..., help="A results folder (or its `latest` link)."),
    fmt: ExportFormat = typer.Option(ExportFormat.ply, "--format", "-f", help="ply | pcd (labelled points), objects (JSON), colmap (model)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output file or folder (default: inside the results folder)."),
) -> None:
    """Export the semantic point map, the objects, or a COLMAP model from a results folder."""
    from maps.export import export as run_export

    typer.echo(str(run_export(result_dir, fmt.value, out)))


PRESETS = {"kitti": ("kitti_stereo.yaml", "kitti_mono.yaml"), "tum": ("tum_rgbd.yaml",), "euroc": ("euroc_stereo.yaml",),
           "nyu": ("nyu.yaml",), "folder": ("folder.yaml",), "video": ("folder.yaml",)}
"""The run presets in configs/ for each loader (README: Running on data)."""


def loader_description(cls) -> list[str]:
    """A loader's docstring summary: its first paragraph, plus the list it introduces when it ends in ':'."""
    import inspect

    paras = inspect.cleandoc(cls.__doc__ or "").replace("``", "").split("\n\n")
    lines = [" ".join(paras[0].split())]
    if lines[0].endswith(":") and len(paras) > 1:
        lines += ["- " + " ".join(item.split()).removeprefix("- ") for item in paras[1].split("\n- ")]
    return lines


@app.command()
def datasets() -> None:
    """List the dataset loaders, what each reads and its presets."""
    import shutil
    import textwrap

    from slam.datasets import available_datasets

    width = max(80, min(120, shutil.get_terminal_size((100, 20)).columns))
    for name, cls in available_datasets().items():
        lines = loader_description(cls)
        if name in PRESETS:
            lines.append("presets: " + ", ".join(f"configs/{p}" for p in PRESETS[name]))
        for k, line in enumerate(lines):
            wrapped = textwrap.wrap(line, width - 11, subsequent_indent="  " if line.startswith("- ") else "")
            for j, w in enumerate(wrapped):
                typer.echo(f"{name if k == 0 and j == 0 else '':10s} {w}")


@app.command("dump-config")
def dump_config_cmd(config: Optional[Path] = typer.Option(None, "--config", "-c", help="Show this file resolved over the defaults.")) -> None:
    """Print the default (or resolved) run configuration as YAML."""
    from app.config import dump_config, load_config

    typer.echo(dump_config(load_config(config)), nl=False)


maps_app = typer.Typer(help="Saved maps (the map.npz of a results folder).", no_args_is_help=True)
app.add_typer(maps_app, name="maps")


@maps_app.command("info")
def maps_info_cmd(map_: Path = typer.Argument(..., metavar="MAP", help="A map.npz, or the results folder holding it."),
                  as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON.")) -> None:
    """Version, sizes, keyframes, points, loops, place database and objects of a saved map."""
    import json

    from maps.map_file import map_info, read_map

    info = map_info(read_map(map_))
    if as_json:
        typer.echo(json.dumps(info, indent=1))
        return
    c = info["counts"]
    lines = [
        f"map        {info['path']}",
        f"format     {info['format']} schema {info['schema_version']} (semslam {info['semslam_version']}, {info['created']})",
        f"size       {info['file_bytes'] / 1e6:.2f} MB, {info['bytes_per_keyframe'] / 1e3:.1f} kB per keyframe; read in {info['load_ms']:.0f} ms",
        "parts      " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sorted(info["bytes_by_part"].items(), key=lambda kv: -kv[1])),
        f"camera     fx {info['camera']['K'][0][0]:.1f} {info['camera']['width']}x{info['camera']['height']}, depth {info['depth_source']}, graph {info['graph_mode']}",
        f"keyframes  {c['keyframes']} ({c['keyframes_culled']} culled), {c['keypoints']} keypoints",
        f"points     {c['map_points_alive']} alive of {c['map_points']}, {c['observations']} observations, {c['covisibility_edges']} covisibility edges",
        f"graph      {c['pose_graph_edges']} factors, {c['loop_factors_active']} active loop factors ({c['loop_factors']} added)",
        f"places     {c['place_vectors']} vectors" + (f" ({info['place_db']['encoder']}, {info['place_db']['storage']})" if info["place_db"] else ""),
        f"maps       " + ", ".join(f"id {m['id']}: {m['keyframes']} keyframes" for m in info["maps"] or []),
        f"objects    {c['objects']}" + (" (" + ", ".join(f"{k} {v}" for k, v in sorted(info["objects_by_class"].items())) + ")" if info["objects_by_class"] else ""),
        f"sessions   {len(info['sessions'])}" + "".join(f"\n  {x['mode']} frames {x['frames'][0]}-{x['frames'][1]} -> {x['results']}" for x in info["sessions"]),
    ]
    typer.echo("\n".join(lines))


bench_app = typer.Typer(help="Benchmarks that print figures.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("tracking")
def bench_tracking(
    path: Optional[Path] = typer.Argument(None, help="KITTI root (default: kitti_odometry_07_f0000-0159 in the shared data)."),
    sequence: str = typer.Option("07", "--sequence", "-s"),
    n_frames: int = typer.Option(60, "--n-frames", "-n"),
    depth: DepthChoice = typer.Option(DepthChoice.stereo, "--depth", help="Depth source for the tracked run (stereo needs a pair, net needs weights)."),
    depth_weights: Optional[Path] = typer.Option(None, "--depth-weights", help="Depth network weights (--depth net; default: the shipped weights/depth_mobilenet_kitti.pth)."),
) -> None:
    """Per-module ms per frame, and tracking time against ORB extraction + one descriptor match."""
    from app.bench import bench_tracking as run_bench

    path = _shared_default(path, "kitti_odometry_07_f0000-0159", "a KITTI root")
    run_bench(path, sequence, n_frames, depth.value, str(depth_weights) if depth_weights else None)


@bench_app.command("map")
def bench_map_cmd(
    path: Optional[Path] = typer.Argument(None, help="KITTI stereo root (default: kitti_odometry_06_f0000-0050_stereo in the shared data)."),
    sequence: str = typer.Option("06", "--sequence", "-s"),
    start: list[int] = typer.Option([20, 35], "--start", help="Start index of a --localize run (repeatable)."),
    out_dir: Optional[Path] = typer.Option(None, "--out-dir", "-o", help="Where the runs go (default: a temporary folder)."),
) -> None:
    """Map, save, then --localize in the saved map from other start indices: ATE against the mapping run, load time, size per keyframe."""
    from app.bench_map import bench_map

    bench_map(_shared_default(path, "kitti_odometry_06_f0000-0050_stereo", "a KITTI stereo root"), sequence, tuple(start), out_dir)


@bench_app.command("frontend")
def bench_frontend(
    path: Optional[Path] = typer.Argument(None, help="KITTI stereo root (default: kitti_odometry_06_f0000-0050_stereo in the shared data)."),
    sequence: str = typer.Option("06", "--sequence", "-s"),
    ba: bool = typer.Option(True, "--ba/--no-ba", help="Local bundle adjustment on each keyframe."),
) -> None:
    """The frontend against frame-to-frame PnP odometry on the same stereo frames (ATE, drift, BA cost)."""
    from app.bench import bench_frontend as run_bench

    run_bench(_shared_default(path, "kitti_odometry_06_f0000-0050_stereo", "a KITTI stereo root"), sequence, ba=ba)


@bench_app.command("stereo")
def bench_stereo_cmd(
    path: Optional[Path] = typer.Argument(None, help="KITTI stereo root (default: kitti_odometry_06_f0000-0050_stereo in the shared data)."),
    sequence: str = typer.Option("06", "--sequence", "-s"),
    gap: list[int] = typer.Option([1, 3], "--gap", help="Frame gap of the PnP pairs (repeatable)."),
) -> None:
    """Stereo depth: sub-pixel error of SGBM and the sparse matcher on synthetic shifts, and two-frame PnP scale against the GT."""
    from app.bench_stereo import bench_stereo

    bench_stereo(_shared_default(path, "kitti_odometry_06_f0000-0050_stereo", "a KITTI stereo root"), sequence, tuple(gap))


@bench_app.command("ba")
def bench_ba_cmd(
    size: list[int] = typer.Option([5, 15, 25], "--size", help="Free keyframes of a window (repeatable)."),
    repeats: int = typer.Option(5, "--repeats", min=1, help="Solves per solver and window."),
) -> None:
    """Local BA: gtsam's solver against the numpy Schur solver on the same synthetic KITTI-like windows, time and agreement."""
    from app.bench_ba import bench_ba

    bench_ba(tuple(size), repeats)


@bench_app.command("mapping")
def bench_mapping_cmd(n_frames: int = typer.Option(150, "--n-frames", help="Frames of the synthetic loop.")) -> None:
    """Local BA's effect and cost on the synthetic loop with noisy and with learned-like drifting depth."""
    from app.bench import bench_mapping

    bench_mapping(n_frames)


@bench_app.command("pipeline")
def bench_pipeline_cmd(
    case: list[str] = typer.Option(["kitti06", "kitti07", "demo"], "--case", help="kitti06 (stereo), kitti07 (the shipped depth net), demo (the synthetic loop), long (the synthetic loop at --n-frames, default 5000); repeatable."),
    n_frames: Optional[int] = typer.Option(None, "--n-frames", "-n", help="Frames per case (default: all; long: 5000)."),
    sync: bool = typer.Option(True, "--sync/--no-sync", help="Also run each case with --sync, for the comparison."),
    out_dir: Path = typer.Option(Path("/tmp/semslam-bench-pipeline"), "--out-dir", "-o", help="Results root of the runs."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the figures to this JSON file (after each case)."),
    repeat: int = typer.Option(1, "--repeat", "-r", min=1, help="Run each case (concurrent, --sync, floor) this many times in turn and report the medians: this machine's speed moves by 30 % within minutes."),
) -> None:
    """Whole-pipeline fps and frame time p50 / p99, concurrent against --sync, and the ratio to ORB + one match."""
    from app.bench_pipeline import CASES, bench_pipeline

    bad = [c for c in case if c not in CASES]
    if bad:
        raise typer.BadParameter(f"unknown case {bad[0]!r}; expected one of {', '.join(CASES)}", param_hint="--case")
    bench_pipeline(case, str(out_dir), sync=sync, n_frames=n_frames, json_out=json_out, repeat=repeat)


def _shared_default(path: Optional[Path], name: str, what: str) -> Path:
    """``path``, or the shared data set ``name`` (found from the repository, not the working folder)."""
    from slam.datasets.base import require_dir
    from slam.paths import shared_dir

    if path is None:
        path = shared_dir() / "data" / name
        what = f"{what}; the default, {name} in the shared data, is not there: pass PATH"
    return require_dir(path, what)


train_app = typer.Typer(help="Train the learned parts (configs are YAML over the defaults in code).", no_args_is_help=True)
app.add_typer(train_app, name="train")


def _train_config(cls, config: Optional[Path], sets: list[str]):
    """``cls`` defaults <- YAML ``config`` <- ``--set key.sub=value`` flags, validated."""
    import yaml
    from pydantic import ValidationError

    from slam.errors import ConfigError

    data: dict = {}
    if config is not None:
        if not config.is_file():
            raise ConfigError(f"{config}: config file not found")
        try:
            data = yaml.safe_load(config.read_text()) or {}
        except (UnicodeDecodeError, OSError, yaml.YAMLError) as e:
            raise ConfigError(f"{config}: does not read as a YAML config ({type(e).__name__})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{config}: expected a mapping at the top level")
    for kv in sets:
        if "=" not in kv:
            raise ConfigError(f"--set {kv!r}: expected KEY=VALUE")
        k, v = kv.split("=", 1)
        d = data
        *head, last = k.split(".")
        for h in head:
            d = d.setdefault(h, {})
        d[last] = yaml.safe_load(v)
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        raise ConfigError(f"{config or '--set'}: {'.'.join(map(str, err['loc']))}: {err['msg']}") from None


_CONFIG_OPT = typer.Option(None, "--config", "-c", help="YAML training config.")


_NPROC_OPT = typer.Option(1, "--nproc", min=1, help="Data-parallel processes on this machine (DDP: gloo on CPU, NCCL with one GPU each); "
                                                   "batch_size stays the global batch. Under torchrun leave it at 1.")


def _launch_training(train, cfg, nproc: int, checkpoint: str) -> None:
    """``train(cfg)`` on ``nproc`` processes (``nets.distributed.launch``); rank 0 prints the checkpoint path."""
    import os

    from nets.distributed import launch

    launch(train, cfg, nproc)
    if os.environ.get("RANK", "0") == "0":  # under torchrun every rank gets here; one says it
        typer.echo(str(Path(cfg.out_dir) / checkpoint))


@train_app.command("metricnet")
def train_metricnet_cmd(config: Optional[Path] = _CONFIG_OPT, set_: list[str] = typer.Option([], "--set", help="Override KEY=VALUE."),
                        nproc: int = _NPROC_OPT) -> None:
    """MetricNet (seed 001) on place pairs from posed sequences or a loop ground-truth matrix."""
    from nets.train_metricnet import MetricNetTrainConfig, train_metricnet

    _launch_training(train_metricnet, _train_config(MetricNetTrainConfig, config, set_), nproc, "best.pt")


@train_app.command("detector")
def train_detector_cmd(config: Optional[Path] = _CONFIG_OPT, set_: list[str] = typer.Option([], "--set", help="Override KEY=VALUE.")) -> None:
    """Fine-tune Faster R-CNN on a Pascal VOC folder with seed 004's two-stage schedule."""
    from nets.train_detector import TrainDetectorConfig, train_detector

    typer.echo(train_detector(_train_config(TrainDetectorConfig, config, set_)).eval_report())


@train_app.command("depth")
def train_depth_cmd(config: Optional[Path] = _CONFIG_OPT, set_: list[str] = typer.Option([], "--set", help="Override KEY=VALUE."),
                    nproc: int = _NPROC_OPT,
                    from_run: Optional[Path] = typer.Option(None, "--from-run", help="Fine-tune on a sequence semslam tracked: this results folder's poses and frames, no ground truth (the config defaults to configs/train_depth_from_run.yaml)."),
                    ) -> None:
    """The depth network (FCN-8s or the MobileNetV2 variant), supervised or self-supervised."""
    from nets.train_depth import TrainDepthConfig, train_depth

    if from_run is not None:
        cfg = _from_run_config(from_run, config, set_)
        _launch_training(train_depth, cfg, nproc, "last.pth")
        typer.echo(f"fine-tuned depth network: {cfg.pack_to}\n  semslam run ... --depth net --depth-weights {cfg.pack_to}")
        return
    _launch_training(train_depth, _train_config(TrainDepthConfig, config, set_), nproc, "last.pth")


def _from_run_config(run_dir: Path, config: Optional[Path], sets: list[str]):
    """The fine-tuning config of ``train depth --from-run``: the run's dataset and frames as a ``posed``
    source whose poses are the run's own, starting from the network the run used (else the shipped one)."""
    import json

    import yaml

    from nets.depth_data import tracked_frames
    from nets.train_depth import TrainDepthConfig
    from slam.errors import ConfigError
    from slam.paths import default_depth_weights

    run_dir = run_dir.expanduser()
    if not (run_dir / "config.yaml").is_file() or not (run_dir / "poses_kitti.txt").is_file():
        raise ConfigError(f"--from-run {run_dir}: not a semslam results folder (config.yaml, poses_kitti.txt)")
    run = yaml.safe_load((run_dir / "config.yaml").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").is_file() else {}
    d = run["dataset"]
    frames = sorted(tracked_frames(run_dir))
    if len(frames) < 10:
        raise ConfigError(f"--from-run {run_dir}: the run tracked {len(frames)} frames; fine-tuning needs at least 10")
    init = metrics.get("depth_weights") or (str(default_depth_weights()) if default_depth_weights() else None)
    mono = metrics.get("depth_source") == "mono"
    if mono:
        typer.echo(f"warning: --from-run {run_dir}: the run was tracked without depth (--depth mono); on KITTI 07 "
                   "fine-tuning on such a run made the network worse than the one it starts from (benchmarks/NOTES.md); "
                   "a run tracked with that network (--depth net) is the better teacher", err=True)
    source = {"kind": "posed", "loader": d["loader"], "path": d.get("path"), "sequence": d.get("sequence"),
              "options": d.get("options") or {}, "start": frames[0], "stop": frames[-1] + 1,
              "max_depth_m": 60.0, "poses_from": str(run_dir), "scale_to_network": init,
              "scale_per": "frame" if mono else "sequence"}
    base = config or Path(__file__).resolve().parents[1] / "configs" / "train_depth_from_run.yaml"
    data = yaml.safe_load(base.read_text()) or {}
    data.update({"train": [source], "val": [], "init_weights": init,
                 "out_dir": str(run_dir / "depth_training"), "pack_to": str(run_dir / "depth_from_run.pth")})
    tmp = run_dir / "depth_training" / "config.yaml"
    tmp.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text(yaml.safe_dump(data, sort_keys=False))
    cfg = _train_config(TrainDepthConfig, tmp, sets)
    if cfg.init_weights is None:
        raise ConfigError("--from-run: no network to start from (the run used none and weights/depth_mobilenet_kitti.pth is absent); "
                          "--set init_weights=PATH")
    return cfg


@app.command("eval-loops")
def eval_loops_cmd(
    dataset_dir: Optional[Path] = typer.Argument(None, help="Images + loop GT matrix (default: rtabmap_loop_closure_samples in the shared data)."),
    backbone: str = typer.Option("mobilenet_v2", "--backbone"),
    layer: Optional[str] = typer.Option(None, "--layer", help="Backbone layer to tap (default per backbone)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="A trained MetricNet checkpoint."),
    min_gap: int = typer.Option(10, "--min-gap", help="Only pairs i - j > this count."),
    out_dir: Path = typer.Option(Path("results/eval-loops"), "--out-dir", "-o"),
    bow: bool = typer.Option(True, "--bow/--no-bow", help="Also score the ORB bag-of-words peer (orb_bow)."),
    bow_vocabulary: Optional[Path] = typer.Option(None, "--bow-vocabulary", help="ORB vocabulary .npz (default: the committed weights/orb_vocab_k10_L4.npz)."),
) -> None:
    """Loop detection PR curve, AP and max recall at 100 % precision for every MetricNet variant, GeM and the ORB BoW peer."""
    from nets.eval_loops import ALL_VARIANTS, BOW_VARIANT, GEM_VARIANT, eval_loops

    dataset_dir = _shared_default(dataset_dir, "rtabmap_loop_closure_samples", "a folder of images with a loop GT matrix")
    variants = (*ALL_VARIANTS, GEM_VARIANT, BOW_VARIANT) if bow else (*ALL_VARIANTS, GEM_VARIANT)
    rep = eval_loops(dataset_dir, variants, backbone=backbone, layer=layer, out_dir=out_dir, min_gap=min_gap,
                     checkpoint=str(checkpoint) if checkpoint else None, bow_vocabulary=bow_vocabulary)
    from app.console import rich_console
    from rich.table import Table

    table = Table(title=f"loop detection: {dataset_dir} ({rep['n_candidates']} pairs with i - j > {min_gap}, "
                        f"{rep['n_positives']} loops); MetricNet trunk {rep['trunk']}")
    for col in ("variant", "AP", "max recall @ 100 % P"):
        table.add_column(col)
    for name, r in rep["variants"].items():
        label = f"{name} (SLAM default)" if name == BOW_VARIANT else name
        table.add_row(label, f"{r['ap']:.3f}", f"{r['max_recall_at_p100']:.3f}")
    rich_console().print(table)
    typer.echo(f"PR curves and report: {out_dir}")


@app.command("eval-depth")
def eval_depth_cmd(
    weights: Path = typer.Argument(..., help="Depth checkpoint (semslam train depth)."),
    dataloader: str = typer.Argument("synthetic", help="Dataset loader."),
    path: Optional[Path] = typer.Argument(None, help="Dataset path."),
    kind: str = typer.Option("rgbd", "--kind", help="rgbd (dataset depth) | stereo (SGBM) | posed (sparse triangulated from GT poses)."),
    sequence: Optional[str] = typer.Option(None, "--sequence", "-s"),
    start: int = typer.Option(0, "--start"),
    stop: Optional[int] = typer.Option(None, "--stop"),
    step: int = typer.Option(1, "--step"),
    out_dir: Path = typer.Option(Path("results/eval-depth"), "--out-dir", "-o"),
) -> None:
    """Depth metrics (rel, rms, log10, delta1-3) with and without median scaling, plus a few PNGs."""
    import json

    from nets.depth_data import DepthSourceConfig
    from nets.eval_depth import eval_depth

    src = DepthSourceConfig(kind=kind, loader=dataloader, path=str(path) if path else None, sequence=sequence,
                            start=start, stop=stop, step=step)
    typer.echo(json.dumps(eval_depth(weights, src, out_dir), indent=1, default=str))


@bench_app.command("depth")
def bench_depth_cmd(onnx: Optional[Path] = typer.Option(None, "--onnx", help="Also time an exported ONNX model.")) -> None:
    """Depth networks: ms per frame per input size and thread count, parameters, GMACs."""
    from nets.bench_depth import bench_depth, format_bench

    typer.echo(format_bench(bench_depth(onnx_weights=onnx)))


@bench_app.command("backend")
def bench_backend_cmd(
    n_keyframes: int = typer.Option(5000, "--keyframes", min=2),
    n_loops: int = typer.Option(100, "--loops", min=0),
) -> None:
    """Pose-graph update with many keyframes and loops; geometric verification of one candidate."""
    from app.bench_backend import bench_backend

    bench_backend(n_keyframes=n_keyframes, n_loops=n_loops)


@bench_app.command("metricnet")
def bench_metricnet_cmd() -> None:
    """MetricNet speed: feature extraction, per-pair score, query time against database size."""
    from nets.bench_metricnet import bench_metricnet, format_bench

    typer.echo(format_bench(bench_metricnet()))


@bench_app.command("detectors")
def bench_detectors_cmd(images: Optional[Path] = typer.Argument(None, help="Folder of images to time on.")) -> None:
    """Detector ms per image, parameters, MACs; VOC mAP of the trained ones on the synthetic scene."""
    from nets.bench_detectors import bench_detectors, format_bench

    typer.echo(format_bench(bench_detectors(images)))


app.command("view")(view_command)
bench_app.command("viewer")(bench_viewer_command)
app.add_typer(weights_app, name="weights")


@train_app.command("vocabulary")
def train_vocabulary_cmd(
    out: Path = typer.Option(Path("weights/orb_vocab_k10_L4.npz"), "--out", "-o", help="Where to write the vocabulary .npz."),
    k: int = typer.Option(10, "--k", help="Branching factor of the vocabulary tree."),
    levels: int = typer.Option(4, "--levels", help="Depth of the tree (at most k^levels words)."),
) -> None:
    """The ORB bag-of-words vocabulary (slam.bow) on KITTI 07, NYU, TUM fr1 and synthetic frames, never the RTAB-Map set."""
    from slam.bow import train_default_vocabulary

    voc = train_default_vocabulary(k, levels)
    out.parent.mkdir(parents=True, exist_ok=True)
    voc.save(out)
    typer.echo(f"{out}: {voc.n_words} words from {voc.n_train_descriptors} descriptors of {voc.n_train_images} images ({', '.join(voc.sources)})")


def _flags_without_type() -> None:
    """typer 0.29 prints ``<bool>`` as the type of every flag (``--viz/--no-viz <bool>``, ``--help <bool>``),
    and has no setting to turn it off: flags show no type, like click's own help."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich
    if getattr(shown, "_semslam", False):
        return

    def display_type_rich(self, ctx):
        return None if self.is_flag else shown(self, ctx)

    display_type_rich._semslam = True
    TyperOption.display_type_rich = display_type_rich


def main() -> None:
    """The ``semslam`` entry point: any error becomes one line on stderr and a non-zero exit.

    ``SemslamError`` (bad input, unwritable output): exit 2. Any other exception is an internal
    error: one line, exit 1, the traceback in the run's ``semslam.log`` (``SEMSLAM_DEBUG=1`` shows it).
    """
    import os

    from slam.errors import SemslamError

    _flags_without_type()
    try:
        rc = app(standalone_mode=False, prog_name="semslam")
    except typer.Abort:
        typer.echo("semslam: interrupted", err=True)
        sys.exit(130)
    except typer.TyperException as e:  # usage errors (a bad option value, a missing argument): one line too
        ctx = getattr(e, "ctx", None)
        if type(e).__name__ == "NoArgsIsHelpError" or not hasattr(e, "format_message"):
            e.show()
        else:
            hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            typer.echo(f"semslam: error: {' '.join(e.format_message().split())}{hint}", err=True)
        sys.exit(getattr(e, "exit_code", 2))
    except SemslamError as e:
        typer.echo(f"semslam: error: {_error_line(e)}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("semslam: interrupted", err=True)
        sys.exit(130)
    except OSError as e:
        if os.environ.get("SEMSLAM_DEBUG"):
            raise
        where = f"{e.filename}: " if e.filename else ""
        typer.echo(f"semslam: error: {where}{e.strerror or e}{_notes(e)}", err=True)
        sys.exit(2)
    except Exception as e:  # noqa: BLE001 (the one line a user sees instead of a traceback)
        if os.environ.get("SEMSLAM_DEBUG"):
            raise
        typer.echo(f"semslam: internal error: {type(e).__name__}: {_error_line(e)} "
                   "(a bug: please report it; SEMSLAM_DEBUG=1 shows the traceback)", err=True)
        sys.exit(1)
    sys.exit(rc if isinstance(rc, int) else 0)


def _notes(e: BaseException) -> str:
    notes = getattr(e, "__notes__", None)
    return f" ({'; '.join(notes)})" if notes else ""


def _error_line(e: BaseException) -> str:
    return (" ".join(str(e).split()) or type(e).__name__) + _notes(e)


if __name__ == "__main__":
    main()
