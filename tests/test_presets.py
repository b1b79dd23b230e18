"""Every run preset in configs/ composes over the defaults, is named in the README with its command,
and runs a few frames on the real data of its kind where ../shared has some."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.config import load_config
from app.pipeline import Pipeline
from slam.paths import shared_dir

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
DATA = shared_dir() / "data"
NOT_RUN_PRESETS = {"camera_example.yaml"}  # a camera file; train_*.yaml are training configs
PRESETS = sorted(p.name for p in CONFIGS.glob("*.yaml") if p.name not in NOT_RUN_PRESETS and not p.name.startswith("train_"))
KINDS = {"kitti_stereo.yaml": "kitti", "kitti_mono.yaml": "kitti", "kitti_mono_triangulation.yaml": "kitti", "tum_rgbd.yaml": "tum",
         "euroc_stereo.yaml": "euroc", "nyu.yaml": "nyu", "folder.yaml": "folder"}


def test_one_preset_per_dataset_kind():
    assert set(PRESETS) == set(KINDS), "a new preset needs its dataset kind here and a tiny run below"


@pytest.mark.parametrize("name", PRESETS)
def test_preset_composes_and_the_readme_names_it(name):
    cfg = load_config(CONFIGS / name)
    assert cfg.dataset.loader == KINDS[name]
    header = (CONFIGS / name).read_text().split("\ndataset:")[0]
    assert f"semslam run {KINDS[name]} " in header and f"--config configs/{name}" in header
    assert f"configs/{name}" in (ROOT / "README.md").read_text()
    # Flags override the file (the CLI's order): the preset's depth source gives way to --depth.
    over = load_config(CONFIGS / name, {"slam": {"depth": {"source": "sensor"}}})
    assert over.slam.depth.source == "sensor" and over.slam.depth.max_depth_m == cfg.slam.depth.max_depth_m


def test_camera_example_is_a_valid_camera():
    from slam.datasets.base import load_camera_yaml

    cam = load_camera_yaml(CONFIGS / "camera_example.yaml")
    assert (cam.width, cam.height) == (640, 480) and 500 < cam.K[0, 0] < 540


def _tiny_run(tmp_path, preset: str, path: Path, n_frames: int, **dataset) -> dict:
    cfg = load_config(CONFIGS / preset, {
        "dataset": {"path": str(path), "n_frames": n_frames, **dataset},
        "output": {"out_dir": str(tmp_path), "plots": False}, "detector": {"name": "none"}, "loops": {"encoder": "none"}})
    s = Pipeline(cfg).run(progress=False)
    assert s.n_frames == n_frames and s.n_keyframes >= 1
    return {"summary": s, "config": (s.run_dir / "config.yaml").read_text()}


def test_kitti_stereo_preset_tracks_real_frames(tmp_path):
    root = DATA / "kitti_odometry_06_f0000-0050_stereo"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    r = _tiny_run(tmp_path, "kitti_stereo.yaml", root, 8, sequence="06")
    assert r["summary"].n_lost == 0 and "source: stereo" in r["config"]
    assert r["summary"].metrics["trajectory"]["ate_se3"]["rmse"] < 0.5


def test_euroc_stereo_preset_tracks_real_frames(tmp_path):
    root = DATA / "euroc_V1_01_easy_first95"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    r = _tiny_run(tmp_path, "euroc_stereo.yaml", root, 8)
    assert r["summary"].n_lost == 0 and "max_depth_m: 10.0" in r["config"]


def test_kitti_mono_triangulation_preset_initialises_and_tracks_real_frames(tmp_path):
    root = DATA / "kitti_odometry_07_f0000-0159"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    r = _tiny_run(tmp_path, "kitti_mono_triangulation.yaml", root, 20, sequence="07")
    m = r["summary"].metrics
    assert "extractor: orbslam" in r["config"] and m["depth_source"] == "mono"
    # KITTI 07 from frame 0 initialises on frame 4 (README); every later frame tracked.
    assert m["init_frame"] <= 6 and r["summary"].n_lost == 0
    assert m["trajectory"]["n_matched"] == 20 - m["frames_before_init"]


@pytest.fixture(scope="module")
def random_depth_net(tmp_path_factory) -> Path:
    """A tiny randomly initialised depth checkpoint: the presets needing a network run end to end with it."""
    import torch

    from nets.depth import DepthNetConfig, PredictorConfig, build_depth_net, save_checkpoint

    torch.manual_seed(0)
    cfg = DepthNetConfig(arch="mobilenet_v2", encoder_weights=None, decoder_channels=(32, 24, 16, 16))
    path = tmp_path_factory.mktemp("depth") / "random.pth"
    save_checkpoint(path, build_depth_net(cfg).eval(), cfg, PredictorConfig(input_hw=(48, 64), num_threads=1))
    return path


@pytest.mark.parametrize("preset, folder, extra", [
    ("kitti_mono.yaml", "kitti_odometry_07_f0000-0159", {"sequence": "07"}),
    ("folder.yaml", "nyu_depth_v2_samples/densedepth_examples_rgb_only", {}),
])
def test_depth_net_presets_run_with_a_network(tmp_path, random_depth_net, preset, folder, extra, monkeypatch):
    root = DATA / folder
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    monkeypatch.chdir(ROOT)  # folder.yaml names configs/camera_example.yaml relative to the repository
    cfg = load_config(CONFIGS / preset, {"dataset": {"path": str(root), "n_frames": 3, **extra},
                                         "slam": {"depth": {"weights": str(random_depth_net)}},
                                         "output": {"out_dir": str(tmp_path), "plots": False},
                                         "detector": {"name": "none"}, "loops": {"encoder": "none"}})
    p = Pipeline(cfg)
    assert p.backend.mode == "sim3" and p.system.frontend is not None
    s = p.run(progress=False)
    assert s.n_frames == 3


def test_tum_and_nyu_presets_read_their_kind(tmp_path):
    """No TUM or NYU RGB-D sequence is in ../shared: the presets' datasets are built from tiny written ones."""
    import cv2
    import numpy as np

    tum = tmp_path / "rgbd_dataset_freiburg1_tiny"
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb_lines, depth_lines = [], []
    for k in range(3):
        t = 1305031102.0 + k / 30
        cv2.imwrite(str(tum / "rgb" / f"{t:.6f}.png"), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
        cv2.imwrite(str(tum / "depth" / f"{t:.6f}.png"), np.full((480, 640), 5000 * 2, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (tum / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (tum / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    from slam.datasets import build_dataset

    cfg = load_config(CONFIGS / "tum_rgbd.yaml")
    ds = build_dataset(cfg.dataset.loader, str(tum), None, **cfg.dataset.options)
    assert len(ds) == 3 and ds.camera.width == 640
    assert float(np.median(ds[0].depth_m)) == pytest.approx(2.0)

    nyu = tmp_path / "nyu_raw"
    nyu.mkdir()
    for k in range(2):  # a raw capture: RGB PPM + Kinect disparity PGM (byte-swapped), as nets' tests write
        t = 1294439283.377657 + k / 30
        cv2.imwrite(str(nyu / f"r-{t:.6f}-{2381571548 + k}.ppm"), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
        cv2.imwrite(str(nyu / f"d-{t + 0.002:.6f}-{2381571548 + k}.pgm"), np.full((480, 640), 900, np.uint16).byteswap())
    cfg = load_config(CONFIGS / "nyu.yaml")
    ds = build_dataset(cfg.dataset.loader, str(nyu), None, **cfg.dataset.options)
    assert len(ds) == 2 and ds[0].depth_m is not None and np.isfinite(ds[0].depth_m).any()
