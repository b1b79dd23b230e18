"""The tracking frontend: ORB features with depth, a local map, 3D-2D tracking, keyframes.

With depth (sensor, stereo or the network: the RGB-D mode of ORB-SLAM2, as seed 004 feeds it
predicted depth) every keypoint with a valid depth is a 3D point at once, so a map starts on the
first frame and pure rotation is harmless. Without depth (``depth_kind="none"``, monocular) the
map starts from two views (``slam.initializer``: ORB-SLAM's H/F initialisation) and grows only by
triangulation between keyframes (``slam.local_mapping``); frames before it are ``WAIT``. Per frame: predict the pose with a constant-velocity model, match the frame's keypoints
to local map points by projection, estimate the pose with PnP + RANSAC, refine it on reprojection
error, match again with the refined pose, refine once more, then decide on a keyframe. Keyframes
add map points from unmatched keypoints and fuse the depth of matched ones.

The frontend has no I/O. Its seams: ``track(...) -> FrameResult`` per frame, ``keyframes`` and
``map`` for the back end and the semantic map, and ``apply_correction(...)`` for pose-graph updates.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from slam.concurrency import MapLock
from slam.errors import DepthError
from slam.features import (FeatureConfig, Features, KeypointTrees, OrbExtractor, backproject, depth_at_keypoints, extract_features, hamming,
                           select_matches)
from slam.initializer import InitializerConfig, TwoViewInitializer
from slam.geometry import T_to_rvec_tvec, inv_se3, project, rotation_angle_deg, rvec_tvec_to_T, transform
from slam.local_mapping import KIND_DEFAULTS, DepthKind, LocalMapper, LocalMappingConfig, depth_range_m
from slam.map import Keyframe, MapPoints
from slam.pose_optimizer import refine_pose
from slam.types import Camera

__all__ = ["Frontend", "FrontendConfig", "FrameResult", "Keyframe", "MapPoints"]

log = logging.getLogger(__name__)


KeypointDepth = Callable[[np.ndarray, np.ndarray, Features], np.ndarray]
"""(left_gray (H, W) uint8, right_gray (H, W) uint8, left Features) -> depth_m (N,) float32 metres, 0 = none."""


class FrontendConfig(BaseModel):
    """Tracking, keyframe and map-point settings."""

    model_config = ConfigDict(extra="forbid")

    features: FeatureConfig = FeatureConfig()
    """ORB extraction."""
    match_radius_px: float = Field(15.0, gt=0)
    """Search radius around a map point's predicted projection (first pass, constant velocity)."""
    refine_radius_px: float = Field(4.0, gt=0)
    """Search radius of the second matching pass, after the first pose estimate."""
    max_hamming: int = Field(64, ge=1, le=256)
    """Largest accepted ORB descriptor distance."""
    ratio: float = Field(0.9, gt=0, le=1)
    """Best/second-best descriptor distance ratio among the candidates of a map point."""
    pnp_reproj_px: float = Field(3.0, gt=0)
    """RANSAC inlier threshold on reprojection error."""
    pnp_iterations: int = Field(100, ge=10)
    """RANSAC iterations."""
    min_inliers: int = Field(25, ge=6)
    """Fewer inliers than this means tracking failed for the frame."""
    reloc_min_inliers: int = Field(50, ge=6)
    """A relocalisation after a tracking failure (against the local map or any keyframe) needs this
    many inliers (ORB-SLAM's Relocalization: 50). With 42, KITTI 07 mono from frame 3 relocalised
    frame 31 behind frame 30, and the keyframe made there shrank the map's scale five-fold (ATE
    Sim(3) 2.78 m)."""
    local_keyframes: int = Field(15, ge=1)
    """The local map of tracking: points of the newest keyframe and its covisible keyframes, this many in all."""
    kf_max_frames: int = Field(10, ge=1)
    """Insert a keyframe at least every this-many frames."""
    kf_min_tracked_ratio: float = Field(0.75, gt=0, le=1)
    """Insert a keyframe when the tracked points fall below this fraction of the reference keyframe's."""
    kf_min_translation_m: float = Field(0.5, gt=0)
    """Insert a keyframe after this much translation from the last one."""
    kf_max_rotation_deg: float = Field(10.0, gt=0)
    """Insert a keyframe after this much rotation from the last one."""
    min_init_points: int = Field(50, ge=6)
    """Points with valid depth needed to start a map."""
    max_new_points_per_kf: int = Field(1000, ge=0)
    """Cap on map points created by one keyframe."""
    depth_sigma_per_m2: float = Field(0.01, gt=0)
    """Depth noise model for fusing repeated measurements: sigma = this * z^2 (metres)."""
    virtual_baseline_m: float = Field(0.08, ge=0)
    """Baseline of the virtual right camera that turns keypoint depth into a pose residual when the
    camera is not stereo (ORB-SLAM2 RGB-D uses the same device); 0 uses reprojection only."""
    depth_residual_max_baselines: float | None = Field(None, ge=0)
    """Keypoint depth enters pose refinement only closer than this many baselines. None: 40 for a depth
    sensor (ORB-SLAM2's RGB-D ThDepth: 40 times its 0.08 m virtual baseline, 3.2 m), 10 for stereo and
    network depth (10 measured best on KITTI 06 stereo, where far SGBM depth is noisy). On the
    synthetic loop with noisy sensor depth (0.004 z^2, ``semslam bench mapping``) 40 instead of 10
    took ATE SE(3) with local BA from 8.1 to 7.2 mm (without BA 12.3 -> 14.6 mm)."""
    max_lost_frames: int = Field(5, ge=1)
    """After this many consecutive lost frames the frontend starts a new map at the predicted pose."""
    mapping: LocalMappingConfig = LocalMappingConfig()
    """Local mapping on each keyframe: triangulation, fusion, culling, local bundle adjustment."""
    initializer: InitializerConfig = InitializerConfig()
    """Two-view initialisation of a map without depth (monocular)."""


