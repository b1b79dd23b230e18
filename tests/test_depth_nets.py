"""Depth networks (seed 004 FCN-8s and the MobileNetV2 fast variant), berHu, metrics, training,
checkpoints, ONNX export, sparse triangulated depth, augmentation and depth warping."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from nets.depth import (
    DepthNetConfig,
    DepthNetPredictor,
    PredictorConfig,
    build_depth_net,
    export_onnx,
    load_depth_predictor,
    pack_checkpoint,
    read_checkpoint,
    save_checkpoint,
    warp_depth,
)
from nets.depth_data import AugmentConfig, DepthSample, make_item, rasterize_points
from nets.depth_fcn import FCN8sDepth
from nets.depth_losses import berhu_loss, photometric_error, scale_invariant_loss, warp_image
from nets.depth_metrics import DepthMetricAccumulator, depth_metrics
from nets.depth_mobilenet import IMAGENET_MOBILENET_V2, MobileNetV2Depth
from slam.errors import DepthError

torch.set_num_threads(1)
TINY_FCN = DepthNetConfig(arch="fcn8s_vgg16", width=1 / 16)
TINY_MB = DepthNetConfig(arch="mobilenet_v2", encoder_weights=None, decoder_channels=(32, 24, 16, 16))


@pytest.fixture(scope="module")
def synthetic_frames():
    from slam.datasets import build_dataset

    ds = build_dataset("synthetic", None, n_frames=40, width=96, height=72, trajectory="line")
    return ds, [ds[i] for i in (0, 4, 8, 12)]


# ----------------------------------------------------------------------------------------------
# Architectures


@pytest.mark.parametrize("hw", [(64, 64), (97, 131), (228, 304)])
def test_fcn_any_input_size(hw):
    torch.manual_seed(0)
    net = FCN8sDepth(width=1 / 16, confidence=True).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 3, *hw))
    assert out["depth_m"].shape == (1, 1, *hw) and out["confidence"].shape == (1, 1, *hw)
    assert bool((out["depth_m"] > 0).all()) and bool(((out["confidence"] > 0) & (out["confidence"] < 1)).all())


def test_fcn_is_the_seeds_vgg16():
    net = FCN8sDepth(width=1 / 16)
    convs = [m for b in (net.block1, net.block2, net.block3, net.block4, net.block5) for m in b if isinstance(m, torch.nn.Conv2d)]
    pools = [m for b in (net.block1, net.block2, net.block3, net.block4, net.block5) for m in b if isinstance(m, torch.nn.MaxPool2d)]
    assert len(convs) == 13 and all(c.kernel_size == (3, 3) and c.padding == (1, 1) and c.stride == (1, 1) for c in convs)
    assert len(pools) == 5
    assert net.fc6[0].kernel_size == (7, 7) and net.fc7[0].kernel_size == (1, 1) and net.score_fr.out_channels == 1
    # Output stride 32: a 228x304 input gives 7x9 at pool5 (seed 004).
    seen = {}
    net.block5.register_forward_hook(lambda m, i, o: seen.update(pool5=o.shape[-2:]))
    net.eval()(torch.zeros(1, 3, 228, 304))
    assert tuple(seen["pool5"]) == (7, 9)
    with torch.device("meta"):  # count the full-width parameters without allocating them
        full = sum(p.numel() for p in FCN8sDepth(width=1.0).parameters())
    assert 130e6 < full < 140e6  # VGG16 convs (14.7 M) + fc6 7x7x512x4096 (102.8 M) + fc7 (16.8 M)


@pytest.mark.parametrize("channels", [(32, 24, 16, 16), (32, 24, 16)])
@pytest.mark.parametrize("hw", [(64, 96), (97, 131), (128, 416)])
def test_mobilenet_any_input_size(hw, channels):
    torch.manual_seed(0)
    net = MobileNetV2Depth(None, decoder_channels=channels).eval()
    with torch.no_grad():
        d = net(torch.randn(1, 3, *hw))["depth_m"]
    assert d.shape == (1, 1, *hw) and d.dtype == torch.float32 and bool((d > 0).all())


def test_mobilenet_cached_frozen_prefix_gives_the_same_depth():
    torch.manual_seed(0)
    net = MobileNetV2Depth(None, decoder_channels=(32, 24, 16), frozen_encoder_blocks=14, coord_channels=True).eval()
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        full = net(x)["depth_m"]
        cached = net(frozen=net.frozen_features(x))["depth_m"]
    torch.testing.assert_close(full, cached)


def test_mobilenet_loads_the_imagenet_encoder():
    if not IMAGENET_MOBILENET_V2.is_file():
        pytest.skip(f"{IMAGENET_MOBILENET_V2} not present")
    state = torch.load(IMAGENET_MOBILENET_V2, map_location="cpu", weights_only=True)
    net = MobileNetV2Depth(IMAGENET_MOBILENET_V2, frozen_encoder_blocks=4)
    key = next(k for k in state if k.endswith("0.0.weight"))
    assert torch.equal(net.encoder.state_dict()[key.removeprefix("features.")], state[key])
    assert not any(p.requires_grad for p in net.encoder[:4].parameters())
    assert all(p.requires_grad for p in net.encoder[4:].parameters())
    net.train()
    assert not net.encoder[0][1].training and net.head.training  # frozen encoder BN statistics


# ----------------------------------------------------------------------------------------------
# Loss and metrics against hand-computed values


def test_berhu_by_hand():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0, 100.0]).reshape(1, 1, 1, 5)
    gt = torch.tensor([1.0, 1.0, 1.0, 9.0, 1.0]).reshape(1, 1, 1, 5)
    mask = torch.tensor([True, True, True, True, False]).reshape(1, 1, 1, 5)
    # x = 0, 1, 2, -5 on valid pixels: c = 5 / 5 = 1; L = 0, 1, (4 + 1) / 2, (25 + 1) / 2.
    assert float(berhu_loss(pred, gt, mask)) == pytest.approx((0 + 1 + 2.5 + 13) / 4)
    # All residuals within c: plain L1. c is recomputed per batch: x = 0.1, 0.5 -> c = 0.1.
    p2 = torch.tensor([1.1, 1.5]).reshape(1, 1, 1, 2)
    g2 = torch.ones(1, 1, 1, 2)
    m2 = torch.ones(1, 1, 1, 2, dtype=torch.bool)
    assert float(berhu_loss(p2, g2, m2)) == pytest.approx((0.1 + (0.25 + 0.01) / 0.2) / 2)
    assert float(berhu_loss(p2, g2, torch.zeros_like(m2))) == 0.0


def test_scale_invariant_by_hand():
    gt = torch.tensor([1.0, 2.0, 4.0]).reshape(1, 1, 1, 3)
    mask = torch.ones_like(gt, dtype=torch.bool)
    assert float(scale_invariant_loss(3 * gt, gt, mask, lam=1.0)) == pytest.approx(0.0, abs=1e-6)
    d = math.log(3)
    assert float(scale_invariant_loss(3 * gt, gt, mask, lam=0.5)) == pytest.approx(d * d - 0.5 * d * d, rel=1e-5)


def test_depth_metrics_by_hand():
    gt = np.array([1.0, 4.0, 1.0, 1.0, 2.0, 0.0])
    pred = np.array([2.0, 4.0, 1.5, 1.8, 2.2, 7.0])  # last pixel has no ground truth
    m = depth_metrics(pred, gt)
    err = np.array([1.0, 0.0, 0.5, 0.8, 0.2])
    t = gt[:5]
    assert m["n"] == 5
    assert m["rel"] == pytest.approx(np.mean(err / t))  # (1 + 0 + .5 + .8 + .1) / 5 = 0.48
    assert m["rel"] == pytest.approx(0.48)
    assert m["rms"] == pytest.approx(math.sqrt((1 + 0 + 0.25 + 0.64 + 0.04) / 5))
    assert m["log10"] == pytest.approx((math.log10(2) + 0 + math.log10(1.5) + math.log10(1.8) + math.log10(1.1)) / 5)
    # ratios 2, 1, 1.5, 1.8, 1.1 against 1.25, 1.5625, 1.953125
    assert (m["delta1"], m["delta2"], m["delta3"]) == (pytest.approx(2 / 5), pytest.approx(3 / 5), pytest.approx(4 / 5))
    ms = depth_metrics(2.0 * gt, gt, median_scaling=True)
    assert ms["scale"] == pytest.approx(0.5) and ms["rel"] == pytest.approx(0.0) and ms["delta1"] == 1.0
    acc = DepthMetricAccumulator()
    acc.add(pred.reshape(2, 3), gt.reshape(2, 3))
    acc.add(2.0 * gt.reshape(2, 3), gt.reshape(2, 3))
    s = acc.summary()
    assert s["raw"]["images"] == 2 and s["raw"]["rel"] == pytest.approx((0.48 + 1.0) / 2)
    assert s["median_scaled"]["rel"] < s["raw"]["rel"]


# ----------------------------------------------------------------------------------------------
# Training


def test_one_training_step_lowers_the_loss(synthetic_frames):
    from nets.train_depth import LossConfig, compute_loss

    ds, frames = synthetic_frames
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    items = [make_item(DepthSample(f.rgb, ds.camera.K, depth_m=f.depth_m), (64, 80), AugmentConfig(enabled=False), rng) for f in frames]
    model = build_depth_net(TINY_MB).train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    cfg = LossConfig(berhu=1.0, smoothness=0.01)
    before, terms = compute_loss(model, items, cfg)
    opt.zero_grad()
    before.backward()
    opt.step()
    after, _ = compute_loss(model, items, cfg)
    assert set(terms) == {"berhu", "smoothness"}
    assert float(after.detach()) < 0.95 * float(before.detach())


def test_train_depth_checkpoint_resume_and_eval(tmp_path: Path):
    from nets.eval_depth import eval_depth
    from nets.train_depth import TrainDepthConfig, train_depth

    syn = {"kind": "rgbd", "loader": "synthetic", "options": {"n_frames": 6, "width": 96, "height": 72}}
    cfg = TrainDepthConfig(net=TINY_MB, predictor={"input_hw": (48, 64), "num_threads": 2}, train=[syn],
                           val=[{**syn, "start": 4}], optimizer="adam", lr=1e-3, batch_size=2, iterations=2, val_every=1,
                           out_dir=str(tmp_path / "run"), progress=False, num_threads=1)
    last = train_depth(cfg)
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    assert {"model", "optimizer", "lr_scheduler", "epoch", "config"} <= set(ckpt) and ckpt["iteration"] == 2
    assert (tmp_path / "run" / "best.pth").is_file() and (tmp_path / "run" / "log.jsonl").is_file()
    resumed = train_depth(cfg.model_copy(update={"resume": str(last), "iterations": 3, "val": []}))
    assert torch.load(resumed, map_location="cpu", weights_only=True)["iteration"] == 3
    res = eval_depth(resumed, {**syn, "start": 3}, tmp_path / "eval", n_images=2)
    assert res["images"] == 3 and 0 < res["raw"]["rel"] < 10 and 0 <= res["median_scaled"]["delta1"] <= 1
    assert len(list((tmp_path / "eval").glob("depth_*.png"))) == 2 and (tmp_path / "eval" / "metrics.json").is_file()


def test_train_on_generated_nyu_raw_folder(tmp_path: Path):
    """The NYU path of training, on a raw capture folder in NYU's own format (NYU is not available here)."""
    import cv2

    from nets.train_depth import TrainDepthConfig, train_depth

    for k in range(2):
        t = 1294439283.377657 + k / 30
        cv2.imwrite(str(tmp_path / f"r-{t:.6f}-{2381571548 + k}.ppm"), np.full((480, 640, 3), 60 + 40 * k, np.uint8))
        raw = np.full((480, 640), 900 + 50 * k, np.uint16)  # disparity words, little-endian inside a PGM
        cv2.imwrite(str(tmp_path / f"d-{t + 0.002:.6f}-{2381571548 + k}.pgm"), raw.byteswap())
    cfg = TrainDepthConfig(net=TINY_MB, predictor={"input_hw": (48, 64)},
                           train=[{"kind": "rgbd", "loader": "nyu", "path": str(tmp_path), "max_depth_m": 10.0}],
                           iterations=1, batch_size=2, out_dir=str(tmp_path / "run"), progress=False, num_threads=1)
    ckpt = torch.load(train_depth(cfg), map_location="cpu", weights_only=True)
    assert ckpt["iteration"] == 1 and ckpt["config"]["train"][0]["loader"] == "nyu"


