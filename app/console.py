"""The console semslam's commands print their tables to."""

from __future__ import annotations

import os

from rich.console import Console

PIPED_WIDTH = 200
"""Columns when the output is not a terminal (a file, a pipe, a CI log)."""


def rich_console() -> Console:
    """Rich's console. Output that is not a terminal gets ``PIPED_WIDTH`` columns instead of rich's 80
    (unless ``COLUMNS`` says otherwise), so a table written to a file keeps every figure whole: at 80
    columns `semslam bench pipeline > log` printed "11…" for a frame rate."""
    c = Console()
    if not c.is_terminal and "COLUMNS" not in os.environ:
        c = Console(width=PIPED_WIDTH)
    return c
