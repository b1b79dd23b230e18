"""Depth sources: validation, sensor, stereo (real KITTI pair), and the missing-net error."""

import numpy as np
import pytest

from slam.depth import DepthConfig, SensorDepth, StereoDepth, build_depth_source, validate_depth
from slam.errors import DepthError
from slam.types import Camera, Frame


def test_validate_masks_nan_zero_negative_and_out_of_range():
    d = np.array([[np.nan, 0.0, -1.0], [0.05, 1.0, 100.0], [np.inf, 2.5, 39.0]], np.float32)
    v = validate_depth(d, 0.1, 40.0)
    assert v.dtype == np.float32
    np.testing.assert_array_equal(v, [[0, 0, 0], [0, 1.0, 0], [0, 2.5, 39.0]])


def test_sensor_depth_requires_depth():
    f = Frame(0, 0.0, np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DepthError, match="no sensor depth"):
        SensorDepth(DepthConfig()).depth(f)


def test_net_without_predictor_is_a_clear_error():
    cam = Camera(np.eye(3), 4, 4)
    with pytest.raises(DepthError, match="--depth net needs a trained depth network"):
        build_depth_source(DepthConfig(source="net"), cam)


def test_stereo_needs_baseline():
    with pytest.raises(DepthError, match="baseline"):
        StereoDepth(DepthConfig(source="stereo"), Camera(np.eye(3), 4, 4))


def test_stereo_depth_on_real_kitti_pair(shared_data):
    from slam.datasets import build_dataset

    root = shared_data / "kitti_odometry_06_f0000-0050_stereo"
    if not root.exists():
        pytest.skip(f"{root} absent")
    ds = build_dataset("kitti", root, "06")
    d = StereoDepth(DepthConfig(source="stereo"), ds.camera).depth(ds[0])
    valid = d > 0
    assert valid.mean() > 0.4
    # Road in the bottom rows is a few metres away; the median scene depth is street-scale.
    assert 2.0 < np.median(d[-60:][valid[-60:]]) < 12.0
    assert 5.0 < np.median(d[valid]) < 30.0