# ----------------------------------------------------------------------------------------------
# Checkpoints, predictor and ONNX


def _save_tiny(path: Path, net_cfg: DepthNetConfig, hw=(48, 64)) -> torch.nn.Module:
    torch.manual_seed(0)
    model = build_depth_net(net_cfg).eval()
    save_checkpoint(path, model, net_cfg, PredictorConfig(input_hw=hw, num_threads=1))
    return model


@pytest.mark.parametrize("net_cfg", [TINY_FCN, TINY_MB], ids=["fcn", "mobilenet"])
def test_load_depth_predictor_round_trip(tmp_path: Path, net_cfg):
    from slam.depth import DepthPredictor

    model = _save_tiny(tmp_path / "d.pth", net_cfg)
    pred = load_depth_predictor(str(tmp_path / "d.pth"), backend="torch")
    assert isinstance(pred, DepthNetPredictor) and isinstance(pred, DepthPredictor)
    assert pred.input_hw == (48, 64) and pred.num_threads == 1
    rgb = np.random.default_rng(0).integers(0, 255, (75, 101, 3), dtype=np.uint8)
    d = pred.predict(rgb)
    assert d.shape == (75, 101) and d.dtype == np.float32 and (d > 0).all()
    direct = DepthNetPredictor(model, (48, 64), 1).predict(rgb)
    np.testing.assert_allclose(d, direct, rtol=1e-5)


