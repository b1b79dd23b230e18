"""Tables printed to a file or a pipe keep their figures whole."""

from __future__ import annotations

import io

from rich.table import Table

from app.console import PIPED_WIDTH, rich_console


def test_piped_output_is_wide_enough_for_the_bench_table(monkeypatch):
    monkeypatch.delenv("COLUMNS", raising=False)
    c = rich_console()
    assert not c.is_terminal and c.width == PIPED_WIDTH
    t = Table()
    for name in ("case", "mode", "frames", "kf", "fps", "mean ms", "p50 ms", "p99 ms", "floor ms", "ratio", "ATE SE(3) m", "ATE vs sync", "worker"):
        t.add_column(name)
    t.add_row("kitti06", "concurrent", "51", "26", "11.23", "86", "99", "248", "28.7", "3.0", "0.0704", "+0.0 %", "26/26 kf, 0 dropped")
    c.file = io.StringIO()
    c.print(t)
    out = c.file.getvalue()
    assert "11.23" in out and "26/26 kf, 0 dropped" in out and "…" not in out


def test_columns_still_decides_when_set(monkeypatch):
    monkeypatch.setenv("COLUMNS", "90")
    assert rich_console().width == 90
