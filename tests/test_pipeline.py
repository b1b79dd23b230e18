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


def test_whole_map_writes_keep_to_their_share_of_the_run():
    """The semantic files and map.npz: the first keyframe, then every N keyframes, but never sooner
    after a write than its cost allows for the configured share of the run."""
    import time

    from app.pipeline import _MapWrites

    w = _MapWrites(every=10, max_share=0.1)
    assert w.due(1)
    with w.timed(1):
        time.sleep(0.05)  # a 50 ms write: the next waits at least 0.45 s
    assert not w.due(5), "only 4 keyframes since the last write"
    assert not w.due(11), "10 keyframes, but the last write's cost forbids another yet"
    time.sleep(0.5)
    assert w.due(11)
    assert not w.due(10)