def test_load_depth_predictor_errors(tmp_path: Path):
    with pytest.raises(DepthError, match="not found.*semslam train depth"):
        load_depth_predictor(str(tmp_path / "missing.pth"))
    torch.save({"model": {}}, tmp_path / "other.pth")
    with pytest.raises(DepthError, match="not a semslam depth checkpoint.*semslam train depth"):
        load_depth_predictor(str(tmp_path / "other.pth"))
    (tmp_path / "junk.pth").write_text("not a checkpoint")
    with pytest.raises(DepthError, match="not a semslam depth checkpoint"):
        load_depth_predictor(str(tmp_path / "junk.pth"))
    model = build_depth_net(TINY_FCN)
    save_checkpoint(tmp_path / "mismatch.pth", model, TINY_MB, PredictorConfig())
    with pytest.raises(DepthError, match="do not fit"):
        load_depth_predictor(str(tmp_path / "mismatch.pth"))


def test_packed_checkpoint_is_half_and_predicts_like_the_original(tmp_path: Path):
    model = _save_tiny(tmp_path / "d.pth", TINY_MB)
    packed = pack_checkpoint(tmp_path / "d.pth", tmp_path / "p.pth")
    ckpt = read_checkpoint(packed)
    assert ckpt["optimizer"] is None and {v.dtype for v in ckpt["model"].values() if v.is_floating_point()} == {torch.float16}
    assert packed.stat().st_size < 0.6 * (tmp_path / "d.pth").stat().st_size
    pred = load_depth_predictor(str(packed), backend="torch")
    assert all(p.dtype == torch.float32 for p in pred.model.parameters())
    rgb = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ref = DepthNetPredictor(model, (48, 64), 1).predict(rgb)
    np.testing.assert_allclose(pred.predict(rgb), ref, rtol=2e-2)


