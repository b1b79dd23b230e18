"""``semslam bench pipeline --repeat``: every repetition is reported with its own floor, and the medians."""

import json

import numpy as np

import app.bench_pipeline as bp
from app.config import load_config


def _small(case, out_dir, concurrent, n_frames=None):
    """The demo case at 320 x 240 with the synthetic scene's labels as the detector (the oracle stand-in)."""
    return load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": n_frames, "width": 320, "height": 240}},
                              "slam": {"depth": {"source": "sensor"}, "concurrent": concurrent},
                              "detector": {"name": "oracle"}, "output": {"out_dir": out_dir, "plots": False}})


def test_repeat_reports_each_repetition_and_the_medians(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bp, "case_config", _small)
    out = tmp_path / "bench.json"
    res = bp.bench_pipeline(["demo"], str(tmp_path / "runs"), sync=True, n_frames=12, json_out=out, repeat=3)["demo"]
    reps = res["repeats"]
    assert len(reps) == 3
    for r in reps:
        assert r["fps_concurrent"] > 0 and r["fps_sync"] > 0 and r["floor_ms"] > 0
        assert r["ate_change_vs_sync"] is not None
    fps = [r["fps_concurrent"] for r in reps]
    assert res["median"]["fps_concurrent"] == float(np.median(fps))
    assert res["median"]["ratio_concurrent"] == float(np.median([r["ratio_concurrent"] for r in reps]))
    # The run tables show the repetition of median concurrent fps, its ratio against its own floor.
    assert res["concurrent"]["fps"] == sorted(fps)[1]
    assert abs(res["concurrent"]["ratio_to_floor"] - res["concurrent"]["frame_ms_mean"] / res["floor_ms"]) < 1e-9
    assert json.loads(out.read_text())["demo"]["median"]["fps_concurrent"] == res["median"]["fps_concurrent"]
    assert "demo median" in capsys.readouterr().out


def test_one_repetition_keeps_the_single_run_report(tmp_path, monkeypatch):
    monkeypatch.setattr(bp, "case_config", _small)
    res = bp.bench_pipeline(["demo"], str(tmp_path), sync=False, n_frames=8)["demo"]
    assert "repeats" not in res and "sync" not in res
    assert res["concurrent"]["frames"] == 8
