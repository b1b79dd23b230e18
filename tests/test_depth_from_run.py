"""``semslam train depth --from-run``: the depth network fine-tuned on a run's own poses (no ground truth)."""

import numpy as np
import pytest

from app.config import load_config
from app.pipeline import Pipeline
from conftest import run_cli
from nets.depth_data import run_poses
from slam.errors import DatasetError
from slam.metrics import read_kitti
from slam.paths import default_depth_weights


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("from_run")
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 24, "width": 320, "height": 240}},
                             "slam": {"depth": {"source": "sensor"}, "concurrent": False}, "detector": {"name": "none"},
                             "loops": {"encoder": "none"}, "output": {"out_dir": str(tmp), "plots": False}})
    s = Pipeline(cfg).run(progress=False)
    assert s.status == "finished" and s.n_tracked == 24
    return s.run_dir


def test_run_poses_are_the_runs_own(run_dir):
    P = run_poses(run_dir, range(4, 20))
    assert np.array_equal(P, read_kitti(run_dir / "poses_kitti.txt")[4:20])
    with pytest.raises(DatasetError, match="no tracked pose for 6 of frames 0-29"):
        run_poses(run_dir, range(0, 30))


def test_from_run_config_takes_the_runs_data_and_poses(run_dir):
    from app.cli import _from_run_config

    cfg = _from_run_config(run_dir, None, ["iterations=3"])
    (src,) = cfg.train
    assert (src.kind, src.loader, src.start, src.stop, src.poses_from) == ("posed", "synthetic", 0, 24, str(run_dir))
    assert src.options == {"n_frames": 24, "width": 320, "height": 240}
    assert cfg.iterations == 3 and cfg.val == []
    assert cfg.pack_to == str(run_dir / "depth_from_run.pth")
    shipped = default_depth_weights()
    if shipped is None:
        pytest.skip("weights/depth_mobilenet_kitti.pth is not in this checkout")
    assert cfg.init_weights == str(shipped)


def test_sparse_depths_take_the_networks_scale(run_dir):
    """scale_to_network (what --from-run sets): the sparse depths are scaled by their median ratio to
    the network's depth, one factor per frame (scale_per: frame) or the median of those for the whole
    sequence (the default); the run's own scale is gone, its structure kept."""
    shipped = default_depth_weights()
    if shipped is None:
        pytest.skip("weights/depth_mobilenet_kitti.pth is not in this checkout")
    from nets.depth import load_depth_predictor
    from nets.depth_data import DepthSourceConfig, _median_scale, load_source

    base = dict(kind="posed", loader="synthetic", options={"n_frames": 24, "width": 320, "height": 240}, start=4,
                stop=24, step=8, poses_from=str(run_dir), min_depth_m=0.01, max_depth_m=1e4,  # frames 4, 12, 20
                sparse={"baselines_m": (0.2, 0.4), "min_depth_m": 0.1})
    plain = load_source(DepthSourceConfig(**base))
    per_frame = load_source(DepthSourceConfig(**base, scale_to_network=str(shipped), scale_per="frame"))
    per_seq = load_source(DepthSourceConfig(**base, scale_to_network=str(shipped)))
    net = load_depth_predictor(str(shipped))
    assert len(plain) == len(per_frame) == len(per_seq) == 3
    ratios = []
    for a, b in zip(plain, per_frame):
        r = _median_scale(net.predict(a.rgb), a.points)
        ratios.append(r)
        assert len(a.points) > 20 and abs(r - 1) > 0.05  # a KITTI network on the room: another scale
        np.testing.assert_allclose(b.points[:, :2], a.points[:, :2])
        np.testing.assert_allclose(b.points[:, 2], a.points[:, 2] * r, rtol=1e-5)
        assert abs(_median_scale(net.predict(b.rgb), b.points) - 1) < 1e-3
    assert max(ratios) - min(ratios) > 1e-3  # the frames' factors differ, so the two modes do
    for a, c in zip(plain, per_seq):
        np.testing.assert_allclose(c.points[:, 2], a.points[:, 2] * np.median(ratios), rtol=1e-5)
    from app.cli import _from_run_config

    cfg = _from_run_config(run_dir, None, [])
    assert cfg.train[0].scale_to_network == cfg.init_weights == str(shipped)
    assert cfg.train[0].scale_per == "sequence"  # the run (sensor depth) has a consistent scale