def test_shipped_default_weights_load_and_predict(tmp_path: Path):
    """weights/depth_mobilenet_kitti.pth (committed): loads from the repository, float16 on disk,
    float32 in the net, finite positive metric depth at the image size; a damaged copy is one error line."""
    from slam.paths import default_depth_weights

    path = default_depth_weights()
    assert path is not None, "weights/depth_mobilenet_kitti.pth is missing from the checkout"
    assert path.stat().st_size < 10e6
    pred = load_depth_predictor(str(path), backend="torch")
    assert pred.net_cfg.arch == "mobilenet_v2" and pred.input_hw == (128, 416)
    assert all(p.dtype == torch.float32 for p in pred.model.parameters())
    # A road-like image: bright sky above a darker, textured ground. The net is metric for
    # KITTI's camera: the bottom rows (the road just ahead) must be nearer than the middle.
    rng = np.random.default_rng(0)
    rgb = np.full((120, 390, 3), 200, np.uint8)
    rgb[60:] = rng.integers(60, 120, (60, 390, 1), dtype=np.uint8)
    d = pred.predict(rgb)
    assert d.shape == (120, 390) and d.dtype == np.float32 and np.isfinite(d).all() and (d > 0).all()
    assert np.median(d[-10:]) < np.median(d[55:65]) and 1.0 < np.median(d[-10:]) < 20.0
    bad = tmp_path / "cut.pth"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DepthError, match=r"cut\.pth: not a semslam depth checkpoint"):
        load_depth_predictor(str(bad))


@pytest.mark.parametrize("name", ["train_depth_default.yaml", "train_depth_mixed.yaml"])
def test_default_model_configs_never_see_kitti_07(name):
    """The shipped network's recipe (and its ablation) compose, and KITTI 07, the evaluation
    sequence, is in neither their training nor their validation sources."""
    import yaml

    from nets.train_depth import TrainDepthConfig

    cfg = TrainDepthConfig(**yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / name).read_text()))
    sources = cfg.train + cfg.val
    assert sources and cfg.net.arch == "mobilenet_v2" and cfg.time_limit_min <= 30
    assert not [s for s in sources if "07" in (s.sequence or "") or "kitti_odometry_07" in (s.path or "")]