@dataclass
class FrameResult:
    """What the frontend made of one frame (handed to the run loop and the viewer).

    T_world_cam: (4, 4) float64 estimated pose. state: "INIT" (map started on this frame), "OK",
    "RELOCALIZED", "LOST" (pose is a prediction). keypoints_uv: (N, 2) float64 pixels;
    tracked: (N,) bool keypoints matched to map points as inliers. timings_ms: per step.
    """

    index: int
    timestamp_s: float
    T_world_cam: np.ndarray
    state: str
    n_matches: int
    n_inliers: int
    keypoints_uv: np.ndarray
    tracked: np.ndarray
    keyframe_id: int | None = None
    new_map: bool = False
    init_reference: int | None = None
    """Monocular initialisation on this frame: the frame index of the reference frame, which became
    the keyframe ``keyframe_id - 1`` now (its listeners have not seen it yet)."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    T_world_ref: np.ndarray | None = None
    """The newest keyframe's pose when this frame was tracked (``Frontend.follow_reference``)."""

    @property
    def is_keyframe(self) -> bool:
        return self.keyframe_id is not None


@dataclass
class _Matches:
    """Keypoint index -> map point id pairs with their descriptor distances."""

    kp: np.ndarray
    pt: np.ndarray

    def __len__(self) -> int:
        return len(self.kp)


