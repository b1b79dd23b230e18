"""Depth sources: where the depth of a keypoint comes from instead of triangulation.

Seed 004 feeds predicted depth to an RGB-D tracker; here every source hands the frontend a dense
``depth_m`` (H, W) float32 map in metres with 0 meaning "no valid depth". ``sensor`` takes the
dataset's depth, ``stereo`` runs OpenCV SGBM on rectified pairs (or, with ``stereo_matching:
sparse``, gives no map and the frontend matches its keypoints in the right image,
``slam.stereo_sparse``), ``net`` wraps a learned ``DepthPredictor`` that ``app`` plugs in (slam
never imports torch).
"""

from __future__ import annotations

import logging
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam.errors import DepthError
from slam.stereo_sparse import SparseStereoConfig
from slam.types import Camera, Frame

log = logging.getLogger(__name__)


@runtime_checkable
class DepthPredictor(Protocol):
    """A learned monocular depth network as the frontend sees it.

    ``predict(rgb)``: rgb (H, W, 3) uint8 -> depth_m (H, W) float32 metres at the input resolution.
    """

    def predict(self, rgb: np.ndarray) -> np.ndarray: ...


class DepthSource(Protocol):
    """Anything that gives a frame a dense depth map."""

    name: str

    def depth(self, frame: Frame) -> np.ndarray | None:
        """depth_m (H, W) float32 metres for ``frame``, 0 where invalid (already validated); None:
        no dense depth (monocular, sparse stereo)."""
        ...


class DepthConfig(BaseModel):
    """Which depth source feeds the tracker and how its values are trusted."""

    model_config = ConfigDict(extra="forbid")

    source: Literal["auto", "sensor", "stereo", "net", "mono"] = "sensor"
    """auto (the default of ``semslam run``): the best the dataset offers (``resolve_depth_source``,
    resolved by the app against the dataset); sensor: the dataset's depth;
    stereo: SGBM on rectified pairs; net: the learned depth network; mono: no depth at all (two-view
    initialisation and triangulation, scale arbitrary)."""
    min_depth_m: float = Field(0.1, gt=0)
    """Depths below this are masked as invalid."""
    max_depth_m: float = Field(40.0, gt=0)
    """Depths above this are masked as invalid (stereo and nets are unreliable far away)."""
    weights: str | None = None
    """Path to the depth network weights (``source: net``); unset: the shipped model (``shipped_weights``)."""
    shipped_weights: bool = True
    """Without ``weights``, ``net`` uses the shipped network ``weights/depth_mobilenet_kitti.pth``
    (trained on KITTI 06, see weights/MODEL_CARD.md); false: ``net`` needs ``weights``."""
    auto_shipped_net: bool = False
    """``auto`` on a dataset with neither depth nor stereo (and no ``weights``) picks the shipped network
    instead of mono. Off by default: the network knows KITTI's camera and roads only (trained on KITTI
    06), and gives other cameras and indoor scenes KITTI-scaled depth. ``configs/kitti_mono.yaml``
    turns it on: there, on KITTI 07 frames 0-159 started at frames 0-4, it gives ATE Sim(3) median
    0.164 m at scale 0.99-1.02, against mono's 0.364 m (weights/MODEL_CARD.md)."""
    net_backend: Literal["auto", "torch", "onnxruntime"] = "auto"
    """``source: net``: what runs the network. auto: onnxruntime when it is installed (the checkpoint
    is exported once, checked against torch and cached in ``~/.cache/semslam/onnx``), else torch;
    the shipped network takes 17.8 ms a frame on onnxruntime against 36.6 ms on torch (one thread,
    ``semslam bench depth --onnx weights/depth_mobilenet_kitti.pth``)."""
    net_keyframes_only: bool = False
    """``source: net``: run the network only on frames that become keyframes (and the first one);
    frames between them track on reprojection against the map, without a depth term (Issue 13:
    the network is the costliest step per frame)."""
    stereo_matching: Literal["dense", "sparse"] = "dense"
    """``source: stereo`` only. dense: an SGBM depth map per frame, looked up at the keypoints;
    sparse: no depth map, each left ORB keypoint is matched to the right image's ORB keypoints with
    SAD sub-pixel refinement (ORB-SLAM2's stereo frontend, ``slam.stereo_sparse``). On KITTI 06
    frames 0-50: 61-71 ms a frame (median, two timings) against SGBM's 183-184 ms; 43 % of the
    keypoints get a depth (SGBM 69 %), median 1.7 % from SGBM's; tracking ATE SE(3) 0.107 m against
    0.087 m (fewer map points). Keyframe listeners then get no dense depth (None, as in monocular
    mode: no ICP loop refinement)."""
    sparse: SparseStereoConfig = SparseStereoConfig()
    """The sparse stereo matcher (``stereo_matching: sparse``)."""
    sgbm_num_disparities: int = Field(128, ge=16, multiple_of=16)
    """SGBM disparity search range in pixels (a multiple of 16)."""
    sgbm_block_size: int = Field(11, ge=3)
    """SGBM matching block size in pixels (odd)."""
    sgbm_downscale: int = Field(1, ge=1, le=4)
    """Run SGBM on images downscaled by this integer factor (faster, coarser)."""
    disparity_offset_px: float = 0.0
    """Stereo (dense and sparse): added to every measured disparity, depth = f b / (d + offset): a
    calibration term of the rectified pair (a yaw of e rad between the rectified cameras shifts
    every disparity by about f e). Leave it at 0 unless the pair's calibration says otherwise. On
    KITTI 06 frames 0-50 (``configs/kitti_stereo.yaml``, ``--sync``) 0.08 px would take ATE SE(3) from
    0.0710 to 0.0394 m (Sim(3) 0.0380 -> 0.0393 m, scale 0.9966 -> 0.9998), but that value is read off
    the clip's ground truth; no estimate without it has found it (``semslam bench stereo``,
    benchmarks/NOTES.md), so no preset sets it."""

    @model_validator(mode="after")
    def _depth_range(self) -> "DepthConfig":
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError(f"min_depth_m ({self.min_depth_m}) must be below max_depth_m ({self.max_depth_m})")
        return self