def test_predictor_rejects_non_rgb(tmp_path: Path):
    _save_tiny(tmp_path / "d.pth", TINY_MB)
    with pytest.raises(DepthError, match="uint8 RGB"):
        load_depth_predictor(str(tmp_path / "d.pth")).predict(np.zeros((40, 40), np.uint8))


@pytest.mark.parametrize("net_cfg", [TINY_FCN, TINY_MB], ids=["fcn", "mobilenet"])
def test_onnx_export_matches_torch(tmp_path: Path, net_cfg):
    pytest.importorskip("onnx", reason="onnx is not installed (needed by the ONNX export check)")
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (needed to run the exported depth net)")
    _save_tiny(tmp_path / "d.pth", net_cfg, hw=(64, 96))
    path = export_onnx(tmp_path / "d.pth", tmp_path / "d.onnx")
    onnx_pred = load_depth_predictor(str(path), num_threads=1)
    torch_pred = load_depth_predictor(str(tmp_path / "d.pth"), backend="torch")
    assert onnx_pred.input_hw == (64, 96)
    rgb = np.random.default_rng(1).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    np.testing.assert_allclose(onnx_pred.predict(rgb), torch_pred.predict(rgb), atol=1e-4, rtol=1e-4)


def test_auto_backend_runs_a_cached_onnx_export(tmp_path: Path, monkeypatch, caplog):
    """backend auto: a checkpoint runs on onnxruntime through an export made once and cached under
    its sha256 (a second load reuses the file, a changed checkpoint gets a new one); its depth is
    torch's; without onnxruntime it falls back to torch with a warning, and backend onnxruntime
    then is one error."""
    pytest.importorskip("onnx", reason="onnx is not installed (needed by the ONNX export)")
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed")
    from nets.depth import OnnxDepthPredictor, onnx_cache_dir

    monkeypatch.setenv("SEMSLAM_ONNX_CACHE", str(tmp_path / "cache"))
    assert onnx_cache_dir() == tmp_path / "cache"
    model = _save_tiny(tmp_path / "d.pth", TINY_MB, hw=(64, 96))
    pred = load_depth_predictor(str(tmp_path / "d.pth"))
    assert isinstance(pred, OnnxDepthPredictor) and pred.net_cfg.arch == "mobilenet_v2" and pred.num_threads == 1
    (cached,) = (tmp_path / "cache").glob("d-*-64x96.onnx")
    stamp = cached.stat().st_mtime_ns
    rgb = np.random.default_rng(2).integers(0, 255, (70, 100, 3), dtype=np.uint8)
    np.testing.assert_allclose(pred.predict(rgb), DepthNetPredictor(model, (64, 96), 1).predict(rgb), rtol=1e-4)
    assert pred.cost_summary()["backend"] == "onnxruntime" and pred.cost_summary()["calls"] == 1
    load_depth_predictor(str(tmp_path / "d.pth"))
    assert cached.stat().st_mtime_ns == stamp and len(list((tmp_path / "cache").iterdir())) == 1
    with torch.no_grad():  # retrained: other weights, other sha256
        next(model.parameters()).add_(0.01)
    save_checkpoint(tmp_path / "d.pth", model, TINY_MB, PredictorConfig(input_hw=(64, 96), num_threads=1))
    load_depth_predictor(str(tmp_path / "d.pth"))
    assert len(list((tmp_path / "cache").glob("d-*.onnx"))) == 2
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # "not installed"
    monkeypatch.setenv("SEMSLAM_ONNX_CACHE", str(tmp_path / "cache2"))
    with caplog.at_level("WARNING"):
        assert isinstance(load_depth_predictor(str(tmp_path / "d.pth")), DepthNetPredictor)
    assert "running the depth network on torch" in caplog.text and "onnxruntime" in caplog.text
    with pytest.raises(DepthError, match="cannot run on onnxruntime"):
        load_depth_predictor(str(tmp_path / "d.pth"), backend="onnxruntime")


# ----------------------------------------------------------------------------------------------
# Augmentation, sparse depth, photometric warp, depth warp


