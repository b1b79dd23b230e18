"""app.batch: spec checks, the Ray batch of tiny synthetic runs (failure recorded, resume), the report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from app.batch import TABLE_COLUMNS, collect_rows, expand, is_done, load_spec, run_batch, write_report
from slam.errors import ConfigError

TINY = {"n_frames": 100, "width": 160, "height": 120}
"""The synthetic loop at 100 frames a lap; the runs process its first 12 (``n_frames`` of the entry)."""


def _spec(tmp_path: Path, runs: list[dict], **top) -> Path:
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump({"out_dir": str(tmp_path / "batch"), "overrides": {"detector": {"name": "none"}, "output": {"plots": False}},
                                 "runs": runs, **top}))
    return p


SYN = {"name": "syn", "loader": "synthetic", "depth": "sensor", "options": TINY, "n_frames": 12,
       "variants": {"n0": {"dataset": {"options": {**TINY, "depth_noise_m": 0.0}}},
                    "n8": {"dataset": {"options": {**TINY, "depth_noise_m": 0.008}}}}}


def test_expand_is_entries_times_variants_times_repeats(tmp_path):
    spec = load_spec(_spec(tmp_path, [SYN, {"name": "k", "loader": "kitti", "path": "/nowhere", "sequence": "06", "repeats": 3}],
                           resources={"num_cpus": 2}))
    tasks = expand(spec)
    assert [t.run_id for t in tasks] == ["syn-n0", "syn-n8", "k-r0", "k-r1", "k-r2"]
    assert tasks[1].overrides["dataset"]["options"] == {**TINY, "depth_noise_m": 0.008}
    assert tasks[1].overrides["detector"] == {"name": "none"} and tasks[1].num_cpus == 2
    assert tasks[1].config_label == "syn/n8" and tasks[2].sequence_label == "kitti-06"
    assert tasks[4].overrides["output"]["out_dir"] == str(tmp_path / "batch" / "runs" / "k-r2")


@pytest.mark.parametrize("runs, top, expect", [
    ([{"name": "a", "loader": "nosuch"}], {}, "runs.0 (a): unknown loader 'nosuch'; expected one of"),
    ([{"name": "a", "loader": "synthetic", "bogus": 1}], {}, "runs.0.bogus: Extra inputs are not permitted"),
    ([{"name": "a", "loader": "synthetic", "overrides": {"slam": {"nokey": 1}}}], {}, "runs.0 (a): slam.nokey"),
    ([{"name": "a", "loader": "synthetic", "config": "/no/preset.yaml"}], {}, "config /no/preset.yaml: file not found"),
    ([{"name": "a", "loader": "synthetic"}, {"name": "a", "loader": "synthetic"}], {}, "two runs are named 'a'"),
    ([], {}, "runs: List should have at least 1 item"),
])
def test_bad_spec_is_one_line_naming_the_file_and_value(tmp_path, runs, top, expect):
    p = _spec(tmp_path, runs, **top)
    with pytest.raises(ConfigError) as e:
        expand(load_spec(p), p)
    assert str(p) in str(e.value) and expect in str(e.value) and "\n" not in str(e.value)


def test_spec_that_is_not_yaml(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("runs: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: does not parse as YAML"):
        load_spec(p)
    with pytest.raises(ConfigError, match=r"batch spec not found"):
        load_spec(tmp_path / "missing.yaml")


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray with 2 CPUs for the module (ray.init is the slow part); run_batch joins it."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def test_batch_on_ray_records_a_failure_finishes_the_rest_and_resumes(tmp_path, ray_local):
    bad = {"name": "bad", "loader": "kitti", "path": str(tmp_path / "no_kitti"), "sequence": "06"}
    spec = load_spec(_spec(tmp_path, [SYN, bad]))
    tasks = expand(spec)
    res = run_batch(tasks, spec.out_dir, progress=False)  # joins the fixture's Ray
    by_id = {r["run_id"]: r for r in res.records}
    assert by_id["syn-n0"]["status"] == by_id["syn-n8"]["status"] == "finished"
    assert by_id["bad"]["status"] == "error" and "no_kitti: no such folder" in by_id["bad"]["error"]
    assert "\n" not in by_id["bad"]["error"] and by_id["syn-n0"]["threads"] == 1 and by_id["syn-n0"]["cpu_s"] > 0
    # Each run's own results folder, as semslam run writes it, with the metrics the table reads.
    m = json.loads((Path(by_id["syn-n0"]["results"]) / "metrics.json").read_text())
    assert m["status"] == "finished" and m["frames"] == 12
    rows = {r["run_id"]: r for r in collect_rows(spec.out_dir)}
    assert rows["syn-n0"]["ate_se3_m"] == pytest.approx(m["trajectory"]["ate_se3"]["rmse"])
    assert rows["syn-n8"]["ate_se3_m"] != rows["syn-n0"]["ate_se3_m"]  # the depth noise reaches the run
    assert rows["bad"]["status"] == "error" and rows["bad"]["ate_se3_m"] is None
    header = (Path(spec.out_dir) / "table.csv").read_text().splitlines()[0]
    assert header == ",".join(TABLE_COLUMNS) and (Path(spec.out_dir) / "comparison.png").stat().st_size > 10_000
    assert "| syn-n8 | synthetic | syn/n8 |" in (Path(spec.out_dir) / "table.md").read_text()

    # Resume: one finished run is made to look killed half-way; only it and the failed one run again.
    rec_p = Path(spec.out_dir) / "runs" / "syn-n8" / "batch_run.json"
    rec = json.loads(rec_p.read_text())
    rec["status"] = "running"
    rec_p.write_text(json.dumps(rec))
    first_n0 = by_id["syn-n0"]["results"]
    assert is_done(spec.out_dir, tasks[0]) and not is_done(spec.out_dir, tasks[1])
    changed = expand(load_spec(_spec(tmp_path, [{**SYN, "n_frames": 11}, bad])))[0]
    assert changed.run_id == "syn-n0" and not is_done(spec.out_dir, changed)  # a changed spec runs again
    again = run_batch(tasks, spec.out_dir, progress=False)
    assert again.skipped == ["syn-n0"]
    by_id2 = {r["run_id"]: r for r in again.records}
    assert by_id2["syn-n0"]["results"] == first_n0
    assert by_id2["syn-n8"]["status"] == "finished" and by_id2["syn-n8"]["results"] != by_id["syn-n8"]["results"]
    rows2 = {r["run_id"]: r for r in collect_rows(spec.out_dir)}
    assert rows2["syn-n8"]["ate_se3_m"] == pytest.approx(rows["syn-n8"]["ate_se3_m"], abs=1e-9)  # same run, same figures


def test_report_of_a_batch_killed_half_way(tmp_path):
    """A run record left ``running`` by a killed batch, whose results folder says running with a dead
    pid, is reported as killed; the report rebuilds from the folders alone."""
    run = tmp_path / "runs" / "a"
    res = run / "synthetic-loop" / "2026-01-01_00-00-00"
    res.mkdir(parents=True)
    (res / "metrics.json").write_text(json.dumps({"status": "running", "pid": 2 ** 22 + 12345, "frames": 5, "lost_frames": 0}))
    (run / "batch_run.json").write_text(json.dumps({"run_id": "a", "sequence_label": "synthetic", "config_label": "a",
                                                    "repeat": 0, "status": "running", "results": str(res)}))
    csv_p, md_p, plot_p = write_report(tmp_path)
    rows = collect_rows(tmp_path)
    assert rows[0]["status"] == "killed" and rows[0]["frames"] == 5
    assert plot_p is None and "| a | synthetic | a | 0 | killed | 5 |" in md_p.read_text()


def test_cli_batch_report_and_bad_input(tmp_path):
    from typer.testing import CliRunner

    from app.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["batch", "--report", str(tmp_path / "none")])
    assert r.exit_code != 0 and "no such folder" in str(r.exception)
    (tmp_path / "runs").mkdir()
    r = runner.invoke(app, ["batch", "--report", str(tmp_path)])
    assert r.exit_code == 0 and (tmp_path / "table.md").is_file() and (tmp_path / "table.csv").is_file()
