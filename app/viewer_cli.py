"""Command-line pieces of the viewer, importable without rerun (so ``semslam --help`` stays instant).

The lead registers them in ``app/cli.py``::

    from app.viewer_cli import bench_viewer_command, view_command
    app.command("view")(view_command)
    bench_app.command("viewer")(bench_viewer_command)

and gives ``run`` and ``demo`` three parameters::

    viz: bool = typer.Option(False, "--viz/--no-viz", help=VIZ_HELP),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help=RRD_HELP),
    serve: bool = typer.Option(False, "--serve", help=SERVE_HELP),

and, instead of ``summary = Pipeline(cfg).run(progress=progress)``::

    from app.viewer_rerun import build_viewer, finish_viewer

    viewer = build_viewer(viz, rrd, serve)
    if serve:
        typer.echo(f"rerun web viewer: {viewer.web_url}")
    summary = Pipeline(cfg, viewer=viewer).run(progress=progress)
    _print_summary(summary)
    finish_viewer(viewer, summary.run_dir)  # links <run_dir>/recording.rrd; --serve: serves until Ctrl-C
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

VIZ_HELP = "Show the run live in rerun: connect to a running viewer, else spawn one (needs a display)."
RRD_HELP = "Record the run to this .rrd file (headless machines; open it with `rerun FILE` or `semslam view`)."
SERVE_HELP = "Serve the run to a web viewer on 127.0.0.1 (gRPC 9876, web 9090); keeps serving after the run until Ctrl-C."


def view_command(
    result_dir: Path = typer.Argument(..., help="A results folder (or its `latest` link)."),
    serve: bool = typer.Option(False, "--serve", help="Serve to a web viewer on 127.0.0.1 instead of opening a native viewer."),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help="Write the rebuilt recording to this .rrd file instead of showing it."),
) -> None:
    """Re-open a finished run in rerun: its recording.rrd if it has one, else rebuilt from its files."""
    from app.results import check_output_file
    from app.viewer_rerun import view_results

    if rrd is not None:
        check_output_file(rrd, "--rrd")
    if serve and rrd is None:
        typer.echo("serving the run to the web viewer; Ctrl-C stops")
    out = view_results(result_dir, serve=serve, rrd_out=rrd)
    if rrd is not None:
        typer.echo(f"wrote {out}")


def bench_viewer_command(
    n_frames: int = typer.Option(150, "--n-frames", "-n", help="Frames of the synthetic loop."),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    repeats: int = typer.Option(1, "--repeats", help="Interleaved run pairs per viewer (null, rrd, rrd, null, ...)."),
    lean: bool = typer.Option(False, "--lean", help="Tracking only (no detector, no loop encoder): the viewer's worst case."),
) -> None:
    """Wall time of the synthetic loop with --rrd against --no-viz (target ratio at most 1.2)."""
    from app.bench_viewer import bench_viewer

    bench_viewer(n_frames, width, height, repeats, lean)
