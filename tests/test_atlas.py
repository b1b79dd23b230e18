"""Several maps (the atlas): a new map after tracking loss, kept, then merged by place recognition.

Frontend (map ids, a new map after ``max_lost_frames``), back end (a new graph component, the merge
transform, the joint optimisation) and loop closing (candidates of another map) together, on the
synthetic loop with a covered camera.
"""

import csv

import numpy as np
import pytest

from app.config import load_config
from app.pipeline import Pipeline
from maps.map_file import read_map

SCENE = {"n_frames": 300, "width": 320, "height": 240}


def _run(out, blackout: bool):
    opts = dict(SCENE, **({"blackout_start": 145, "blackout_frames": 10} if blackout else {}))
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": opts, "start": 110, "n_frames": 90},
                             "slam": {"depth": {"source": "sensor"}, "concurrent": False},  # --sync: which keyframe merges is timing-free
                             "detector": {"name": "none"},
                             "loops": {"encoder": "orb_bow"}, "output": {"out_dir": str(out), "plots": False}})
    p = Pipeline(cfg)
    return p, p.run(progress=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("plain"), False), _run(tmp_path_factory.mktemp("black"), True)


def test_blackout_starts_a_second_map_and_merges_it(runs):
    (_, plain), (p, black) = runs
    assert black.status == "finished", black.error
    assert black.n_lost == 10
    loops = black.metrics["loops"]
    assert loops["maps_merged"] == 1 and loops["maps"] == 1
    # Map 1 began on the first frame after the gap; place recognition merged it into map 0.
    merged = [r for r in csv.DictReader(open(black.run_dir / "loops.csv")) if "map 1 merged into map 0" in r["detail"]]
    assert len(merged) == 1 and merged[0]["status"] == "accepted"
    assert int(merged[0]["query_frame"]) >= 155 > 145 > int(merged[0]["match_frame"])
    # After the merge every keyframe (and the map file) is in map 0, and nothing of map 0 was lost.
    assert {kf.map_id for kf in p.system.keyframes} == {0}
    saved = read_map(black.run_dir)
    assert set(saved.arrays["kf.map_id"].tolist()) == {0}
    first_new = min(kf.id for kf in p.system.keyframes if kf.frame_index >= 155)
    mp = p.system.frontend.map
    assert (mp.alive & (mp.ref_kf < first_new)).sum() > 500
    # All frames in one frame of reference: the trajectory's error stays within 2x of the run without the gap.
    ate_black = black.metrics["trajectory"]["ate_se3"]["rmse"]
    ate_plain = plain.metrics["trajectory"]["ate_se3"]["rmse"]
    assert ate_black < 2.0 * ate_plain + 0.002, (ate_black, ate_plain)


def test_the_pose_graph_keeps_one_component_after_the_merge(runs):
    """The new map's anchor prior is gone: only the first keyframe's prior holds the gauge."""
    _, (p, _) = runs
    state = p.backend.graph.state()
    assert state["prior_ids"].tolist() == [0]
    kinds = state["kind"]
    assert kinds.sum() >= 1 and state["active"][kinds.astype(bool)].any()


def test_without_a_blackout_there_is_one_map_and_no_merge(runs):
    (p, plain), _ = runs
    assert plain.metrics["loops"]["maps_merged"] == 0 and plain.metrics["loops"]["maps"] == 1
    assert np.all(np.array([kf.map_id for kf in p.system.keyframes]) == 0)
