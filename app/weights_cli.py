"""``semslam weights list | fetch | verify``: the weights registry (``nets.weights``) on the command line."""

from __future__ import annotations

from typing import Optional

import typer

weights_app = typer.Typer(help="Pretrained weights: what semslam can use, where each comes from, download and check.",
                          no_args_is_help=True)


def _size(n: int | None) -> str:
    return "?" if n is None else f"{n / 1e6:.1f} MB"


@weights_app.command("list")
def list_cmd(
    full: bool = typer.Option(False, "--full", help="Also print each entry's URL, sha256, licence and checksum origin."),
) -> None:
    """Every model in the registry: purpose, size, where a verified copy was found."""
    from nets.weights import cache_dir, download_dir, status_rows

    typer.echo(f"downloads go to {download_dir()} (cache {cache_dir()})")
    for r in status_rows():
        typer.echo(f"{r['name']:38s} {_size(r['size_bytes']):>9s}  {r['status']:18s} {r['path'] or '-'}")
        typer.echo(f"    {r['purpose']}")
        if full:
            typer.echo(f"    file     {r['file']}\n    source   {r['url'] or '- (mirrors only)'}\n"
                       f"    sha256   {r['sha256'] or '-'}\n    checksum {r['checksum_origin']}\n    licence  {r['licence']}")


@weights_app.command("fetch")
def fetch_cmd(
    names: Optional[list[str]] = typer.Argument(None, help="Entries to fetch (default: the ones the default run uses)."),
    all_: bool = typer.Option(False, "--all", help="Fetch every entry (the Faster R-CNN files are 74-167 MB each)."),
) -> None:
    """Download what is missing (progress, resume, sha256 check); a verified local copy is kept as it is."""
    from nets.weights import DEFAULT_FETCH, fetch, locate, registry, terminal_progress

    todo = list(registry()) if all_ else (names or list(DEFAULT_FETCH))
    for name in todo:
        before = locate(name)
        path = fetch(name, progress=terminal_progress(name))
        typer.echo(f"{name}: {'present' if before is not None else 'fetched'} {path}")


@weights_app.command("verify")
def verify_cmd() -> None:
    """Check the sha256 (or torchvision's hash prefix) of every copy found; exit 1 on a mismatch."""
    from nets.weights import verify_all

    rows = verify_all()
    bad = 0
    for name, path, status in rows:
        bad += status != "ok"
        typer.echo(f"{'ok ' if status == 'ok' else 'BAD'} {name:40s} {path}" + ("" if status == "ok" else f"  ({status})"))
    if not rows:
        typer.echo("no weights found (semslam weights fetch)")
    if bad:
        raise typer.Exit(1)