@pytest.mark.parametrize("rot", [0, 90, -90, 180])
def test_augmentation_keeps_sparse_and_dense_depth_consistent(rot):
    rng = np.random.default_rng(3)
    h, w = 60, 80
    v, u = np.mgrid[0:h, 0:w]
    depth = (1.0 + 0.05 * u + 0.1 * v).astype(np.float32)  # a distinct value at every pixel
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = u * 3
    rgb[..., 1] = v * 4
    pts = np.stack([u.ravel(), v.ravel(), depth.ravel()], 1).astype(np.float32)[::7]
    aug = AugmentConfig(scales=(1.0,), rotations_deg=(rot,), rotation_prob=1.0, hflip_prob=0.5, color_range=(1, 1), brightness_range=(0, 0))
    for seed in range(4):
        dense = make_item(DepthSample(rgb, np.eye(3), depth_m=depth), (48, 64), aug, np.random.default_rng(seed))
        sparse = make_item(DepthSample(rgb, np.eye(3), points=pts), (48, 64), aug, np.random.default_rng(seed))
        np.testing.assert_array_equal(dense.image, sparse.image)
        m = sparse.depth_m > 0
        assert m.sum() > 20
        # Nearest-neighbour resizing moves a dense value by at most one source pixel.
        np.testing.assert_allclose(sparse.depth_m[m], dense.depth_m[m], atol=0.16)
    # Zooming by 2 halves depth.
    z = make_item(DepthSample(rgb, np.eye(3), depth_m=depth), (48, 64), aug.model_copy(update={"scales": (2.0,), "rotation_prob": 0.0}), rng)
    plain = make_item(DepthSample(rgb, np.eye(3), depth_m=depth), (48, 64), AugmentConfig(enabled=False), rng)
    assert np.median(z.depth_m) < 0.75 * np.median(plain.depth_m)


def test_rasterize_points_keeps_the_nearest():
    d = rasterize_points(np.array([[1.2, 0.9, 5.0], [0.8, 1.1, 3.0], [9, 9, 1.0]], np.float32), (3, 4))
    assert d[1, 1] == 3.0 and (d > 0).sum() == 1


def test_sparse_depth_matches_the_exact_depth(synthetic_frames):
    import cv2

    from nets.sparse_depth import SparseDepthConfig, sparse_depth_sequence
    from slam.datasets import build_dataset

    ds = build_dataset("synthetic", None, n_frames=40, width=320, height=240, trajectory="line")
    idx = [0, 6, 12]
    frames = [ds[i] for i in idx]
    grays = [cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY) for f in frames]
    poses = np.stack([f.T_world_cam for f in frames])
    pts = sparse_depth_sequence(grays, poses, ds.camera.K, SparseDepthConfig(n_features=800, baselines_m=(0.4,), min_parallax_deg=1.0))
    p = pts[1]
    assert len(p) > 30
    gt = frames[1].depth_m[np.round(p[:, 1]).astype(int), np.round(p[:, 0]).astype(int)]
    rel = np.abs(p[:, 2] - gt) / gt
    assert np.median(rel) < 0.03 and np.mean(rel < 0.1) > 0.85


def test_photometric_warp_is_lowest_at_the_true_depth(synthetic_frames):
    ds, frames = synthetic_frames
    f0, f1 = frames[0], frames[1]
    T_src_tgt = torch.from_numpy(np.linalg.inv(f1.T_world_cam) @ f0.T_world_cam).float()[None]
    K = torch.from_numpy(ds.camera.K).float()[None]
    tgt = torch.from_numpy(f0.rgb).permute(2, 0, 1)[None].float() / 255
    src = torch.from_numpy(f1.rgb).permute(2, 0, 1)[None].float() / 255
    depth = torch.from_numpy(f0.depth_m)[None, None]
    errs = {}
    for s in (0.7, 1.0, 1.4):
        warped, valid = warp_image(src, depth * s, K, T_src_tgt)
        errs[s] = float(photometric_error(warped, tgt)[valid].mean())
    assert errs[1.0] < 0.8 * min(errs[0.7], errs[1.4])


def test_warp_depth_identity_and_translation():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    d = np.full((48, 64), 4.0, np.float32)
    np.testing.assert_allclose(warp_depth(d, K, np.eye(4)), d)
    T_kf_cur = np.eye(4)
    T_kf_cur[2, 3] = 1.0  # the current camera is 1 m ahead along the optical axis
    w = warp_depth(d, K, T_kf_cur)
    assert w[24, 32] == pytest.approx(3.0) and (w[w > 0] == pytest.approx(3.0))
    assert (w[20:28, 28:36] > 0).all()  # moving closer magnifies: no pinholes in the middle
