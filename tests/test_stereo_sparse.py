"""Sparse stereo depth at ORB keypoints: a synthetic shifted pair, the frontend seam, and real KITTI 06 against SGBM."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam.depth import DepthConfig, KeypointStereoDepth, StereoDepth, build_depth_source
from slam.errors import DepthError
from slam.features import FeatureConfig, OrbExtractor, extract_features
from slam.frontend import Frontend, FrontendConfig
from slam.paths import shared_dir
from slam.stereo_sparse import SparseStereo, SparseStereoConfig
from slam.types import Camera, Frame

KITTI_06 = shared_dir() / "data" / "kitti_odometry_06_f0000-0050_stereo"
PRESET = Path(__file__).resolve().parents[1] / "configs" / "kitti_stereo.yaml"


def _camera(w: int = 640, h: int = 480, fx: float = 500.0, baseline_m: float = 0.5) -> Camera:
    K = np.array([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]], np.float64)
    return Camera(K, w, h, baseline_m=baseline_m)


def _textured(h: int = 480, w: int = 640, seed: int = 0) -> np.ndarray:
    """(H, W) uint8 random blobs at several scales: corners everywhere, no repeated pattern."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for cell in (4, 12, 32):
        noise = rng.random((h // cell + 2, w // cell + 2)).astype(np.float32)
        img += cv2.resize(noise, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_CUBIC)[cell:cell + h, cell:cell + w]
    img = (img - img.min()) / (img.max() - img.min()) * 255.0
    return cv2.GaussianBlur(img, (0, 0), 0.8).astype(np.uint8)


def _shifted_pair(disparity_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A left image and the right image of a fronto-parallel plane: right(u) = left(u + disparity)."""
    left = _textured()
    M = np.array([[1, 0, disparity_px], [0, 1, 0]], np.float32)
    right = cv2.warpAffine(left, M, (left.shape[1], left.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_REFLECT)
    return left, right


@pytest.mark.parametrize("disparity_px", [17.4, 32.0])
def test_shifted_plane_recovers_depth(disparity_px):
    cam, fc = _camera(), FeatureConfig(n_features=800)
    left, right = _shifted_pair(disparity_px)
    feats = extract_features(OrbExtractor(fc), left, None, cam)
    ss = SparseStereo(cam, fc, SparseStereoConfig(), 0.1, 40.0)
    depth = ss.keypoint_depth(left, right, feats)
    assert depth.shape == (len(feats),) and depth.dtype == np.float32
    truth = cam.fx * cam.baseline_m / disparity_px
    has = depth > 0
    assert has.mean() > 0.6, f"only {has.mean():.0%} of keypoints got a depth"
    # Refined on the keypoint's pyramid level: a level-7 pixel is 1.2**7 = 3.6 pixels, so the coarse
    # levels spread wider; the median is unbiased and most keypoints are within 2 %.
    rel = np.abs(depth[has] - truth) / truth
    assert abs(np.median(depth[has]) - truth) / truth < 0.005
    assert np.mean(rel < 0.02) > 0.75, f"{np.mean(rel < 0.02):.0%} within 2 %"
    assert set(ss.timings_ms) == {"orb_right", "match", "sad"}


def test_unrelated_right_image_gives_few_depths():
    cam, fc = _camera(), FeatureConfig(n_features=800)
    left, right = _textured(seed=0), _textured(seed=1)
    feats = extract_features(OrbExtractor(fc), left, None, cam)
    depth = SparseStereo(cam, fc, SparseStereoConfig(), 0.1, 40.0).keypoint_depth(left, right, feats)
    assert (depth > 0).mean() < 0.1


def test_depth_range_clips():
    cam, fc = _camera(), FeatureConfig(n_features=800)
    left, right = _shifted_pair(32.0)  # 7.8 m
    feats = extract_features(OrbExtractor(fc), left, None, cam)
    depth = SparseStereo(cam, fc, SparseStereoConfig(), 0.1, 5.0).keypoint_depth(left, right, feats)
    assert (depth > 0).mean() < 0.05


def test_sparse_source_gives_no_map_and_frontend_fills_keypoint_depth():
    cam = _camera()
    cfg = DepthConfig(source="stereo", stereo_matching="sparse")
    src = build_depth_source(cfg, cam)
    assert isinstance(src, KeypointStereoDepth)
    left, right = _shifted_pair(20.0)
    rgb, rgb_r = cv2.cvtColor(left, cv2.COLOR_GRAY2RGB), cv2.cvtColor(right, cv2.COLOR_GRAY2RGB)
    assert src.depth(Frame(0, 0.0, rgb, rgb_right=rgb_r)) is None
    with pytest.raises(DepthError, match="no right image"):
        src.depth(Frame(0, 0.0, rgb))
    fcfg = FrontendConfig()
    ss = SparseStereo(cam, fcfg.features, cfg.sparse, cfg.min_depth_m, cfg.max_depth_m)
    fe = Frontend(fcfg, cam, depth_kind="stereo", keypoint_depth=ss.keypoint_depth)
    res = fe.track(0, 0.0, rgb, None, rgb_r)
    assert res.state == "INIT"
    kf = fe.keyframes[0].features
    has = kf.depth_m > 0
    assert has.mean() > 0.5
    np.testing.assert_allclose(kf.xyz_cam[has, 2], kf.depth_m[has], rtol=1e-6)
    assert np.median(kf.depth_m[has]) == pytest.approx(cam.fx * cam.baseline_m / 20.0, rel=0.02)
    with pytest.raises(DepthError, match="no right image"):
        fe.track(1, 0.1, rgb, None)


def test_kitti_06_agrees_with_sgbm():
    if not KITTI_06.exists():
        pytest.skip(f"{KITTI_06} absent (shared KITTI 06 stereo frames)")
    from slam.datasets import build_dataset

    ds = build_dataset("kitti", KITTI_06, "06")
    cam, fc = ds.camera, FeatureConfig()
    dcfg = DepthConfig(source="stereo")
    ss = SparseStereo(cam, fc, SparseStereoConfig(), dcfg.min_depth_m, dcfg.max_depth_m)
    sgbm = StereoDepth(dcfg, cam)
    extractor = OrbExtractor(fc)
    for i in (0, 25):
        frame = ds[i]
        left = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
        feats = extract_features(extractor, left, None, cam)
        z = ss.keypoint_depth(left, cv2.cvtColor(frame.rgb_right, cv2.COLOR_RGB2GRAY), feats)
        dense = sgbm.depth(frame)
        u, v = np.rint(feats.uv_raw).astype(int).T
        zd = dense[v, u]
        both = (z > 0) & (zd > 0)
        assert (z > 0).mean() > 0.3, f"frame {i}: {(z > 0).mean():.0%} of keypoints have a sparse depth"
        rel = np.abs(z[both] - zd[both]) / zd[both]
        assert np.median(rel) < 0.04, f"frame {i}: median |z_sparse - z_sgbm| / z_sgbm = {np.median(rel):.3f}"
        assert np.mean(rel < 0.1) > 0.8


def test_subpixel_errors_sparse_unbiased_sgbm_locked():
    """``semslam bench stereo``'s synthetic-shift check on a textured image: the sparse matcher's
    parabola refinement is unbiased to a few hundredths of a pixel; SGBM on the preset's half-size
    pair locks to whole (half-size) pixels, so its error runs over several tenths."""
    from app.bench_stereo import subpixel_errors
    from app.config import load_config

    cam = _camera()
    depth_cfg = load_config(PRESET).slam.depth
    fc = FeatureConfig(n_features=800)
    errs = subpixel_errors(_textured(), cam, StereoDepth(depth_cfg, cam), SparseStereo(cam, fc, SparseStereoConfig(), 0.1, 40.0),
                           fc, base_px=20.0, steps=8, border_px=40)
    assert set(errs) == {"sgbm", "sparse"} and errs["sparse"].shape == (8,)
    assert abs(np.mean(errs["sparse"])) < 0.03 and np.max(np.abs(errs["sparse"])) < 0.1, errs["sparse"]
    assert np.max(np.abs(errs["sgbm"])) > 0.2, errs["sgbm"]


@pytest.mark.skipif(not KITTI_06.exists(), reason=f"needs {KITTI_06}")
def test_kitti_06_two_frame_scale_within_two_percent():
    """Two-frame PnP on either matcher's depth gives translations within 2 % of the GT's (median of 8 pairs;
    single pairs scatter by up to 5 %, and over the whole clip the sparse matcher's are 0.4-0.7 % long)."""
    from app.bench_stereo import pair_scales
    from app.config import load_config
    from slam.datasets import build_dataset

    ds = build_dataset("kitti", KITTI_06, "06")
    preset = load_config(PRESET).slam
    fc = preset.frontend.features.model_copy(update={"n_features": 2000})
    res = pair_scales(ds, StereoDepth(preset.depth, ds.camera), SparseStereo(ds.camera, fc, SparseStereoConfig(), 0.5, 40.0),
                      fc, gap=1, split_m=15.0, n_pairs=8)
    for m in ("sgbm", "sparse"):
        r = res[m]["all"]
        assert r.shape == (8,) and np.isfinite(r).all()
        assert abs(np.median(r) - 1.0) < 0.02, (m, r)


@pytest.mark.parametrize("offset_px", [0.0, 0.5])
def test_disparity_offset_enters_both_matchers(offset_px):
    """``DepthConfig.disparity_offset_px``: depth = f b / (d + offset) for SGBM and the sparse matcher alike."""
    cam, fc = _camera(), FeatureConfig(n_features=800)
    d0 = 20.0
    left, right = _shifted_pair(d0)
    truth = cam.fx * cam.baseline_m / (d0 + offset_px)
    dense = StereoDepth(DepthConfig(source="stereo", disparity_offset_px=offset_px), cam).depth(
        Frame(0, 0.0, cv2.cvtColor(left, cv2.COLOR_GRAY2RGB), rgb_right=cv2.cvtColor(right, cv2.COLOR_GRAY2RGB)))
    assert abs(np.median(dense[:, 80:][dense[:, 80:] > 0]) - truth) / truth < 0.01
    feats = extract_features(OrbExtractor(fc), left, None, cam)
    z = SparseStereo(cam, fc, SparseStereoConfig(), 0.1, 40.0, disparity_offset_px=offset_px).keypoint_depth(left, right, feats)
    assert abs(np.median(z[z > 0]) - truth) / truth < 0.005
