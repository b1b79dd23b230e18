"""The SLAM system: depth source + frontend, with keyframe events for the parts that plug in.

``SlamSystem.process(frame)`` runs one frame through depth and tracking and returns a
``FrameResult``. Keyframe listeners (the pose graph and loop closing, the semantic map) receive
``(keyframe, frame, depth_m)`` right after a keyframe is created. No I/O and no viewer here.
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict

from slam.depth import DepthConfig, DepthPredictor, DepthSource, build_depth_source
from slam.frontend import FrameResult, Frontend, FrontendConfig, Keyframe
from slam.relocalization import RelocalizationConfig
from slam.types import Camera, Frame

log = logging.getLogger(__name__)

KeyframeListener = Callable[[Keyframe, Frame, np.ndarray], None]


class SlamConfig(BaseModel):
    """Everything the geometric core needs."""

    model_config = ConfigDict(extra="forbid")

    depth: DepthConfig = DepthConfig()
    """Depth source."""
    frontend: FrontendConfig = FrontendConfig()
    """Tracking and keyframes."""
    relocalization: RelocalizationConfig = RelocalizationConfig()
    """Relocalisation against every keyframe (place recognition + PnP RANSAC) of lost frames and of
    the first frame on a loaded map."""


class SlamSystem:
    """Depth-fed ORB-SLAM-style tracking with pluggable keyframe consumers."""

    def __init__(self, cfg: SlamConfig, camera: Camera, depth_source: DepthSource | None = None,
                 predictor: DepthPredictor | None = None):
        self.cfg, self.camera = cfg, camera
        self.depth_source = depth_source or build_depth_source(cfg.depth, camera, predictor)
        kind = "none" if cfg.depth.source == "mono" else cfg.depth.source
        self.frontend = Frontend(cfg.frontend, camera, depth_kind=kind)
        self._listeners: list[KeyframeListener] = []
        self._init_ref_frame: Frame | None = None
        """Monocular: the reference frame of the initialisation, which becomes the first keyframe on success."""

    def add_keyframe_listener(self, fn: KeyframeListener) -> None:
        """Call ``fn(keyframe, frame, depth_m)`` after each new keyframe (depth_m None in monocular mode)."""
        self._listeners.append(fn)

    @property
    def keyframes(self) -> list[Keyframe]:
        return self.frontend.keyframes

    def process(self, frame: Frame) -> tuple[FrameResult, np.ndarray]:
        """Depth + tracking for one frame. Returns the result and the validated depth_m (H, W) float32 (None: mono)."""
        t0 = time.perf_counter()
        depth = self.depth_source.depth(frame)
        t_depth = (time.perf_counter() - t0) * 1000.0
        result = self.frontend.track(frame.index, frame.timestamp_s, frame.rgb, depth)
        result.timings_ms = {"depth": t_depth, **result.timings_ms}
        if self.frontend.mono and self.frontend.init_reference_index == frame.index:
            # This frame became the initialisation's reference: on success it is the first keyframe.
            self._init_ref_frame = frame
        if result.init_reference is not None:
            ref_frame, self._init_ref_frame = self._init_ref_frame, None
            self._notify(self.frontend.keyframes[result.keyframe_id - 1], ref_frame, None, result)
        if result.keyframe_id is not None:
            kf = self.frontend.keyframes[result.keyframe_id]
            # Listeners see depth in the map's current scale (a Sim(3) correction rescales it).
            depth_kf = depth if depth is None or self.frontend.depth_scale == 1.0 else depth * np.float32(self.frontend.depth_scale)
            self._notify(kf, frame, depth_kf, result)
        return result, depth

    def _notify(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None, result: FrameResult) -> None:
        for fn in self._listeners:
            t1 = time.perf_counter()
            fn(kf, frame, depth_m)
            name = getattr(fn, "__qualname__", "listener").split(".")[0].lower()
            result.timings_ms[name] = result.timings_ms.get(name, 0.0) + (time.perf_counter() - t1) * 1000.0
