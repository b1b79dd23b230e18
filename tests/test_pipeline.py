"""The run loop keeps what it computed: a crash or Ctrl-C leaves a readable results folder."""

import json

import numpy as np
import pytest

from app.config import load_config
from app.pipeline import Pipeline
from slam.metrics import read_kitti, read_tum


class _Raise:
    def __init__(self, at, exc):
        self.at, self.exc = at, exc

    def start(self, camera, gt):
        pass

    def update(self, frame, result, depth, state):
        if frame.index == self.at:
            raise self.exc

    def close(self):
        pass


def _cfg(tmp_path):
    return load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 40, "width": 320, "height": 240}},
                              "output": {"out_dir": str(tmp_path)}})


def test_ctrl_c_leaves_a_partial_result(tmp_path):
    s = Pipeline(_cfg(tmp_path), viewer=_Raise(12, KeyboardInterrupt())).run(progress=False)
    assert s.interrupted and s.n_frames == 13
    t, P = read_tum(s.run_dir / "poses_tum.txt")
    assert len(t) == 13 and len(read_kitti(s.run_dir / "poses_kitti.txt")) == 13
    m = json.loads((s.run_dir / "metrics.json").read_text())
    assert m["interrupted"] and m["frames"] == 13
    assert np.load(s.run_dir / "map_points.npz")["xyz"].shape[0] > 0


def test_crash_leaves_readable_files(tmp_path):
    with pytest.raises(RuntimeError):
        Pipeline(_cfg(tmp_path), viewer=_Raise(7, RuntimeError("boom"))).run(progress=False)
    run = tmp_path / "synthetic-loop" / "latest"
    t, _ = read_tum(run / "poses_tum.txt")
    assert len(t) == 8
    assert (run / "keyframes.csv").read_text().count("\n") >= 2
    assert len((run / "timings.csv").read_text().splitlines()) == 9


def test_sensor_run_on_synthetic_loop_meets_ate_bound(tmp_path):
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 120, "width": 320, "height": 240}},
                             "output": {"out_dir": str(tmp_path)}})
    s = Pipeline(cfg).run(progress=False)
    assert s.n_lost == 0
    assert s.metrics["trajectory"]["ate_se3"]["rmse"] < 0.02


def test_whole_map_writes_at_growing_map_sizes():
    """The semantic files and map.npz: the first keyframe, then at least N keyframes later and at
    twice the keyframes of the last write; by keyframe counts alone (the same in every run)."""
    from app.pipeline import _MapWrites

    def schedule(growth: float, upto: int) -> list[int]:
        w, written = _MapWrites(every=10, growth=growth), []
        for n in range(1, upto):
            if w.due(n):
                w.written(n)
                written.append(n)
        return written

    assert schedule(2.0, 200) == [1, 11, 22, 44, 88, 176]
    assert schedule(1.0, 40) == [1, 11, 21, 31]