def validate_depth(depth_m: np.ndarray, min_depth_m: float, max_depth_m: float) -> np.ndarray:
    """Mask NaN, inf, zero, negative and out-of-range depths to 0.

    depth_m: (H, W) any float or int dtype, metres. Returns (H, W) float32 with 0 where invalid.
    """
    d = np.asarray(depth_m, dtype=np.float32)
    if d.ndim != 2:
        raise DepthError(f"depth map has shape {d.shape}; expected (H, W)")
    ok = np.isfinite(d) & (d >= min_depth_m) & (d <= max_depth_m)
    return np.where(ok, d, np.float32(0.0)).astype(np.float32, copy=False)


class SensorDepth:
    """The dataset's own depth (TUM/NYU Kinect, synthetic ground truth)."""

    name = "sensor"

    def __init__(self, cfg: DepthConfig):
        self.cfg = cfg

    def depth(self, frame: Frame) -> np.ndarray:
        if frame.depth_m is None:
            raise DepthError(f"frame {frame.index} has no sensor depth; this dataset needs --depth stereo or --depth net")
        return validate_depth(frame.depth_m, self.cfg.min_depth_m, self.cfg.max_depth_m)


class StereoDepth:
    """Dense depth from a rectified stereo pair with OpenCV's semi-global block matching.

    depth = fx * baseline / disparity; pixels without a confident disparity are 0.
    """

    name = "stereo"

    def __init__(self, cfg: DepthConfig, camera: Camera):
        import cv2

        if not camera.baseline_m:
            raise DepthError("stereo depth needs a stereo camera with a baseline; this dataset has none (use --depth sensor or net)")
        self.cfg, self.camera = cfg, camera
        s = cfg.sgbm_downscale
        nd = max(16, (cfg.sgbm_num_disparities // s) // 16 * 16)
        bs = cfg.sgbm_block_size | 1
        self._sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=nd, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
            disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    def depth(self, frame: Frame) -> np.ndarray:
        import cv2

        if frame.rgb_right is None:
            raise DepthError(f"frame {frame.index} has no right image; stereo depth needs a rectified pair")
        left = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
        right = cv2.cvtColor(frame.rgb_right, cv2.COLOR_RGB2GRAY)
        s = self.cfg.sgbm_downscale
        if s > 1:
            size = (left.shape[1] // s, left.shape[0] // s)
            left, right = cv2.resize(left, size, interpolation=cv2.INTER_AREA), cv2.resize(right, size, interpolation=cv2.INTER_AREA)
        disp = self._sgbm.compute(left, right).astype(np.float32) / 16.0
        if s > 1:
            disp = cv2.resize(disp, (frame.rgb.shape[1], frame.rgb.shape[0]), interpolation=cv2.INTER_NEAREST) * s
        with np.errstate(divide="ignore", invalid="ignore"):
            d = disp + self.cfg.disparity_offset_px
            depth = np.where((disp > 0.5) & (d > 0), self.camera.fx * self.camera.baseline_m / d, 0.0)
        return validate_depth(depth, self.cfg.min_depth_m, self.cfg.max_depth_m)


class KeypointStereoDepth:
    """``stereo`` with ``stereo_matching: sparse``: no dense map (``depth`` returns None); the frontend
    gets keypoint depths from ``slam.stereo_sparse.SparseStereo`` on the frame's right image."""

    name = "stereo"

    def __init__(self, cfg: DepthConfig, camera: Camera):
        if not camera.baseline_m:
            raise DepthError("stereo depth needs a stereo camera with a baseline; this dataset has none (use --depth sensor or net)")
        self.cfg = cfg

    def depth(self, frame: Frame) -> None:
        if frame.rgb_right is None:
            raise DepthError(f"frame {frame.index} has no right image; stereo depth needs a rectified pair")
        return None


class NetDepth:
    """Depth predicted by a learned network (seed 004's FCN) from the frame's RGB image."""

    name = "net"

    def __init__(self, cfg: DepthConfig, predictor: DepthPredictor):
        self.cfg, self.predictor = cfg, predictor

    def depth(self, frame: Frame) -> np.ndarray:
        d = self.predictor.predict(frame.rgb)
        if d.shape != frame.rgb.shape[:2]:
            raise DepthError(f"depth network returned {d.shape}, expected the image size {frame.rgb.shape[:2]}")
        return validate_depth(d, self.cfg.min_depth_m, self.cfg.max_depth_m)


class NoDepth:
    """Monocular: no depth for tracking (``depth`` returns None); points come from triangulation."""

    name = "mono"

    def __init__(self, cfg: DepthConfig):
        self.cfg = cfg

    def depth(self, frame: Frame) -> None:
        return None


def resolve_depth_source(source: str, has_depth: bool, has_stereo: bool, net_weights: str | None,
                         shipped_net: bool = False) -> str:
    """The depth source ``auto`` stands for: given weights make it the network; else the dataset's depth
    sensor, else its stereo pair, else the shipped network when ``shipped_net`` (it is there and
    allowed), else ``mono`` (triangulation only). Other sources are returned as given."""
    if source != "auto":
        return source
    if net_weights:
        return "net"
    if has_depth:
        return "sensor"
    if has_stereo:
        return "stereo"
    if shipped_net:
        return "net"
    return "mono"


def build_depth_source(cfg: DepthConfig, camera: Camera, predictor: DepthPredictor | None = None) -> DepthSource:
    """The depth source ``cfg.source``; ``net`` needs ``predictor`` (built by ``app`` from the weights)."""
    if cfg.source == "auto":
        raise DepthError("depth source 'auto' must be resolved against the dataset first (resolve_depth_source)")
    if cfg.source == "mono":
        return NoDepth(cfg)
    if cfg.source == "sensor":
        return SensorDepth(cfg)
    if cfg.source == "stereo":
        return KeypointStereoDepth(cfg, camera) if cfg.stereo_matching == "sparse" else StereoDepth(cfg, camera)
    if predictor is None:
        raise DepthError(
            "--depth net needs a trained depth network: none is available yet (no weights given or the "
            "depth-network module is not installed); use --depth sensor or --depth stereo, or pass --depth-weights PATH"
        )
    return NetDepth(cfg, predictor)