def test_train_depth_from_run_writes_weights_that_run(run_dir, capsys):
    if default_depth_weights() is None:
        pytest.skip("weights/depth_mobilenet_kitti.pth is not in this checkout")
    from nets.depth import load_depth_predictor

    r = run_cli(capsys, "train", "depth", "--from-run", run_dir, "--set", "iterations=2", "--set", "batch_size=2",
                "--set", "progress=false")
    assert r.code == 0, r.err
    out = run_dir / "depth_from_run.pth"
    assert out.is_file() and f"--depth-weights {out}" in r.out
    net = load_depth_predictor(str(out))
    depth = net.predict(np.full((240, 320, 3), 128, np.uint8))
    assert depth.shape == (240, 320) and np.isfinite(depth).all() and (depth > 0).all()
    # The fine-tuned network carries its own BA depth sigma (configs/train_depth_from_run.yaml), tighter than the shipped one's.
    assert net.ba_depth_sigma_rel == 0.5 and load_depth_predictor(str(default_depth_weights())).ba_depth_sigma_rel == 1.2


def test_ba_takes_the_networks_depth_sigma_unless_the_config_sets_one():
    from slam.depth import DepthConfig
    from slam.system import SlamConfig, SlamSystem
    from slam.types import Camera

    class Net:  # a stand-in predictor: only its checkpoint's sigma matters here
        ba_depth_sigma_rel = 0.7

        def predict(self, rgb):
            return np.ones(rgb.shape[:2], np.float32)

    cam = Camera(K=np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]), width=320, height=240)
    cfg = SlamConfig(depth=DepthConfig(source="net", weights="unused.pth"))
    assert SlamSystem(cfg, cam, predictor=Net()).frontend.mapper.depth_sigma_rel == 0.7
    Net.ba_depth_sigma_rel = None
    assert SlamSystem(cfg, cam, predictor=Net()).frontend.mapper.depth_sigma_rel == 2.0  # NET_DEPTH_SIGMA_REL
    Net.ba_depth_sigma_rel = 0.7
    set_ = cfg.model_copy(deep=True)
    set_.frontend.mapping.depth_sigma_rel = 1.5
    assert SlamSystem(set_, cam, predictor=Net()).frontend.mapper.depth_sigma_rel == 1.5


def test_from_run_on_a_folder_that_is_no_run(tmp_path, capsys):
    r = run_cli(capsys, "train", "depth", "--from-run", tmp_path)
    lines = [x for x in r.err.splitlines() if x.startswith("semslam:")]
    assert r.code == 2 and len(lines) == 1 and "not a semslam results folder" in lines[0] and str(tmp_path) in lines[0], r.err


def test_from_run_on_a_monocular_run_scales_per_frame_and_warns(run_dir, tmp_path, capsys):
    """A run tracked without depth has a drifting, arbitrary scale: one factor per frame, and a warning
    (on KITTI 07 such a run made a worse teacher than the network itself; benchmarks/NOTES.md)."""
    import json
    import shutil

    from app.cli import _from_run_config

    mono = tmp_path / "mono_run"
    shutil.copytree(run_dir, mono)
    m = json.loads((mono / "metrics.json").read_text())
    m["depth_source"] = "mono"
    (mono / "metrics.json").write_text(json.dumps(m))
    cfg = _from_run_config(mono, None, [])
    assert cfg.train[0].scale_per == "frame"
    err = capsys.readouterr().err
    assert "without depth" in err and str(mono) in err
    _from_run_config(run_dir, None, [])
    assert "without depth" not in capsys.readouterr().err
