"""The SLAM system: depth source + frontend, with keyframe events for the parts that plug in.

``SlamSystem.process(frame)`` runs one frame through depth and tracking and returns a
``FrameResult``. Keyframe listeners (the pose graph and loop closing, the semantic map) receive
``(keyframe, frame, depth_m)`` after the keyframe's local mapping. In sync mode that is right
after the keyframe is created, on the caller's thread; in concurrent mode
(``SlamConfig.concurrent``, ``slam.concurrency``) local mapping and the listeners run on a keyframe
worker thread while tracking goes on (local BA in a child process with ``track_during_ba``). No I/O
and no viewer here.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from slam.concurrency import BundleAdjustProcess, KeyframeWorker, MapLock

from slam.depth import DepthConfig, DepthPredictor, DepthSource, build_depth_source
from slam.features import Features
from slam.frontend import FrameResult, Frontend, FrontendConfig, Keyframe
from slam.relocalization import RelocalizationConfig
from slam.stereo_sparse import SparseStereo
from slam.types import Camera, Frame

log = logging.getLogger(__name__)

KeyframeListener = Callable[..., None]
Prepare = Callable[[Keyframe, Frame, np.ndarray | None], Any]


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
    concurrent: bool = False
    """Local mapping (local BA included) and the keyframe listeners on worker threads
    (``slam.concurrency``); False (``--sync``) runs everything in order on the caller's thread,
    deterministic. ``semslam run`` defaults to True."""
    queue_keyframes: int = Field(2, ge=1)
    """Concurrent mode: keyframes queued for each worker before its feeder waits (back-pressure)."""
    track_during_ba: bool = False
    """Concurrent mode: a keyframe counts as mapped for ``max_unmapped_keyframes`` once its points are
    made and fused, before its local BA. The tracker goes on while the child process solves; a new
    keyframe waits for that BA and is tracked again on the map it moved, and the keyframe decision's
    reference count of a frame tracked beside the BA is counted again on the refined map (ORB-SLAM's
    tracking runs beside local BA too). KITTI 07 with the shipped net, starts 0-4, alternating with the
    default on one host: +34 % fps (6.5 against 4.8), ATE Sim(3) median 0.161 against 0.164 m
    (``--sync``), but the map runs up to 2.5 % long (Sim(3) scale 0.999-1.025 against 0.996-1.016)
    and ATE SE(3) gets worse (median 0.33 against 0.18 m); monocular: Sim(3) 0.430 against 0.364 m.
    Off by default for metric accuracy; the fast option for learned depth."""
    max_unmapped_keyframes: int = Field(0, ge=0)
    """Concurrent mode: keyframes that may still wait for local mapping when the next frame is
    tracked. 0: the tracker waits for each keyframe's mapping, so it tracks on the map ``--sync``
    tracks on and gives its poses (the 60-frame test sequence: 6.11 mm in every run, also with local
    BA slowed at random and two busy loops beside it), while frame loading, depth, features, the
    semantic map and loop closing run beside it. More lets the tracker run ahead on a map without
    its newest points: on sensor and stereo depth no faster since features moved to the prefetch
    thread (alternating runs, the demo 21.7 / 21.6 / 23.3 fps against 21.8 / 21.3 / 19.1 with 0,
    KITTI 06 10.2 / 9.4 / 8.2 against 9.0 / 10.5 / 9.2), and less accurate (the demo 2.0-3.0 mm
    against 2.4, KITTI 06 ATE SE(3) 0.067-0.088 m against 0.0704; it was the auto value for them,
    2). KITTI 07 with the shipped net, starts 0-4: 1 gives 7.9-9.0 fps against 5.8-6.3, and ATE
    Sim(3) 0.266-0.43 m (median 0.298, seven runs) against 0.245-0.402 (median 0.290) with 0
    (measured with a BA window of 5 keyframes, before learned depth and mono got 25)."""


class SlamSystem:
    """Depth-fed ORB-SLAM-style tracking with pluggable keyframe consumers."""

    def __init__(self, cfg: SlamConfig, camera: Camera, depth_source: DepthSource | None = None,
                 predictor: DepthPredictor | None = None):
        self.cfg, self.camera = cfg, camera
        self.depth_source = depth_source or build_depth_source(cfg.depth, camera, predictor)
        kind = "none" if cfg.depth.source == "mono" else cfg.depth.source
        self.sparse_stereo: SparseStereo | None = None
        """``stereo_matching: sparse``: the keypoint matcher the frontend gets its depths from."""
        keypoint_depth = None
        if cfg.depth.source == "stereo" and cfg.depth.stereo_matching == "sparse":
            self.sparse_stereo = SparseStereo(camera, cfg.frontend.features, cfg.depth.sparse,
                                              cfg.depth.min_depth_m, cfg.depth.max_depth_m, cfg.depth.disparity_offset_px)
            keypoint_depth = self.sparse_stereo.keypoint_depth
        net_sigma = getattr(getattr(self.depth_source, "predictor", None), "ba_depth_sigma_rel", None)
        if kind == "net" and cfg.frontend.mapping.depth_sigma_rel is None and net_sigma is not None:
            # The network's own depth noise for BA (LocalMappingConfig.depth_sigma_rel).
            log.info("local BA: network depth sigma %.2f z (from the network's checkpoint)", net_sigma)
            mapping = cfg.frontend.mapping.model_copy(update={"depth_sigma_rel": float(net_sigma)})
            cfg = cfg.model_copy(update={"frontend": cfg.frontend.model_copy(update={"mapping": mapping})})
            self.cfg = cfg
        self.frontend = Frontend(cfg.frontend, camera, depth_kind=kind, keypoint_depth=keypoint_depth)
        self._listeners: list[tuple[KeyframeListener, Prepare | None]] = []
        self._init_ref_frame: Frame | None = None
        """Monocular: the reference frame of the initialisation, which becomes the first keyframe on success."""
        self.keyframe_depth_only = cfg.depth.source == "net" and cfg.depth.net_keyframes_only
        """The depth source runs on keyframes only (``DepthConfig.net_keyframes_only``)."""
        self.lock = self.frontend.lock
        self.worker: KeyframeWorker | None = None
        """Concurrent mode: the local-mapping thread (ORB-SLAM's LocalMapping)."""
        self.listener_worker: KeyframeWorker | None = None
        """Concurrent mode: the thread of the keyframe listeners (semantic map; pose graph and loop closing)."""
        self._ba_process: BundleAdjustProcess | None = None
        self._mapping_kf: int | None = None
        """Concurrent mode: the keyframe local mapping is working on."""
        self.track_during_ba = False
        """Concurrent mode: the tracker goes on during local BA (``SlamConfig.track_during_ba``)."""
        self.worker_ms: dict[str, float] = {}
        """Concurrent mode: ms spent per keyframe step on the worker threads, summed."""
        self.max_unmapped = 0
        if cfg.concurrent:
            self.lock = self.frontend.lock = MapLock()
            self.frontend.defer_mapping = True
            self.worker = KeyframeWorker("local-mapping", cfg.queue_keyframes)
            self.listener_worker = KeyframeWorker("keyframe-listeners", cfg.queue_keyframes)
            self.frontend.mapping_busy = lambda: self.worker.pending > 0
            self.max_unmapped = cfg.max_unmapped_keyframes
            self.frontend.before_map_access = self._wait_for_mapping
            self.track_during_ba = cfg.track_during_ba
            if self.track_during_ba:
                self.frontend.before_keyframe = self._wait_for_ba
            if cfg.frontend.mapping.ba.enabled:
                self._solve = self.frontend.mapper.solve  # the solver --sync calls
                if self.track_during_ba:
                    # The tracker runs beside the solve only here: BA's many small numpy steps (and
                    # gtsam's solve) hold the GIL, so it goes to a child process.
                    self._ba_process = BundleAdjustProcess()
                    self._solve = self._ba_process.solve
                self.frontend.mapper.solve = self._solve_released

    def add_keyframe_listener(self, fn: KeyframeListener, prepare: Prepare | None = None) -> None:
        """Call ``fn(keyframe, frame, depth_m)`` after each new keyframe (depth_m None in monocular mode).

        ``prepare(keyframe, frame, depth_m)``, when given, is the listener's part that needs no map
        (a detector's forward pass): it runs first, without the map lock, and ``fn`` then gets its
        result as a fourth argument.
        """
        self._listeners.append((fn, prepare))

    @property
    def keyframes(self) -> list[Keyframe]:
        return self.frontend.keyframes

    @property
    def concurrent(self) -> bool:
        return self.worker is not None

    def prepare(self, frame: Frame) -> tuple[np.ndarray | None | bool, float | None, tuple[Features, dict[str, float]]]:
        """The frame's work that reads no map: its depth (False when it is left to keyframes, timed
        in ms, else None) and its features (``Frontend.detect``). A prefetch thread runs it ahead of
        tracking; ``process(frame, depth, detected)`` takes the results."""
        if self.keyframe_depth_only:
            depth, t_depth = False, None
        else:
            t0 = time.perf_counter()
            depth = self.depth_source.depth(frame)
            t_depth = (time.perf_counter() - t0) * 1000.0
        detected = self.frontend.detect(frame.index, frame.rgb, None if depth is False else depth, frame.rgb_right)
        return depth, t_depth, detected

    def process(self, frame: Frame, depth: np.ndarray | None | bool = False,
                detected: tuple[Features, dict[str, float]] | None = None) -> tuple[FrameResult, np.ndarray]:
        """Depth + tracking for one frame. Returns the result and the validated depth_m (H, W) float32
        (None: mono, and sparse stereo, whose keypoint depths come from ``frame.rgb_right`` in the frontend).

        ``depth``: the frame's depth when the caller computed it already (a prefetch thread), else False;
        ``detected``: likewise the frame's ``prepare``.
        """
        t0 = time.perf_counter()
        lazy = depth is False and self.keyframe_depth_only
        if lazy:
            depth = lambda: self.depth_source.depth(frame)  # noqa: E731 (called for keyframes only)
        elif depth is False:
            depth = self.depth_source.depth(frame)
        t_depth = (time.perf_counter() - t0) * 1000.0
        result = self.frontend.track(frame.index, frame.timestamp_s, frame.rgb, depth, frame.rgb_right, detected)
        if lazy:
            depth = self.frontend.lazy_depth  # as the source gave it (scaled below)
            t_depth = result.timings_ms.pop("depth_keyframe", 0.0)
        result.timings_ms = {"depth": t_depth, **result.timings_ms}
        if self.frontend.mono and self.frontend.init_reference_index == frame.index:
            # This frame became the initialisation's reference: on success it is the first keyframe.
            self._init_ref_frame = frame
        if result.init_reference is not None:
            ref_frame, self._init_ref_frame = self._init_ref_frame, None
            self._keyframe(self.frontend.keyframes[result.keyframe_id - 1], ref_frame, None, result)
        if result.keyframe_id is not None:
            kf = self.frontend.keyframes[result.keyframe_id]
            # Listeners see depth in the map's current scale (a Sim(3) correction rescales it).
            self._keyframe(kf, frame, self.frontend.scaled_depth(depth), result)
        return result, depth

    def _keyframe(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None, result: FrameResult) -> None:
        if self.worker is None:
            self._notify(kf, frame, depth_m, result.timings_ms)
            return
        t0 = time.perf_counter()
        self.worker.submit(self._mapping_task, kf, frame, depth_m)
        result.timings_ms["queue_wait"] = (time.perf_counter() - t0) * 1000.0

    def _mapping_task(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None) -> None:
        """The local-mapping thread's job: map ``kf`` (if still pending), then hand it to the listeners' thread."""
        with self.lock:
            fe = self.frontend
            if kf.id in fe.pending_mapping:
                t1 = time.perf_counter()
                self._mapping_kf = kf.id
                fe.map_keyframe(kf.id, frame.rgb)
                if kf.id in fe.pending_mapping:
                    fe.pending_mapping.remove(kf.id)
                _add(self.worker_ms, "mapping", t1)
        self.listener_worker.submit(self._listener_task, kf, frame, depth_m)

    def _listener_task(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None) -> None:
        """The listeners' thread's job: each listener's lock-free part, then the listeners under the map lock."""
        times = self.worker_ms
        prepared = []
        for fn, prep in self._listeners:
            t1 = time.perf_counter()
            prepared.append(None if prep is None else prep(kf, frame, depth_m))
            _add(times, _name(fn) + "_prepare", t1)
        with self.lock:
            self._notify(kf, frame, depth_m, times, prepared)

    def _wait_for_mapping(self) -> None:
        """Before a frame touches the map: at most ``max_unmapped`` keyframes may still wait for local mapping."""
        fe, w = self.frontend, self.worker
        if len(fe.pending_mapping) <= self.max_unmapped:
            return
        t1 = time.perf_counter()
        while len(fe.pending_mapping) > self.max_unmapped and w.pending > 0:
            w.raise_error()
            time.sleep(0.0005)
        w.raise_error()
        _add(self.worker_ms, "tracker_waited_for_mapping", t1)

    def _wait_for_ba(self) -> bool:
        """Before a keyframe is inserted: the previous keyframe's mapping (its BA) finishes first, the
        map lock released. True if it had to wait (the map may have moved)."""
        w = self.worker
        if w.pending == 0:
            return False
        with self.lock.released():
            while w.pending > 0:
                w.raise_error()
                time.sleep(0.0005)
        w.raise_error()
        return True

    def _solve_released(self, *args):
        """Local BA with the map lock released (the listeners go on meanwhile): on the local-mapping
        thread, or with ``track_during_ba`` in the child process while tracking goes on.

        The tracker waits for each keyframe's mapping by default, so nothing needs the GIL from the
        solve but the listeners and the prefetch thread. In the thread, BA skips the process's
        pickling and pipe: alternating runs (a quiet host), KITTI 07 with the shipped network 9.2 10.1
        10.3 10.1 fps against 9.1 9.0 9.8 9.2 for the process (BA wait 4.8-5.4 against 5.9-6.3 s a
        run), KITTI 06 stereo 12.7 14.0 13.1 11.9 against 12.4 12.7 13.0 12.3 (0.47-0.57 against
        0.69-0.77 s), the demo 21.9 23.3 20.2 against 18.8 21.3 19.6; the same ATE in every run."""
        if self.track_during_ba and self._mapping_kf in self.frontend.pending_mapping:
            self.frontend.pending_mapping.remove(self._mapping_kf)
        with self.lock.released():
            t1 = time.perf_counter()
            res = self._solve(*args)
            _add(self.worker_ms, "ba_wait", t1)
        return res

    def _notify(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None, timings: dict[str, float],
                prepared: list | None = None) -> None:
        for i, (fn, prep) in enumerate(self._listeners):
            t1 = time.perf_counter()
            if prep is None:
                fn(kf, frame, depth_m)
            else:
                fn(kf, frame, depth_m, None if prepared is None else prepared[i])
            _add(timings, _name(fn), t1)

    def drain(self) -> None:
        """Concurrent mode: wait until every keyframe so far is mapped and through its listeners."""
        if self.worker is not None:
            self.worker.drain()
            self.listener_worker.drain()

    def close(self) -> None:
        """Stop the workers (after their queued keyframes) and the BA process if any; the system stays readable."""
        if self.worker is not None:
            try:
                self.drain()
            finally:
                self.worker.close()
                self.listener_worker.close()
                if self._ba_process is not None:
                    self._ba_process.close()

    def concurrency_summary(self) -> dict:
        """``metrics.json``'s ``concurrency``: the mode, keyframes through each worker (none dropped), waits."""
        if self.worker is None:
            return {"mode": "sync"}
        m, li = self.worker.stats(), self.listener_worker.stats()
        return {"mode": "concurrent", "submitted": m["submitted"], "done": min(m["done"], li["done"]),
                "dropped": m["dropped"] + li["dropped"], "max_unmapped_keyframes": self.max_unmapped,
                "track_during_ba": self.track_during_ba,
                "keyframes_deferred": self.frontend.n_keyframes_deferred,
                "local_mapping": m, "listeners": li, "map_lock_wait_ms": round(self.lock.wait_ms, 1),
                "worker_ms": {k: round(v, 1) for k, v in self.worker_ms.items()}}


def _name(fn) -> str:
    return getattr(fn, "__qualname__", "listener").split(".")[0].lower()


def _add(d: dict[str, float], key: str, t1: float) -> None:
    d[key] = d.get(key, 0.0) + (time.perf_counter() - t1) * 1000.0