class Frontend:
    """Depth-fed ORB tracking against a local map (see the module docstring)."""

    def __init__(self, cfg: FrontendConfig, camera: Camera, depth_kind: DepthKind = "sensor",
                 keypoint_depth: KeypointDepth | None = None):
        self.cfg, self.camera = cfg, camera
        self.keypoint_depth = keypoint_depth
        """Sparse stereo (``slam.stereo_sparse.SparseStereo.keypoint_depth``): the keypoints' depth
        comes from the right image given to ``track`` instead of a dense depth map."""
        self.K = camera.K.astype(np.float64)
        self.extractor = OrbExtractor(cfg.features)
        # fx * baseline for the depth residual of pose refinement: the real stereo baseline, else a virtual one.
        b = camera.baseline_m or cfg.virtual_baseline_m
        self._bf = camera.fx * b
        n_b = cfg.depth_residual_max_baselines
        n_b = n_b if n_b is not None else KIND_DEFAULTS[depth_kind].pose_depth_baselines
        self._close_depth_m = depth_range_m(cfg.mapping, depth_kind, n_b, b)
        self.map = MapPoints()
        self.keyframes: list[Keyframe] = []
        self.mapper = LocalMapper(cfg.mapping, camera, self.map, self.keyframes, cfg.features.scale_factor,
                                  depth_kind, cfg.depth_sigma_per_m2, cfg.virtual_baseline_m)
        self._kp_tree = KeypointTrees(1)
        """The current frame's keypoint tree (projection matching searches it twice a frame)."""
        self.pose_listeners: list[Callable[[dict[int, np.ndarray]], None]] = []
        """Called with {keyframe id: new T_world_cam} when local mapping moves keyframes (the back end follows)."""
        self._T_last: np.ndarray | None = None
        self._velocity = np.eye(4)
        self._velocity_known = False
        self._lost_count = 0
        self._ref_tracked: int | None = None
        self._ref_recount: tuple[Features, np.ndarray, np.ndarray] | None = None
        """``track_during_ba``: the reference frame's features, pose and its keyframe's pose, to count again after the BA."""
        self._frames_since_kf = 0
        self.depth_scale = 1.0
        """Factor on every incoming depth map: a Sim(3) back end sets it when it rescales the map."""
        self.relocalizer = None
        """``slam.relocalization.Relocalizer`` (set by the run loop): lost frames and the first frame
        on a loaded map are relocalised against every keyframe, not only the local map."""
        self.localize_only = False
        """Localisation mode: track against the map, never add keyframes, points or new maps."""
        self.ref_kf_id: int | None = None
        """The keyframe whose covisibility window is the local map (the newest keyframe, or the one
        relocalised into; in localisation mode the keyframe sharing most of the frame's points)."""
        self.relocalized_into: int | None = None
        """Set by a global relocalisation to the keyframe it found; the back end ties the next keyframe to it."""
        self.map_id = 0
        """The active map of the atlas: new keyframes join it; a new map after tracking loss gets a new id."""
        self.mono = depth_kind == "none"
        self.initializer = TwoViewInitializer(cfg.initializer, self.K, cfg.features.scale_factor)
        self._init_ref: tuple[int, float, np.ndarray, Features] | None = None
        self._init_origin = np.eye(4)
        self._initializing = self.mono
        """Monocular: no map to track against yet (at the start, and after a loss), so try two-view initialisation."""
        self.init_frame: int | None = None
        """Monocular: the frame index on which the (first) map was initialised."""
        self.lock = MapLock(enabled=False)
        """The map lock (``slam.concurrency``): held from matching to keyframe insertion; the
        concurrent system shares one with its keyframe worker."""
        self.defer_mapping = False
        """Concurrent mode: a new keyframe's local mapping is left to the keyframe worker
        (``map_keyframe``); its id is queued in ``pending_mapping``."""
        self.pending_mapping: list[int] = []
        self.mapping_busy: Callable[[], bool] | None = None
        """Concurrent mode: True while the keyframe worker has keyframes to do. Like ORB-SLAM's
        ``NeedNewKeyFrame``, a busy local mapping gets a new keyframe only when tracking weakens."""
        self.n_keyframes_deferred = 0
        self._depth_fn: Callable[[], np.ndarray] | None = None
        self.lazy_depth: np.ndarray | None = None
        """The depth map the frame's depth function gave (None: not called; the frame needed none)."""
        self.before_map_access: Callable[[], None] | None = None
        """Concurrent mode: called after feature extraction, before the map is read (waits for local mapping)."""
        self.before_keyframe: Callable[[], bool] | None = None
        """Concurrent mode: called with the map lock held before a keyframe is inserted (waits, the lock
        released, for the local BA still running on the previous keyframe; ``slam.track_during_ba``)."""
        self._reloc_prev: dict[int, int] = {}

    # ----------------------------------------------------------------- per frame
    def track(self, index: int, timestamp_s: float, rgb: np.ndarray,
              depth_m: np.ndarray | Callable[[], np.ndarray] | None, rgb_right: np.ndarray | None = None,
              detected: tuple[Features, dict[str, float]] | None = None) -> FrameResult:
        """Track one frame.

        rgb: (H, W, 3) uint8. depth_m: (H, W) float32 metres (0 = invalid), validated by the depth
        source, or None; or a function giving it, called only if the frame starts a map or becomes a
        keyframe (the other frames track without a depth term; ``lazy_depth`` keeps what it gave).
        rgb_right: (H, W, 3) uint8 rectified right image, needed (and only used) with ``keypoint_depth``.
        detected: what ``detect`` gave for this frame when a prefetch thread ran it ahead, else None.
        """
        self._depth_fn, self.lazy_depth = (depth_m, None) if callable(depth_m) else (None, None)
        if self._depth_fn is not None:
            depth_m = None
        if detected is None:
            detected = self.detect(index, rgb, depth_m, rgb_right)
        feats, timings = detected[0], dict(detected[1])
        if self.depth_scale != 1.0:
            feats.depth_m = self.scaled_depth(feats.depth_m)
            feats.xyz_cam = backproject(feats.uv, feats.depth_m, self.K)
        if self.before_map_access is not None:
            t0 = time.perf_counter()
            self.before_map_access()
            timings["wait_mapping"] = _ms(t0)
        with self.lock:
            result = self._track(index, timestamp_s, rgb, feats, timings)
            if self.keyframes:
                result.T_world_ref = self.keyframes[-1].T_world_cam.copy()
            return result

    def detect(self, index: int, rgb: np.ndarray, depth_m: np.ndarray | None,
               rgb_right: np.ndarray | None = None) -> tuple[Features, dict[str, float]]:
        """The frame's ORB features with the depth source's keypoint depths, and their timings (ms).

        Reads nothing of the map, so a prefetch thread may run it ahead of tracking; the depths are
        the source's own, and ``track`` puts them in the map's current scale (``depth_scale``).
        depth_m: as ``track``'s, None for none or a lazy one; rgb_right: the sparse stereo pair's right image.
        """
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        if self.keypoint_depth is None:
            feats = extract_features(self.extractor, rgb, depth_m, self.camera)
            timings["features"] = _ms(t0)
            return feats, timings
        if rgb_right is None:
            raise DepthError(f"frame {index} has no right image; sparse stereo depth needs a rectified pair")
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        feats = extract_features(self.extractor, gray, None, self.camera)
        timings["features"] = _ms(t0)
        t0 = time.perf_counter()
        feats.depth_m = self.keypoint_depth(gray, cv2.cvtColor(rgb_right, cv2.COLOR_RGB2GRAY), feats)
        feats.xyz_cam = backproject(feats.uv, feats.depth_m, self.K)
        timings["stereo"] = _ms(t0)
        return feats, timings

    def follow_reference(self, result: FrameResult) -> None:
        """With the map lock held again after ``track``: a frame tracked against a keyframe that
        local BA (or a correction) moved since ``track`` let the lock go follows it, as the tracker's
        own last pose did (``map_keyframe``); its pose then goes to the results in the map's frame."""
        ref, result.T_world_ref = result.T_world_ref, None
        if ref is None or result.keyframe_id is not None or not self.keyframes:
            return
        T_now = self.keyframes[-1].T_world_cam
        if not np.array_equal(T_now, ref):
            result.T_world_cam = T_now @ inv_se3(ref) @ result.T_world_cam

    def _track(self, index: int, timestamp_s: float, rgb: np.ndarray, feats: Features, timings: dict) -> FrameResult:
        if self._initializing:
            return self._mono_init(index, timestamp_s, rgb, feats, timings)
        if not self.keyframes:
            return self._start_map(index, timestamp_s, rgb, feats, np.eye(4), timings, new_map=False)

        T_pred = None if self._T_last is None else self._T_last @ self._velocity
        if T_pred is not None and self._lost_count >= self.cfg.max_lost_frames and not self.localize_only:
            # The active map is lost (ORB-SLAM3's Atlas): it is kept, and a new map starts on the
            # first frame that can carry one; place recognition merges the two later.
            return self._lost(index, timestamp_s, rgb, feats, T_pred, timings)
        if T_pred is None:
            result = None  # a loaded map: no pose yet, relocalise below
        elif self._velocity_known:
            result = self._track_local_map(feats, T_pred, timings)
        else:
            # No motion model yet (just after a map start or a relocalisation): get a first pose from
            # descriptor matching without a prior, as ORB-SLAM2's TrackReferenceKeyFrame does.
            t0 = time.perf_counter()
            first = self._relocalize(feats)
            timings["matching"] = _ms(t0)
            result = None if first is None else self._track_local_map(feats, first[0], timings, skip_first_pass=True)
        state = "OK"
        if result is None:
            t0 = time.perf_counter()
            result = None if T_pred is None else self._relocalize(feats, self.cfg.reloc_min_inliers)
            if result is None and self.relocalizer is not None:
                result = self._relocalize_global(rgb, feats, timings)
            timings["relocalize"] = _ms(t0)
            state = "RELOCALIZED"
            if result is not None:
                log.info("frame %d: relocalised with %d inliers", index, len(result[1]))
        if result is None:
            if T_pred is None:
                # Not (yet) relocalised into a loaded map: after max_lost_frames a new map of the atlas starts.
                self._lost_count += 1
                if self._lost_count >= self.cfg.max_lost_frames and not self.localize_only:
                    res = self._start_map(index, timestamp_s, rgb, feats, np.eye(4), timings, new_map=True)
                    if res.state == "INIT":
                        return res
                ref = self.keyframes[self.ref_kf_id if self.ref_kf_id is not None else -1]
                return FrameResult(index, timestamp_s, ref.T_world_cam.copy(), "LOST", 0, 0, feats.uv,
                                   np.zeros(len(feats), bool), timings_ms=timings)
            return self._lost(index, timestamp_s, rgb, feats, T_pred, timings)

        T_world_cam, matches, n_matches = result
        self._lost_count = 0
        self._velocity = np.eye(4) if self._T_last is None else inv_se3(self._T_last) @ T_world_cam
        self._velocity_known = state == "OK"
        self._T_last = T_world_cam
        tracked = np.zeros(len(feats), bool)
        tracked[matches.kp] = True
        frame = FrameResult(index, timestamp_s, T_world_cam, state, n_matches, len(matches), feats.uv, tracked, timings_ms=timings)

        t0 = time.perf_counter()
        self._frames_since_kf += 1
        if self._ref_recount is not None and not self.mapping_busy():
            self._recount_reference(timings)
        if self._ref_tracked is None:
            # Reference for the keyframe decision: what the first frame after a keyframe tracks.
            self._ref_tracked = len(matches)
            if self.before_keyframe is not None and self.mapping_busy():
                # Tracked beside the keyframe's BA (``slam.track_during_ba``): counted again on the
                # refined map once the BA lands, as a sequential run would have counted it.
                self._ref_recount = (feats, T_world_cam, self.keyframes[-1].T_world_cam.copy())
        if self.localize_only:
            self._follow_reference(matches.pt)
        elif self._need_keyframe(T_world_cam, len(matches)):
            if self.before_keyframe is not None:
                t1 = time.perf_counter()
                waited = self.before_keyframe()
                timings["wait_ba"] = _ms(t1)
                if waited:
                    # The BA that just landed moved the map: the keyframe is tracked again on it, from
                    # the pose that followed the newest keyframe (map_keyframe), before points are made.
                    res = self._track_again(feats, self._T_last, timings)
                    if res is not None:
                        self._T_last, matches, frame.n_matches = res
                        frame.n_inliers = len(matches)
                        frame.tracked = np.zeros(len(feats), bool)
                        frame.tracked[matches.kp] = True
                    T_world_cam = frame.T_world_cam = self._T_last
            self._lazy_depth(feats, timings)
            frame.keyframe_id = self._insert_keyframe(index, timestamp_s, rgb, feats, T_world_cam, matches)
        timings["mapping"] = _ms(t0)
        return frame

    # ----------------------------------------------------------------- tracking
    def _track_local_map(self, feats: Features, T_pred: np.ndarray, timings: dict,
                         skip_first_pass: bool = False, min_inliers: int | None = None) -> tuple[np.ndarray, _Matches, int] | None:
        """Projection matching + PnP RANSAC + refinement; None with fewer than ``min_inliers``
        (default: the config's) inliers at the end.

        ``skip_first_pass``: ``T_pred`` is already a measured pose; go straight to the tight second pass.
        """
        cfg = self.cfg
        local = self._local_point_ids()
        if skip_first_pass:
            T_cw = inv_se3(T_pred)
            timings.setdefault("matching", 0.0)
            timings.setdefault("refine", 0.0)
            return self._second_pass(feats, local, T_cw, timings, min_inliers)
        t0 = time.perf_counter()
        matches, visible = self._match_by_projection(feats, local, T_pred, cfg.match_radius_px)
        timings["matching"] = _ms(t0)
        if len(matches) < cfg.min_inliers:
            return None

        t0 = time.perf_counter()
        T_cw = inv_se3(T_pred)
        rvec, tvec = T_to_rvec_tvec(T_cw)
        obj = self.map.xyz[matches.pt]
        img = feats.uv[matches.kp]
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, self.K, None, rvec, tvec, useExtrinsicGuess=True, iterationsCount=cfg.pnp_iterations,
            reprojectionError=cfg.pnp_reproj_px, confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE,
        )
        timings["pnp"] = _ms(t0)
        if not ok or inl is None or len(inl) < cfg.min_inliers:
            return None
        inl = inl.reshape(-1)

        t0 = time.perf_counter()
        T_cw, _ = self._refine_robust(rvec_tvec_to_T(rvec, tvec), matches.pt[inl], feats, matches.kp[inl])
        timings["refine"] = _ms(t0)

        return self._second_pass(feats, local, T_cw, timings, min_inliers)

    def _track_again(self, feats: Features, T_world_cam: np.ndarray, timings: dict) -> tuple[np.ndarray, _Matches, int] | None:
        """``track_during_ba``: a frame tracked before a BA moved the map, matched and refined again
        on the moved map from ``T_world_cam`` (the tight second pass; not counted twice in the
        points' statistics)."""
        timings.setdefault("matching", 0.0)
        timings.setdefault("refine", 0.0)
        return self._second_pass(feats, self._local_point_ids(), inv_se3(T_world_cam), timings, count=False)

    def _recount_reference(self, timings: dict) -> None:
        """The keyframe decision's reference count (``_ref_tracked``) of a frame tracked beside a BA,
        again on the map the BA left, its pose following the keyframe's."""
        feats, T, T_ref = self._ref_recount
        self._ref_recount = None
        if self.keyframes and self._ref_tracked is not None:
            res = self._track_again(feats, self.keyframes[-1].T_world_cam @ inv_se3(T_ref) @ T, timings)
            if res is not None:
                self._ref_tracked = len(res[1])

    def _second_pass(self, feats: Features, local: np.ndarray, T_cw: np.ndarray, timings: dict,
                     min_inliers: int | None = None, count: bool = True) -> tuple[np.ndarray, _Matches, int] | None:
        """More matches with a tight radius around the projections under ``T_cw``, then refinement
        (``count``: the frame's matches count in the points' visible / found statistics)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        matches, visible = self._match_by_projection(feats, local, inv_se3(T_cw), cfg.refine_radius_px)
        timings["matching"] += _ms(t0)
        t0 = time.perf_counter()
        T_cw, keep = self._refine_robust(T_cw, matches.pt, feats, matches.kp)
        timings["refine"] += _ms(t0)
        n_matches = len(matches)
        matches = _Matches(matches.kp[keep], matches.pt[keep])
        if len(matches) < (min_inliers or cfg.min_inliers):
            return None
        if count:
            self.map.n_visible[visible] += 1
            self.map.n_found[matches.pt] += 1
        return inv_se3(T_cw), matches, n_matches

    def _refine_robust(self, T_cw: np.ndarray, pt: np.ndarray, feats: Features, kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motion-only refinement (``slam.pose_optimizer``) of T_cam_world on matches (pt, kp)."""
        sigma = self.cfg.features.scale_factor ** feats.octave[kp]
        # Like ORB-SLAM2, keypoint depth is trusted only for close points.
        d = feats.depth_m[kp]
        d = np.where(d < self._close_depth_m, d, 0.0)
        return refine_pose(T_cw, self.map.xyz[pt], feats.uv[kp], d, self.K, self._bf, sigma)

    def _local_point_ids(self) -> np.ndarray:
        """Alive points of the reference keyframe's covisibility window (ORB-SLAM's local map)."""
        ref = self.keyframes[-1].id if self.ref_kf_id is None else self.ref_kf_id
        if self.pending_mapping and ref in self.pending_mapping:
            # Keyframes the worker has not mapped yet are not in the covisibility graph: the window of
            # the newest mapped one, plus the unmapped keyframes themselves.
            mapped = [k for k in range(ref, -1, -1) if k not in self.pending_mapping and k in self.mapper.covis]
            window = self.mapper.covis.local_window(mapped[0], self.cfg.local_keyframes, 1) if mapped else []
            window = window + list(self.pending_mapping)
        else:
            window = self.mapper.covis.local_window(ref, self.cfg.local_keyframes, 1)
        return self.map.live_ids(self.keyframes[j].point_ids for j in window)

    def _match_by_projection(self, feats: Features, point_ids: np.ndarray, T_world_cam: np.ndarray, radius_px: float) -> tuple[_Matches, np.ndarray]:
        """Match map points to keypoints near their projections under ``T_world_cam``.

        Each map point takes the nearest-in-descriptor keypoint within ``radius_px`` (ratio test
        among its candidates); each keypoint keeps its best map point. Returns the matches and the
        ids of the points predicted to be visible.
        """
        cfg, cam = self.cfg, self.camera
        empty = _Matches(np.zeros(0, np.int64), np.zeros(0, np.int64))
        if len(point_ids) == 0 or len(feats) == 0:
            return empty, point_ids[:0]
        uv, z = project(self.K, inv_se3(T_world_cam), self.map.xyz[point_ids])
        inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        point_ids, uv = point_ids[inside], uv[inside]
        if len(point_ids) == 0:
            return empty, point_ids
        pairs = cKDTree(uv).sparse_distance_matrix(self._kp_tree.get(0, feats), radius_px, output_type="ndarray")
        if len(pairs) == 0:
            return empty, point_ids
        pi, ki = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        dist = hamming(self.map.desc[point_ids[pi]], feats.desc[ki])
        pi, ki = select_matches(pi, ki, dist, cfg.max_hamming, cfg.ratio)
        return _Matches(ki, point_ids[pi]), point_ids

    def _relocalize(self, feats: Features, min_inliers: int | None = None) -> tuple[np.ndarray, _Matches, int] | None:
        """Match descriptors against the points of recent keyframes without a pose prior, then PnP RANSAC;
        None with fewer than ``min_inliers`` (default ``min_inliers`` of the config) inliers."""
        cfg = self.cfg
        need = min_inliers or cfg.min_inliers
        ids = self._local_point_ids()
        if len(ids) < cfg.min_inliers or len(feats) < cfg.min_inliers:
            return None
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        knn = bf.knnMatch(feats.desc, self.map.desc[ids], k=2)
        kp, pt = [], []
        for m in knn:
            if len(m) == 2 and m[0].distance <= cfg.max_hamming and m[0].distance < 0.8 * m[1].distance:
                kp.append(m[0].queryIdx)
                pt.append(ids[m[0].trainIdx])
        if len(kp) < cfg.min_inliers:
            return None
        kp, pt = np.array(kp), np.array(pt)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            self.map.xyz[pt], feats.uv[kp], self.K, None, iterationsCount=300,
            reprojectionError=cfg.pnp_reproj_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl is None or len(inl) < cfg.min_inliers:
            return None
        inl = inl.reshape(-1)
        T_cw, keep = self._refine_robust(rvec_tvec_to_T(rvec, tvec), pt[inl], feats, kp[inl])
        if keep.sum() < need:
            return None
        return inv_se3(T_cw), _Matches(kp[inl][keep], pt[inl][keep]), len(kp)

    def _relocalize_global(self, rgb: np.ndarray, feats: Features, timings: dict) -> tuple[np.ndarray, _Matches, int] | None:
        """Relocalise against every keyframe (``slam.relocalization``): each hypothesis is confirmed by
        tracking its keyframe's covisibility window from it; the first that tracks wins."""
        ref = self.ref_kf_id
        for kf_id, T in self.relocalizer.hypotheses(rgb, feats):
            self.ref_kf_id = kf_id
            res = self._track_local_map(feats, T, timings, min_inliers=self.cfg.reloc_min_inliers)
            if res is not None:
                self.relocalized_into = kf_id
                self.map_id = self.keyframes[kf_id].map_id
                return res
        self.ref_kf_id = ref
        return None

    def _follow_reference(self, pt: np.ndarray) -> None:
        """Localisation mode: the reference keyframe becomes the one observing most tracked points
        (ORB-SLAM's ``UpdateLocalKeyFrames``), so the local map follows the camera through the map."""
        counts: dict[int, int] = {}
        for p in pt.tolist():
            for k in self.map.obs[p]:
                counts[k] = counts.get(k, 0) + 1
        if counts:
            self.ref_kf_id = max(counts, key=counts.get)

    def _lost(self, index, timestamp_s, rgb, feats, T_pred, timings) -> FrameResult:
        """Tracking failed: keep the predicted pose; after too many lost frames start a new map."""
        self._lost_count += 1
        log.warning("frame %d: tracking lost (%d in a row)", index, self._lost_count)
        if self._lost_count >= self.cfg.max_lost_frames and not self.localize_only:
            res = self._start_map(index, timestamp_s, rgb, feats, T_pred, timings, new_map=True)
            if res.state == "INIT":
                return res
        self._T_last = T_pred
        return FrameResult(index, timestamp_s, T_pred, "LOST", 0, 0, feats.uv, np.zeros(len(feats), bool), timings_ms=timings)

    def scaled_depth(self, depth_m: np.ndarray | None) -> np.ndarray | None:
        """Depth from the source in the map's current scale (``depth_scale``: a Sim(3) loop correction
        rescales the map, and all later depth with it)."""
        if depth_m is None or self.depth_scale == 1.0:
            return depth_m
        return depth_m * np.float32(self.depth_scale)

    # ----------------------------------------------------------------- mapping
    def _lazy_depth(self, feats: Features, timings: dict) -> None:
        """Fill the keypoint depths of ``feats`` from the frame's depth function (when ``track`` got one)."""
        if self._depth_fn is None or self.lazy_depth is not None:
            return
        t0 = time.perf_counter()
        self.lazy_depth = self._depth_fn()
        feats.depth_m = self.scaled_depth(depth_at_keypoints(self.lazy_depth, feats.uv_raw))
        feats.xyz_cam = backproject(feats.uv, feats.depth_m, self.K)
        timings["depth_keyframe"] = _ms(t0)

    def _start_map(self, index, timestamp_s, rgb, feats: Features, T_world_cam, timings, new_map: bool) -> FrameResult:
        self._lazy_depth(feats, timings)
        if self.mono:
            # No depth: a new map needs two views; this frame becomes the reference.
            log.warning("frame %d: starting a new monocular map after %d lost frames", index, self._lost_count)
            self._initializing, self._init_ref, self._init_origin = True, None, T_world_cam.copy()
            return self._mono_init(index, timestamp_s, rgb, feats, timings)
        n_valid = int(feats.has_depth.sum())
        if n_valid < self.cfg.min_init_points:
            log.warning("frame %d: only %d keypoints with valid depth, need %d to start a map", index, n_valid, self.cfg.min_init_points)
            state = "LOST" if self.keyframes else "WAIT"
            return FrameResult(index, timestamp_s, T_world_cam, state, 0, 0, feats.uv, np.zeros(len(feats), bool), timings_ms=timings)
        if new_map:
            # The old local map could not be recovered. Its points stay alive for the outputs; the
            # new map's covisibility window (the local map) never reaches them, so tracking ignores them.
            self.map_id = max(kf.map_id for kf in self.keyframes) + 1
            log.warning("frame %d: starting map %d after %d lost frames", index, self.map_id, self._lost_count)
        self._T_last = T_world_cam
        self._velocity = np.eye(4)
        self._velocity_known = False
        self._lost_count = 0
        kf_id = self._insert_keyframe(index, timestamp_s, rgb, feats, T_world_cam, _Matches(np.zeros(0, np.int64), np.zeros(0, np.int64)))
        return FrameResult(index, timestamp_s, T_world_cam, "INIT", 0, 0, feats.uv, np.zeros(len(feats), bool),
                           keyframe_id=kf_id, new_map=new_map, timings_ms=timings)

    @property
    def init_reference_index(self) -> int | None:
        """Monocular, before initialisation: the frame index of the current reference frame."""
        return None if self._init_ref is None else self._init_ref[0]

    def _mono_init(self, index, timestamp_s, rgb, feats: Features, timings) -> FrameResult:
        """Two-view initialisation against the reference frame; on success two keyframes and the first points.

        The reference is replaced by the current frame when it is too old or shares too few matches
        (ORB-SLAM restarts its initialiser the same way). Frames before success are ``WAIT`` (or
        ``LOST`` when an earlier map exists); the map's scale is arbitrary (median depth 1).
        """
        t0 = time.perf_counter()
        waiting = "LOST" if self.keyframes else "WAIT"
        ref = self._init_ref
        res = None
        if ref is not None and index - ref[0] <= self.cfg.initializer.max_reference_age:
            res = self.initializer.try_initialize(ref[3], feats)
        timings["initialize"] = _ms(t0)
        T_guess = self._init_origin
        if res is None:
            if ref is None or self.initializer.too_few_matches or index - ref[0] > self.cfg.initializer.max_reference_age:
                self._init_ref = (index, timestamp_s, rgb, feats)
            elif self.initializer.last_reason:
                log.debug("frame %d: not initialised against frame %d: %s", index, ref[0], self.initializer.last_reason)
            return FrameResult(index, timestamp_s, T_guess, waiting, 0, 0, feats.uv, np.zeros(len(feats), bool), timings_ms=timings)
        t0 = time.perf_counter()
        r_index, r_ts, r_rgb, r_feats = ref
        T_world_ref = self._init_origin
        T_world_cur = T_world_ref @ inv_se3(res.T_cur_ref)
        mp = self.map
        uvr = np.rint(r_feats.uv_raw[res.kp_ref]).astype(int)
        color = r_rgb[np.clip(uvr[:, 1], 0, r_rgb.shape[0] - 1), np.clip(uvr[:, 0], 0, r_rgb.shape[1] - 1)]
        ids = mp.add(transform(T_world_ref, res.xyz_ref), r_feats.desc[res.kp_ref], np.zeros(len(res.kp_ref)), len(self.keyframes), color)
        pid_ref = np.full(len(r_feats), -1, np.int64)
        pid_ref[res.kp_ref] = ids
        new_map = bool(self.keyframes)
        if new_map:
            # A new map of the atlas (the old one is kept; place recognition can merge them).
            self.map_id = max(kf.map_id for kf in self.keyframes) + 1
        self._add_keyframe(r_index, r_ts, r_rgb, r_feats, T_world_ref, pid_ref, defer=False)
        pid_cur = np.full(len(feats), -1, np.int64)
        pid_cur[res.kp_cur] = ids
        # Two keyframes and their points: BA with ORB-SLAM's 20 iterations of the initial global BA.
        kf_id = self._add_keyframe(index, timestamp_s, rgb, feats, T_world_cur, pid_cur, ba_iterations=20, defer=False)
        self._initializing, self._init_ref = False, None
        self.init_frame = index if self.init_frame is None else self.init_frame
        self._T_last = self.keyframes[kf_id].T_world_cam.copy()
        self._velocity = np.eye(4)
        self._velocity_known = False
        self._lost_count = 0
        timings["mapping"] = _ms(t0)
        log.info("frame %d: monocular map initialised from frame %d (%s, R_H %.2f, %d points, parallax %.1f deg)",
                 index, r_index, res.model, res.r_h, len(ids), res.parallax_deg)
        tracked = np.zeros(len(feats), bool)
        tracked[res.kp_cur] = True
        return FrameResult(index, timestamp_s, self._T_last.copy(), "INIT", len(ids), len(ids), feats.uv, tracked,
                           keyframe_id=kf_id, new_map=new_map, init_reference=r_index, timings_ms=timings)

    def _need_keyframe(self, T_world_cam: np.ndarray, n_tracked: int) -> bool:
        cfg = self.cfg
        T_rel = inv_se3(self.keyframes[-1].T_world_cam) @ T_world_cam
        weak = n_tracked < cfg.kf_min_tracked_ratio * (self._ref_tracked or 0)
        need = (
            self._frames_since_kf >= cfg.kf_max_frames
            or weak
            or np.linalg.norm(T_rel[:3, 3]) > cfg.kf_min_translation_m
            or rotation_angle_deg(T_rel[:3, :3]) > cfg.kf_max_rotation_deg
        )
        if need and not weak and self.mapping_busy is not None and self.mapping_busy() \
                and self._frames_since_kf < 2 * cfg.kf_max_frames:
            self.n_keyframes_deferred += 1
            return False
        return need

    def _insert_keyframe(self, index, timestamp_s, rgb, feats: Features, T_world_cam, matches: _Matches) -> int:
        """Create points from unmatched keypoints with depth, then run local mapping on the new keyframe.

        Without local BA, the depth of matched points is fused instead (inverse-variance mean).
        """
        cfg, mp = self.cfg, self.map
        kf_id = len(self.keyframes)
        point_ids = np.full(len(feats), -1, np.int64)
        point_ids[matches.kp] = matches.pt

        # Fuse new depth measurements of matched points (inverse-variance weighted mean).
        has_d = feats.has_depth[matches.kp]
        kp, pt = matches.kp[has_d], matches.pt[has_d]
        if len(kp) and not cfg.mapping.ba.enabled:
            z = feats.depth_m[kp].astype(np.float64)
            w_new = 1.0 / (cfg.depth_sigma_per_m2 * z ** 2) ** 2
            x_new = transform(T_world_cam, feats.xyz_cam[kp])
            sigma = cfg.depth_sigma_per_m2 * z ** 2
            agree = np.linalg.norm(x_new - mp.xyz[pt], axis=1) < 3 * sigma + 0.01 * z
            kp, pt, w_new, x_new = kp[agree], pt[agree], w_new[agree], x_new[agree]
            w_old = mp.weight[pt]
            mp.xyz[pt] = (mp.xyz[pt] * w_old[:, None] + x_new * w_new[:, None]) / (w_old + w_new)[:, None]
            mp.weight[pt] = w_old + w_new

        # New points from unmatched keypoints with valid depth, nearest first.
        new = np.nonzero((point_ids < 0) & feats.has_depth)[0]
        new = new[np.argsort(feats.depth_m[new])][: cfg.max_new_points_per_kf]
        if len(new):
            z = feats.depth_m[new].astype(np.float64)
            uvr = np.rint(feats.uv_raw[new]).astype(int)
            color = rgb[np.clip(uvr[:, 1], 0, rgb.shape[0] - 1), np.clip(uvr[:, 0], 0, rgb.shape[1] - 1)]
            point_ids[new] = mp.add(transform(T_world_cam, feats.xyz_cam[new]), feats.desc[new],
                                    1.0 / (cfg.depth_sigma_per_m2 * z ** 2) ** 2, kf_id, color)

        return self._add_keyframe(index, timestamp_s, rgb, feats, T_world_cam, point_ids)

    def _add_keyframe(self, index, timestamp_s, rgb, feats: Features, T_world_cam, point_ids: np.ndarray,
                      ba_iterations: int | None = None, defer: bool = True) -> int:
        """Append the keyframe, then local mapping (``map_keyframe``), or queue it for the keyframe worker.

        ``defer=False`` maps it at once even in concurrent mode (the monocular initialisation:
        tracking needs its two keyframes' points).
        """
        kf_id = len(self.keyframes)
        kf = Keyframe(kf_id, index, timestamp_s, T_world_cam.copy(), feats, point_ids, map_id=self.map_id)
        self.keyframes.append(kf)
        if self.relocalized_into is not None:
            self._reloc_prev[kf_id], self.relocalized_into = self.relocalized_into, None
        self.ref_kf_id = kf_id
        self._ref_tracked, self._ref_recount = None, None
        self._frames_since_kf = 0
        if self.defer_mapping and defer:
            self.pending_mapping.append(kf_id)
        else:
            self.map_keyframe(kf_id, rgb, ba_iterations)
        return kf_id

    def map_keyframe(self, kf_id: int, rgb: np.ndarray | None = None, ba_iterations: int | None = None) -> None:
        """Local mapping of keyframe ``kf_id``: observations, triangulation, fusion, culling, local BA.

        Keyframes BA moved are handed to ``pose_listeners``; when it moved the newest keyframe the
        tracker's last pose moves with it, so tracking continues without a jump (in concurrent mode
        the tracker may be a few frames past that keyframe: it follows the keyframe's change).
        Call with the map lock held.
        """
        kf = self.keyframes[kf_id]
        T_before = kf.T_world_cam.copy()
        moved = self.mapper.process(kf, rgb, ba_iterations)
        if moved:
            if kf_id in moved:
                # Keyframes the tracker made after this one (concurrent mode: they wait for mapping)
                # were tracked against the map BA just moved: they, their points and the tracker
                # move with this keyframe, so the newest part of the map stays consistent with the rest.
                D = moved[kf_id] @ inv_se3(T_before)
                newer = {k.id: D for k in self.keyframes[kf_id + 1:] if k.id not in moved and k.map_id == kf.map_id}
                if newer:
                    self._move_keyframes(newer)
                    moved.update({k: self.keyframes[k].T_world_cam.copy() for k in newer})
                last = self.keyframes[-1].id
                if (last == kf_id or last in newer) and self._T_last is not None:
                    if last == kf_id and np.array_equal(self._T_last, T_before):
                        self._T_last = moved[kf_id].copy()  # the keyframe is the last tracked frame (sync mode)
                    else:
                        self._T_last = D @ self._T_last
            for fn in self.pose_listeners:
                fn(moved)

    def relocalized_before(self, kf_id: int) -> int | None:
        """The keyframe a global relocalisation found just before ``kf_id`` was made (once; None if none)."""
        return self._reloc_prev.pop(kf_id, None)

    # ----------------------------------------------------------------- back-end seam
    def apply_correction(self, T_world_kf: dict[int, np.ndarray], scales: dict[int, float] | None = None) -> None:
        """Move keyframes to optimised poses; their map points and the tracking state follow.

        T_world_kf: keyframe id -> corrected (4, 4) float64 pose. Each map point moves rigidly with
        its reference keyframe; the last tracked pose moves with the newest keyframe, so tracking
        continues from the corrected pose without a jump. scales: keyframe id -> change of the
        scale of its coordinates (a Sim(3) back end; default 1): its map points also scale by it
        about the keyframe's camera, and a change of the newest keyframe's scale also rescales the
        motion model and all later depth (``depth_scale``), so new points agree with the corrected map.
        A keyframe's own keypoint depths scale with it too: local BA keeps using them as measurements.
        """
        if not T_world_kf:
            return
        self.mapper.epoch += 1
        scales = scales or {}
        deltas = {}
        for kf_id, T_new in T_world_kf.items():
            kf = self.keyframes[kf_id]
            s = scales.get(kf_id, 1.0)
            S = np.diag([s] * 3 + [1.0])
            deltas[kf_id] = T_new @ S @ inv_se3(kf.T_world_cam)
            kf.T_world_cam = T_new.copy()
            if s != 1.0:
                kf.features.depth_m *= np.float32(s)
                kf.features.xyz_cam *= s
        self._move_points(deltas)
        last = self.keyframes[-1].id
        if last in deltas and self._T_last is not None:
            s = scales.get(last, 1.0)
            T = deltas[last] @ self._T_last
            T[:3, :3] /= s
            self._T_last = T
            self._velocity[:3, 3] *= s
            self.depth_scale *= s

    def _move_keyframes(self, deltas: dict[int, np.ndarray]) -> None:
        """Move keyframes by rigid deltas (keyframe id -> D, T_world_kf becomes D T_world_kf), their points with them."""
        for kf_id, D in deltas.items():
            self.keyframes[kf_id].T_world_cam = D @ self.keyframes[kf_id].T_world_cam
        self._move_points(deltas)

    def _move_points(self, deltas: dict[int, np.ndarray]) -> None:
        """Every map point whose reference keyframe has a delta (keyframe id -> (4, 4) D) moves by it:
        one gather over the map, not a scan of the map per keyframe (O(keyframes x points) per loop)."""
        mp = self.map
        n = len(mp)
        D_all = np.zeros((len(self.keyframes), 4, 4))
        has = np.zeros(len(self.keyframes), bool)
        for kf_id, D in deltas.items():
            D_all[kf_id], has[kf_id] = D, True
        ref = mp.ref_kf[:n]
        sel = np.nonzero((ref >= 0) & has[np.clip(ref, 0, None)])[0]
        if len(sel):
            D = D_all[ref[sel]]
            mp.xyz[sel] = np.einsum("nij,nj->ni", D[:, :3, :3], mp.xyz[sel]) + D[:, :3, 3]


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0
