"""The rerun viewer (rerun-sdk 0.41): live in a native or web viewer, or recorded to an ``.rrd`` file.

``RerunViewer`` implements the ``app.viewer.Viewer`` protocol; the run loop hands it every frame's
result and itself as ``state``. Modes: ``'rrd'`` writes a file (headless machines), ``'serve'``
hosts a gRPC server and a web viewer on 127.0.0.1, ``'spawn'`` starts (or reuses) a native viewer,
``'connect'`` streams to a viewer that is already running. ``build_viewer`` turns the command-line
flags into one of these (several sinks at once: ``--viz --rrd run.rrd`` shows and records);
``view_results`` re-opens a finished run. A default blueprint (layout) travels with the recording.

Coordinates: ``world`` is the estimate's world frame, i.e. the first camera's frame (OpenCV: x
right, y down, z forward), logged as ``ViewCoordinates.RIGHT_HAND_Y_DOWN`` so that the 3D view's up
is -y, which is roughly up for a camera held level. Ground truth is drawn in the same frame by
anchoring its first pose on the first estimated pose (identity); the running ATE aligns instead.

Entity tree (timelines ``frame`` = dataset frame index, ``time`` = frame timestamp):

- ``world``                      ViewCoordinates (static), AnnotationContext: class id -> name, colour
- ``world/camera``               Transform3D T_world_cam per frame, Pinhole (static: K, resolution)
- ``world/camera/image``         Image (downscaled to ``image_max_side_px``; JPEG if ``jpeg_quality``)
- ``world/camera/keypoints``     Points2D, green tracked (inliers) / red untracked
- ``world/camera/detections``    Boxes2D of the detector (keyframes only), class ids + "name score"
- ``world/camera/gt_boxes``      Boxes2D of the dataset's own annotations when it has them (synthetic)
- ``world/camera/depth``         DepthImage, millimetres (what tracking used: sensor, stereo or network)
- ``keyframe/image``, ``keyframe/detections``  the last keyframe's image and detections, kept on screen
                                 until the next keyframe (the camera's boxes show on keyframes only)
- ``world/keyframes/<id>``       Transform3D T_world_kf + LineStrips3D frustum in the keyframe frame
- ``world/trajectory/estimated`` LineStrips3D of every frame so far, following keyframe corrections
- ``world/trajectory/gt``        LineStrips3D of the ground truth (static)
- ``world/map/points``           Points3D of the live map points, class ids (colours by class) or RGB
- ``world/objects``              Boxes3D of the object instances, labelled with class names
- ``world/loops/accepted``       LineStrips3D keyframe-to-keyframe, cyan
- ``world/loops/rejected``       LineStrips3D keyframe-to-keyframe, red
- ``plots/tracking/{inliers,matches}``, ``plots/map/{keyframes,points}``,
  ``plots/loops/{accepted,rejected}``, ``plots/timing_ms/<module>`` (the frame's per-module
  milliseconds plus ``viewer``, this class's own time on the previous frame), ``plots/error/ate_m``
  (ATE RMSE of the frames so far after SE(3) Umeyama alignment, when ground truth exists).

Cost: map points, keyframe frustums, the trajectory and loops are logged on keyframes only, objects
every ``objects_every_n_keyframes`` (and all of them again when a keyframe pose changes: a loop
closure or any correction); images are downscaled and JPEG-compressed, depth goes every other
frame; ``log_every_n_frames`` thins images, keypoints and depth further. A file-only recording
batches rows for 5 s into large chunks.

What it reads from the run (each in one small adapter method below; ``_field`` accepts several
spellings, so a rename elsewhere is one word here):

- ``state.system.keyframes`` (``Keyframe.id``, ``.T_world_cam``), ``state.system.frontend.map``
  (``MapPoints.xyz``, ``.color``, ``.alive``, ``.n_alive``), ``state.final_poses()`` (after a
  correction).
- ``state.backend.loop_records``: list of dicts with ``query_kf``, ``match_kf`` and ``status``
  ('accepted' / 'rejected'); see ``_loop_records``.
- ``state.semantic`` (``maps.semantic_map.SemanticMap``): ``label_names`` (index -> name,
  'background' = unlabelled), ``point_labels`` ((M,) int per map point row), ``detections_by_kf``
  (keyframe id -> ``Detections``: ``boxes_xyxy`` (K, 4), ``class_ids`` into its ``class_names``,
  ``scores``) and ``objects`` (``ObjectInstance``: ``class_name``, ``center_world`` (3,),
  ``size_m`` (3,), ``R_world_obj`` (3, 3), ``instance_id``, ``score``); see ``_point_labels``,
  ``_detections`` and ``_objects``.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from app.viewer import NullViewer, Viewer
from slam.errors import EvaluationError, SemslamError
from slam.metrics import read_tum, umeyama_alignment
from slam.types import Camera

log = logging.getLogger(__name__)

Mode = Literal["rrd", "serve", "spawn", "connect"]
APPLICATION_ID = "semslam"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090

_TRACKED_RGB = np.array([40, 220, 60], np.uint8)
_UNTRACKED_RGB = np.array([230, 50, 50], np.uint8)
_TRAJ_RGB = (255, 150, 0)
_GT_RGB = (40, 200, 90)
_KF_RGB = (90, 140, 255, 170)
_MAP_RGB = ((255, 150, 60, 200), (200, 90, 255, 200), (60, 220, 200, 200))
"""Keyframes of the atlas's maps 1, 2, 3, ... (map 0 keeps ``_KF_RGB``)."""
_CAMERA_RGB = (255, 230, 0)
_LOOP_ACCEPTED_RGB = (0, 230, 255)
_LOOP_REJECTED_RGB = (255, 40, 40, 110)  # translucent: there are many
_GT_BOX_RGB = (230, 230, 230)
_UNLABELLED_RGB = (150, 150, 150)
# Distinct, saturated class colours dark enough for rerun's light label background (no greys: grey
# is 'unlabelled'); class id k gets _PALETTE[(k - 1) % 20].
_PALETTE = np.array([
    (31, 119, 180), (230, 110, 0), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (210, 70, 170), (150, 150, 0), (0, 160, 180), (0, 80, 160), (180, 60, 0), (0, 120, 60),
    (160, 0, 60), (90, 50, 160), (170, 120, 0), (0, 130, 130), (190, 0, 190), (90, 110, 0),
    (230, 0, 0), (60, 60, 200),
], np.uint8)


_NO_CLASS = ("background", "unlabelled", "")


class ViewerError(SemslamError):
    """The viewer cannot start (no display, no viewer to connect to, unreadable results folder)."""


class RerunViewerConfig(BaseModel):
    """What the rerun viewer logs and how often."""

    model_config = ConfigDict(extra="forbid")

    log_every_n_frames: int = Field(1, ge=1)
    """Log the image, keypoints and depth every this-many frames (poses and plots: every frame)."""
    image_max_side_px: int | None = Field(640, ge=16)
    """Downscale images (and depth, keypoints, boxes with them) so the longer side is at most this; None keeps full size."""
    jpeg_quality: int | None = Field(85, ge=1, le=100)
    """Log images as JPEG of this quality (about 1 ms and 60 KB for 640x480); None logs raw pixels (900 KB)."""
    log_depth: bool = True
    """Log the depth image used by tracking, as 16-bit millimetres (clipped at 65.5 m), which rerun's
    file compression takes to about 100 KB for 640x480 at a third of the CPU of a PNG encoder."""
    depth_every_n_frames: int = Field(2, ge=1)
    """Log depth on every this-many image logs, and on keyframes (depth is half of the viewer's CPU at 640x480)."""
    map_every_n_keyframes: int = Field(1, ge=1)
    """Re-log the whole map every this-many keyframes (and after every correction)."""
    objects_every_n_keyframes: int = Field(10, ge=1)
    """Re-log the object instances every this-many keyframes (and after corrections, and at the end):
    reading them makes the semantic map recluster (about 40 ms on the demo)."""
    max_map_points: int | None = Field(300_000, ge=1)
    """Log at most this many map points (uniform subsample beyond); None logs all."""
    map_colors: Literal["auto", "class", "rgb"] = "auto"
    """Map point colours: 'class' (AnnotationContext, grey when unlabelled), 'rgb', or 'auto' (class once any point has a label)."""
    frustum_depth_m: float | None = Field(None, gt=0)
    """Depth of the keyframe frustums (the camera's image plane: 3 times it); None: 5 % of the first frame's median depth."""
    min_detection_score: float = Field(0.25, ge=0, le=1)
    """Draw detections scoring at least this (the semantic map also fuses weaker ones, softly)."""
    show_gt_boxes: bool = True
    """Draw the dataset's own 2D annotations (synthetic scene) under ``world/camera/gt_boxes``."""


class _ClassTable:
    """Class names <-> the class ids of the recording: 0 is 'unlabelled', others in order of appearance."""

    def __init__(self) -> None:
        self.names: list[str] = ["unlabelled"]
        self._ids: dict[str, int] = {"unlabelled": 0}
        self.changed = True

    def id(self, name: str) -> int:
        k = self._ids.get(name)
        if k is None:
            k = self._ids[name] = len(self.names)
            self.names.append(name)
            self.changed = True
        return k

    def color(self, k: int) -> tuple[int, int, int]:
        return _UNLABELLED_RGB if k == 0 else tuple(int(c) for c in _PALETTE[(k - 1) % len(_PALETTE)])

    def lut(self, source_names: list[str]) -> np.ndarray:
        """(len(source_names) + 1,) uint16: a foreign class index + 1 (-1 = none) to ours; 'background'
        and 'unlabelled' map to 0."""
        return np.array([0] + [0 if str(n) in _NO_CLASS else self.id(str(n)) for n in source_names], np.uint16)

    def context(self) -> rr.AnnotationContext:
        return rr.AnnotationContext([rr.AnnotationInfo(id=k, label=n, color=self.color(k)) for k, n in enumerate(self.names)])


def _field(obj: Any, *names: str, default: Any = None) -> Any:
    """The first of ``names`` present on ``obj`` as an attribute or a mapping key."""
    if obj is None:
        return default
    for n in names:
        if isinstance(obj, dict):
            if n in obj:
                return obj[n]
        elif hasattr(obj, n):
            return getattr(obj, n)
    return default


def _frustum_strips(K: np.ndarray, width: int, height: int, depth_m: float) -> list[np.ndarray]:
    """Pyramid of a pinhole camera in its own frame: 4 edges from the centre and the far rectangle."""
    corners_px = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float64) - 0.5  # pixel edges, OpenCV
    xy = (corners_px - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    c = np.concatenate([xy * depth_m, np.full((4, 1), depth_m)], axis=1).astype(np.float32)
    o = np.zeros(3, np.float32)
    return [np.stack([o, c[k]]) for k in range(4)] + [np.concatenate([c, c[:1]])]


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(R, np.float64).reshape(-1, 3, 3)).as_quat().astype(np.float32)


def default_blueprint(has_gt: bool = True) -> rrb.Blueprint:
    """The layout: the 3D map and the camera (image, keypoints, boxes) side by side on top; under them
    the last keyframe with its detections (a tab away: depth) and the plots (tracking, running ATE,
    ms per module, map size, loops)."""
    plots: list = [rrb.TimeSeriesView(origin="plots/tracking", name="inliers / matches")]
    if has_gt:
        plots.append(rrb.TimeSeriesView(origin="plots/error", name="running ATE SE(3) (m)"))
    plots.append(rrb.Tabs(
        rrb.TimeSeriesView(origin="plots/timing_ms", name="ms per module"),
        rrb.TimeSeriesView(origin="plots/map", name="map size"),
        rrb.TimeSeriesView(origin="plots/loops", name="loops"),
    ))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(
                    origin="world", name="3D: map, trajectory (orange, GT green), keyframes",
                    contents=["+ $origin/**", "- $origin/camera/depth", "- $origin/camera/keypoints", "- $origin/camera/gt_boxes"],
                    background=(20, 20, 26),
                ),
                rrb.Spatial2DView(
                    origin="world/camera", name="camera: keypoints (green tracked), detections",
                    contents=["+ $origin/image", "+ $origin/keypoints", "+ $origin/detections", "+ $origin/gt_boxes"],
                ),
                column_shares=[1, 1],
            ),
            rrb.Horizontal(
                rrb.Tabs(
                    rrb.Spatial2DView(origin="keyframe", name="last keyframe: detections", contents=["+ $origin/**"]),
                    rrb.Spatial2DView(origin="world/camera", name="depth (m)", contents=["+ $origin/depth"]),
                ),
                *plots,
            ),
            row_shares=[13, 7],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="frame", play_state="following"),
        auto_views=False,
    )


class RerunViewer:
    """Logs a run to rerun (see the module docstring for the modes and the entity tree).

    mode: 'rrd' (needs ``rrd_path``), 'serve', 'spawn' or 'connect'. ``also_rrd`` adds a file sink to
    a live mode. ``config`` or keyword options (fields of ``RerunViewerConfig``) tune what is logged.
    """

    def __init__(self, mode: Mode = "rrd", rrd_path: str | Path | None = None, *, config: RerunViewerConfig | None = None,
                 also_rrd: str | Path | None = None, connect_url: str | None = None, grpc_port: int = DEFAULT_GRPC_PORT,
                 web_port: int = DEFAULT_WEB_PORT, open_browser: bool = False, recording_name: str | None = None,
                 **options: Any):
        if mode not in ("rrd", "serve", "spawn", "connect"):
            raise ViewerError(f"unknown viewer mode {mode!r}: use rrd, serve, spawn or connect")
        if mode == "rrd" and rrd_path is None:
            raise ViewerError("viewer mode 'rrd' needs an rrd_path")
        self.cfg = RerunViewerConfig(**{**(config or RerunViewerConfig()).model_dump(), **options})
        self.mode = mode
        self.rrd_path = Path(rrd_path) if mode == "rrd" else (Path(also_rrd) if also_rrd else None)
        self.url: str | None = f"rerun+http://127.0.0.1:{grpc_port}/proxy" if mode == "serve" else None
        """gRPC address of the data (serve / connect) and, in serve mode, ``web_url`` of the web viewer."""
        self.web_url: str | None = f"http://127.0.0.1:{web_port}/?url={_quote(self.url)}" if mode == "serve" else None
        self._connect_url, self._grpc_port, self._web_port, self._open_browser = connect_url, grpc_port, web_port, open_browser
        self._name = recording_name
        self.rec: rr.RecordingStream | None = None
        self.classes = _ClassTable()
        self.n_frames_logged = 0
        """Frames logged on the ``frame`` timeline (for tests and the summary)."""
        self.update_s = 0.0
        """Wall time spent in ``update`` so far (seconds): the viewer's own share of a run."""
        self.n_map_logs = 0
        self.last_map_count = 0
        """Points in the last ``world/map/points`` log."""
        self._reset_run_state()

    def _reset_run_state(self) -> None:
        self._camera: Camera | None = None
        self._scale = 1.0
        self._gt: np.ndarray | None = None
        self._frustum: list[np.ndarray] | None = None
        self._kf_poses: dict[int, np.ndarray] = {}
        self._kf_map: dict[int, int] = {}
        self._n_kf_seen = 0
        self._n_loops_logged = -1
        self._objects_logged = False
        self._poses = np.zeros((0, 4, 4))
        self._n_poses = 0
        self._det_logged = False
        self._last_image = None  # the camera image archetype last logged (reused for the keyframe view)
        self._det_pending: dict[int, tuple[int, float, object]] = {}
        """Keyframes whose detections had not arrived on their frame (concurrent mode): frame index, time, image."""
        self._viewer_ms = 0.0
        self._warned: set[str] = set()
        self._last_state = None

    # ----------------------------------------------------------------- sinks
    def _open(self, has_gt: bool) -> rr.RecordingStream:
        # A file alone needs no latency: batch rows for seconds into few, large chunks (cheaper to
        # write, and the web viewer loads a recording of thousands of one-row chunks very slowly).
        live = self.mode != "rrd"
        batcher = rr.ChunkBatcherConfig(flush_tick=0.2 if live else 5.0, flush_num_bytes=(2 if live else 8) * 2**20)
        rec = rr.RecordingStream(APPLICATION_ID, make_default=False, batcher_config=batcher)
        if self._name:
            rec.send_recording_name(self._name)
        bp = default_blueprint(has_gt)
        sinks: list = []
        if self.mode == "serve":
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=self._grpc_port)
            self.url = server.uri
            self.web_url = f"http://127.0.0.1:{self._web_port}/?url={_quote(self.url)}"
            sinks.append(server)
        elif self.mode == "connect":
            self.url = self._connect_url or f"rerun+http://127.0.0.1:{self._grpc_port}/proxy"
            sinks.append(rr.GrpcSink(self.url))
        elif self.mode == "spawn":
            # rerun's own spawn reuses a viewer already listening on the port, else starts one.
            rec.spawn(port=self._grpc_port, connect=False)
            self.url = f"rerun+http://127.0.0.1:{self._grpc_port}/proxy"
            sinks.append(rr.GrpcSink(self.url))
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.rrd_path)))
        rec.set_sinks(*sinks, default_blueprint=bp)
        if self.mode == "serve":
            rr.serve_web_viewer(web_port=self._web_port, open_browser=self._open_browser, connect_to=self.url)
            log.info("rerun web viewer at %s", self.web_url)
        self.rec = rec
        return rec

    # ----------------------------------------------------------------- Viewer protocol
    def start(self, camera: Camera, gt_poses: np.ndarray | None) -> None:
        """Open the sinks, send the blueprint and the static parts (coordinates, pinhole, ground truth)."""
        self._reset_run_state()
        rec = self._open(gt_poses is not None)
        self._camera = camera
        side = self.cfg.image_max_side_px
        self._scale = min(1.0, side / max(camera.width, camera.height)) if side else 1.0
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        self._log_classes()
        if gt_poses is not None and len(gt_poses):
            gt = np.asarray(gt_poses, np.float64)
            self._gt = np.linalg.inv(gt[0]) @ gt  # anchored on the estimate's first pose (identity)
            self.log_trajectory("world/trajectory/gt", self._gt[:, :3, 3], _GT_RGB, static=True)
        if self.cfg.frustum_depth_m:
            self._set_frustum(self.cfg.frustum_depth_m)

    def update(self, frame, result, depth_m: np.ndarray | None, state) -> None:
        """Log one frame: pose, images (every ``log_every_n_frames``), plots; on keyframes the map and the rest."""
        t0 = time.perf_counter()
        self._set_time(result.index, result.timestamp_s)
        if self._frustum is None:
            self._set_frustum(_auto_frustum_depth(depth_m))
        self._log_camera(result.T_world_cam)
        new_kf = result.keyframe_id is not None
        if new_kf or (result.index % self.cfg.log_every_n_frames == 0):
            with_depth = new_kf or (result.index // self.cfg.log_every_n_frames) % self.cfg.depth_every_n_frames == 0
            self._log_images(frame, result, depth_m if with_depth else None)
        self._log_detections(frame, result, state)

        # Poses of the frames so far: appended as tracked, replaced by the corrected ones after a correction.
        self._append_pose(result.T_world_cam)
        system = getattr(state, "system", None)
        kfs = list(getattr(system, "keyframes", []) or [])
        corrected = self._changed_keyframes(kfs)
        if corrected:
            self._sync_final_poses(state)
        if new_kf or corrected or len(kfs) != self._n_kf_seen:
            self._log_keyframes(kfs, corrected)
            self.log_trajectory("world/trajectory/estimated", self._poses[:self._n_poses, :3, 3], _TRAJ_RGB)
            n_kf = len(kfs)
            first = self._n_kf_seen == 0  # a loaded map (--map) is shown on the first frame
            if corrected or first or (n_kf - 1) % self.cfg.map_every_n_keyframes == 0 or n_kf <= 1:
                self._log_map(state)
            if corrected or first or (n_kf - 1) % self.cfg.objects_every_n_keyframes == 0:
                self._log_objects(state)
            self._n_kf_seen = n_kf
        self._log_loops(kfs, state, force=bool(corrected))
        self._log_scalars(result, state, len(kfs))
        self._last_state = state
        self.n_frames_logged += 1
        self._viewer_ms = (time.perf_counter() - t0) * 1000.0
        self.update_s += self._viewer_ms / 1000.0

    def close(self) -> None:
        """Log the final corrected trajectory and map, then flush (and finish the file)."""
        rec = self.rec
        if rec is None:
            return
        try:
            state = self._last_state
            if state is not None:
                self._sync_final_poses(state)
                kfs = list(state.system.keyframes)
                self._log_keyframes(kfs, self._changed_keyframes(kfs))
                self.log_trajectory("world/trajectory/estimated", self._poses[:self._n_poses, :3, 3], _TRAJ_RGB)
                self._log_map(state)
                self._log_objects(state)
                self._log_loops(kfs, state, force=True)
                self._log_late_detections(state)
            rec.flush(timeout_sec=60.0)
        finally:
            if self.mode in ("rrd", "spawn", "connect"):
                rec.disconnect()  # finishes the file's footer; a served recording stays up until ``wait``
                self.rec = None

    def wait(self) -> None:
        """In serve mode, keep the servers up until Ctrl-C (the data lives in this process)."""
        if self.mode != "serve" or self.rec is None:
            return
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.rec.disconnect()
            self.rec = None

    # ----------------------------------------------------------------- adapters (other modules' attributes)
    def _loop_records(self, state) -> list[tuple[int, int, bool]]:
        """(query_kf, match_kf, accepted) of every loop candidate the back end judged."""
        records = _field(getattr(state, "backend", None), "loop_records", default=None) or []
        out = []
        for r in records:
            q, m = _field(r, "query_kf"), _field(r, "match_kf")
            if q is not None and m is not None:
                out.append((int(q), int(m), str(_field(r, "status", default="")).lower() == "accepted"))
        return out

    def _detections(self, state, keyframe_id: int) -> tuple[np.ndarray, list[str], np.ndarray | None] | None:
        """The detector's boxes on a keyframe: boxes_xyxy (K, 4) pixels, class names (K,), scores (K,) or None.

        Reads ``state.semantic.detections_by_kf[keyframe_id]``: ``boxes_xyxy``, ``class_ids`` into
        its own ``class_names`` (or ``labels`` as names), ``scores``.
        """
        sem = getattr(state, "semantic", None)
        dets = _field(sem, "detections_by_kf", "detections")
        if dets is None:
            return None
        d = dets.get(keyframe_id) if isinstance(dets, dict) else (dets[keyframe_id] if keyframe_id < len(dets) else None)
        if d is None:
            return None
        boxes = np.asarray(_field(d, "boxes_xyxy", "boxes", default=np.zeros((0, 4))), np.float32).reshape(-1, 4)
        labels = _field(d, "labels")
        if labels is None:
            ids = np.asarray(_field(d, "class_ids", default=[]), np.int64).reshape(-1)
            space = list(_field(d, "class_names", default=None) or _field(sem, "label_names", "class_names", default=None) or [])
            labels = [space[k] if 0 <= k < len(space) else str(k) for k in ids]
        scores = _field(d, "scores")
        return boxes, [str(n) for n in labels], None if scores is None else np.asarray(scores, np.float32).reshape(-1)

    def _point_labels(self, state, n_points: int) -> np.ndarray | None:
        """Our class id (M,) uint16 per map point row (0 unlabelled), or None when the run has no labels.

        Reads ``state.semantic.point_labels`` ((M,) int indices into ``label_names``, whose
        'background' entry means unlabelled; -1 also means unlabelled).
        """
        sem = getattr(state, "semantic", None)
        labels = _field(sem, "point_labels")
        if callable(labels):
            labels = labels()
        if labels is None:
            return None
        labels = np.asarray(labels, np.int64).reshape(-1)
        names = _field(sem, "label_names", "class_names", default=None)
        names = list(names) if names is not None else [str(k) for k in range(int(labels.max(initial=-1)) + 1)]
        ids = self.classes.lut(names)[np.clip(labels + 1, 0, len(names))]
        out = np.zeros(n_points, np.uint16)
        out[:min(n_points, len(ids))] = ids[:n_points]
        return out

    def _objects(self, state) -> list[dict]:
        """Object instances (``state.semantic.objects``: class_name, center_world (3,), size_m (3,)
        metres, R_world_obj (3, 3), instance_id, score), world frame."""
        sem = getattr(state, "semantic", None)
        objs = _field(sem, "objects", "instances", default=None)
        if callable(objs):
            objs = objs()
        return [_object_dict(o) for o in (objs or [])]

    # ----------------------------------------------------------------- per-frame pieces
    def _set_time(self, index: int, timestamp_s: float) -> None:
        self.rec.set_time("frame", sequence=int(index))
        # Dataset clocks are either relative (seconds from the start) or Unix time (TUM, EuRoC).
        if timestamp_s > 1e8:
            self.rec.set_time("time", timestamp=float(timestamp_s))
        else:
            self.rec.set_time("time", duration=float(timestamp_s))

    def _set_frustum(self, depth_m: float) -> None:
        cam = self._camera
        self._frustum = _frustum_strips(cam.K, cam.width, cam.height, depth_m)
        # rerun puts pixel centres at +0.5 (OpenCV: at integers); the image is also scaled by s.
        s = self._scale
        K = cam.K.copy()
        K[:2, :2] *= s
        K[:2, 2] = (K[:2, 2] + 0.5) * s
        self.rec.log("world/camera", rr.Pinhole(
            image_from_camera=K, resolution=[round(cam.width * s), round(cam.height * s)], camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=depth_m * 3.0, color=_CAMERA_RGB, line_width=rr.Radius.ui_points(1.5)), static=True)

    def _log_camera(self, T_world_cam: np.ndarray) -> None:
        self.rec.log("world/camera", rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]))

    def _resize(self, img: np.ndarray, interpolation: int) -> np.ndarray:
        if self._scale >= 1.0:
            return img
        h, w = img.shape[:2]
        return cv2.resize(img, (round(w * self._scale), round(h * self._scale)), interpolation=interpolation)

    def _image(self, rgb: np.ndarray):
        """The archetype for a downscaled RGB image: JPEG-encoded when ``jpeg_quality`` is set."""
        if self.cfg.jpeg_quality:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")
        return rr.Image(rgb)

    def _log_images(self, frame, result, depth_m: np.ndarray | None) -> None:
        rec, s = self.rec, self._scale
        rgb = self._resize(frame.rgb, cv2.INTER_AREA)
        self._last_image = self._image(rgb)
        rec.log("world/camera/image", self._last_image)
        uv = np.asarray(result.keypoints_uv, np.float32).reshape(-1, 2)
        tracked = np.asarray(result.tracked, bool).reshape(-1)
        colors = np.where(tracked[:, None], _TRACKED_RGB, _UNTRACKED_RGB)
        rec.log("world/camera/keypoints", rr.Points2D((uv + 0.5) * s, colors=colors, radii=rr.Radius.ui_points(2.5), draw_order=20.0))
        if self.cfg.log_depth and depth_m is not None:
            depth = self._resize(np.asarray(depth_m, np.float32), cv2.INTER_NEAREST)
            mm = np.clip(depth * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
            rec.log("world/camera/depth", rr.DepthImage(mm, meter=1000.0))
        ann = getattr(frame, "annotations", None)
        if self.cfg.show_gt_boxes and ann and "boxes_xyxy" in ann:
            boxes = np.asarray(ann["boxes_xyxy"], np.float32).reshape(-1, 4) * s
            names = [str(n) for n in ann.get("labels", [])]
            ids = [self.classes.id(n) for n in names]
            self._log_classes()
            # Thin white outlines; the class shows on hover (its label text would be white on light grey).
            rec.log("world/camera/gt_boxes", rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY, labels=[f"{n} (gt)" for n in names],
                                                        show_labels=False, class_ids=ids, colors=[_GT_BOX_RGB] * len(ids),
                                                        radii=rr.Radius.ui_points(1.0), draw_order=30.0))

    def _log_detections(self, frame, result, state) -> None:
        """The keyframe's detections on its frame. In concurrent mode the detector runs after the
        keyframe's frame was shown: its boxes are logged when they arrive, at the keyframe's own frame
        time (and cleared on the next frame), so the recording reads as a sync run's."""
        self._log_late_detections(state, result)
        det = self._guard("detections", self._detections, state, result.keyframe_id) if result.keyframe_id is not None else None
        if result.keyframe_id is not None:
            if det is None:
                self._det_pending[result.keyframe_id] = (result.index, result.timestamp_s, self._last_image)
        if det is None:
            if self._det_logged:
                self.rec.log("world/camera/detections", rr.Clear(recursive=False))
                self._det_logged = False
            return
        self._log_boxes(det)

    def _log_late_detections(self, state, result=None) -> None:
        for kf_id in list(self._det_pending):
            det = self._guard("detections", self._detections, state, kf_id)
            if det is None:
                continue
            index, ts, image = self._det_pending.pop(kf_id)
            self._set_time(index, ts)
            last, self._last_image = self._last_image, image
            self._log_boxes(det)
            self._last_image = last
            self._set_time(index + 1, ts)
            self.rec.log("world/camera/detections", rr.Clear(recursive=False))
            self._det_logged = False
            if result is not None:
                self._set_time(result.index, result.timestamp_s)

    def _log_boxes(self, det) -> None:
        boxes, names, scores = det
        if scores is not None:
            keep = scores >= self.cfg.min_detection_score
            boxes, names, scores = boxes[keep], [n for n, k in zip(names, keep) if k], scores[keep]
        ids = [self.classes.id(n) for n in names]
        self._log_classes()
        labels = names if scores is None else [f"{n} {p:.2f}" for n, p in zip(names, scores)]
        boxes2d = rr.Boxes2D(array=boxes * self._scale, array_format=rr.Box2DFormat.XYXY, labels=labels,
                             class_ids=ids, radii=rr.Radius.ui_points(2.0), draw_order=40.0)
        self.rec.log("world/camera/detections", boxes2d)
        self._det_logged = True
        # The last keyframe with its detections stays on screen until the next keyframe.
        if self._last_image is not None:
            self.rec.log("keyframe/image", self._last_image)  # the same encoded image, logged once more
        self.rec.log("keyframe/detections", boxes2d)

    def _append_pose(self, T: np.ndarray) -> None:
        if self._n_poses == len(self._poses):
            grown = np.zeros((max(64, 2 * len(self._poses)), 4, 4))
            grown[:self._n_poses] = self._poses[:self._n_poses]
            self._poses = grown
        self._poses[self._n_poses] = T
        self._n_poses += 1

    def _sync_final_poses(self, state) -> None:
        final = getattr(state, "final_poses", None)
        if final is None:
            return
        _, poses = final()
        n = min(len(poses), self._n_poses)
        self._poses[:n] = poses[:n]

    def _changed_keyframes(self, kfs: list) -> list[int]:
        """Ids of already logged keyframes whose pose moved since they were logged."""
        logged = [kf for kf in kfs if kf.id in self._kf_poses]
        if not logged:
            return []
        ids = [kf.id for kf in logged]
        now = np.stack([kf.T_world_cam for kf in logged])
        was = np.stack([self._kf_poses[i] for i in ids])
        moved = np.abs(now - was).reshape(len(ids), -1).max(axis=1) > 1e-9
        return [i for i, m in zip(ids, moved) if m]

    def _log_keyframes(self, kfs: list, corrected: list[int]) -> None:
        redo = set(corrected)
        for kf in kfs:
            new = kf.id not in self._kf_poses
            if not new and kf.id not in redo:
                continue
            path = f"world/keyframes/{kf.id}"
            T = kf.T_world_cam
            self.rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            # Keyframes of the atlas's other maps in other colours (a merge recolours them).
            m = int(getattr(kf, "map_id", 0))
            if new or self._kf_map.get(kf.id) != m:
                color = _KF_RGB if m == 0 else _MAP_RGB[(m - 1) % len(_MAP_RGB)]
                self.rec.log(path, rr.LineStrips3D(self._frustum, colors=color, radii=rr.Radius.ui_points(0.75)))
                self._kf_map[kf.id] = m
            self._kf_poses[kf.id] = np.array(T, np.float64)

    def log_trajectory(self, path: str, positions: np.ndarray, color, static: bool = False) -> None:
        """One polyline through ``positions`` (N, 3) world metres."""
        if len(positions) >= 2:
            self.rec.log(path, rr.LineStrips3D([np.asarray(positions, np.float32)], colors=color, radii=rr.Radius.ui_points(2.5)), static=static)

    def _log_map(self, state) -> None:
        mp = getattr(getattr(state, "system", None), "frontend", None)
        mp = getattr(mp, "map", None)
        if mp is None:
            return
        alive = np.asarray(mp.alive, bool)
        labels = self._guard("point labels", self._point_labels, state, len(alive))
        self.log_map(mp.xyz[alive], mp.color[alive], None if labels is None else labels[alive])

    def log_map(self, xyz: np.ndarray, rgb: np.ndarray | None, class_ids: np.ndarray | None, static: bool = False) -> None:
        """Map points: xyz (M, 3) world metres, rgb (M, 3) uint8 or None, class_ids (M,) our ids (0 none) or None."""
        n = len(xyz)
        cap = self.cfg.max_map_points
        if cap and n > cap:
            keep = np.linspace(0, n - 1, cap).astype(np.int64)
            xyz, rgb = xyz[keep], None if rgb is None else rgb[keep]
            class_ids = None if class_ids is None else class_ids[keep]
        mode = self.cfg.map_colors
        labelled = class_ids is not None and bool(np.any(class_ids))
        by_class = mode == "class" or (mode == "auto" and labelled)
        if by_class or rgb is None:
            self._log_classes()
            ids = class_ids if class_ids is not None else np.zeros(len(xyz), np.uint16)
            arch = rr.Points3D(np.asarray(xyz, np.float32), class_ids=ids, radii=rr.Radius.ui_points(2.0))
        else:
            arch = rr.Points3D(np.asarray(xyz, np.float32), colors=_pack_rgba(rgb), radii=rr.Radius.ui_points(2.0),
                               class_ids=class_ids if labelled else None)
        self.rec.log("world/map/points", arch, static=static)
        self.n_map_logs += 1
        self.last_map_count = len(xyz)

    def _log_objects(self, state) -> None:
        objs = self._guard("objects", self._objects, state)
        if objs is None or (not objs and not self._objects_logged):
            return
        self.log_objects(objs)

    def log_objects(self, objs: list[dict], static: bool = False) -> None:
        """Boxes3D of object instances (dicts from ``_object_dict``)."""
        if not objs:
            self.rec.log("world/objects", rr.Clear(recursive=False), static=static)
            return
        ids = [self.classes.id(o["class_name"]) for o in objs]
        self._log_classes()
        self.rec.log("world/objects", rr.Boxes3D(
            centers=np.array([o["center"] for o in objs], np.float32), half_sizes=np.array([o["size"] for o in objs], np.float32) / 2,
            quaternions=_quat_xyzw(np.array([o["R"] for o in objs])), class_ids=ids, labels=[o["label"] for o in objs],
            radii=rr.Radius.ui_points(2.0)), static=static)
        self._objects_logged = True

    def _log_loops(self, kfs: list, state, force: bool) -> None:
        loops = self._guard("loops", self._loop_records, state) or []
        if len(loops) == self._n_loops_logged and not force:
            return
        pos = {kf.id: kf.T_world_cam[:3, 3] for kf in kfs}
        self.log_loops(loops, pos)
        self._n_loops_logged = len(loops)

    def log_loops(self, loops: list[tuple[int, int, bool]], kf_positions: dict[int, np.ndarray], static: bool = False) -> None:
        """Accepted and rejected loop edges between keyframe positions (world metres)."""
        for accepted, path, color in ((True, "world/loops/accepted", _LOOP_ACCEPTED_RGB), (False, "world/loops/rejected", _LOOP_REJECTED_RGB)):
            strips = [np.array([kf_positions[q], kf_positions[m]], np.float32) for q, m, a in loops
                      if a == accepted and q in kf_positions and m in kf_positions]
            if strips:
                self.rec.log(path, rr.LineStrips3D(strips, colors=color, radii=rr.Radius.ui_points(3.0 if accepted else 0.75)), static=static)
            elif self._n_loops_logged > 0 or static:
                self.rec.log(path, rr.Clear(recursive=False), static=static)

    def _log_scalars(self, result, state, n_kf: int) -> None:
        rec = self.rec
        rec.log("plots/tracking/inliers", rr.Scalars(float(result.n_inliers)))
        rec.log("plots/tracking/matches", rr.Scalars(float(result.n_matches)))
        rec.log("plots/map/keyframes", rr.Scalars(float(n_kf)))
        mp = getattr(getattr(getattr(state, "system", None), "frontend", None), "map", None)
        if mp is not None:
            rec.log("plots/map/points", rr.Scalars(float(mp.n_alive)))
        loops = self._guard("loops", self._loop_records, state) or []
        n_acc = sum(a for _, _, a in loops)
        rec.log("plots/loops/accepted", rr.Scalars(float(n_acc)))
        rec.log("plots/loops/rejected", rr.Scalars(float(len(loops) - n_acc)))
        for k, v in {**result.timings_ms, "viewer": self._viewer_ms}.items():
            rec.log(f"plots/timing_ms/{k}", rr.Scalars(float(v)))
        n = self._n_poses
        if self._gt is not None and 3 <= n <= len(self._gt):
            rmse = _ate_rmse(self._poses[:n, :3, 3], self._gt[:n, :3, 3])
            if rmse is not None:
                rec.log("plots/error/ate_m", rr.Scalars(rmse))

    def _log_classes(self) -> None:
        if self.classes.changed:
            self.rec.log("world", self.classes.context(), static=True)
            self.classes.changed = False

    def _guard(self, what: str, fn, *args):
        """Run an adapter; a module whose data does not look as expected is reported once, not fatal."""
        try:
            return fn(*args)
        except Exception as e:  # noqa: BLE001 - other modules' data must not stop the run
            if what not in self._warned:
                self._warned.add(what)
                log.warning("viewer: cannot read %s from the run (%s: %s); not shown", what, type(e).__name__, e)
            return None


def _ate_rmse(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> float | None:
    """ATE RMSE (metres) of positions (N, 3) after SE(3) Umeyama alignment, as ``slam.metrics.ate``
    (positions only, without building aligned poses); None while the points are degenerate."""
    try:
        R, t, _ = umeyama_alignment(est_xyz, gt_xyz, with_scale=False)
    except EvaluationError:
        return None
    return float(np.sqrt(np.mean(np.sum((est_xyz @ R.T + t - gt_xyz) ** 2, axis=1))))


def _object_dict(o: Any) -> dict:
    name = str(_field(o, "class_name", "class", "label", "name", default="object"))
    center = np.asarray(_field(o, "center_world", "center", "centre", default=np.zeros(3)), np.float64).reshape(3)
    size = np.asarray(_field(o, "size_m", "size", "extent", default=np.zeros(3)), np.float64).reshape(3)
    R = _field(o, "R_world_obj", "R", "rotation", default=None)
    R = np.eye(3) if R is None else np.asarray(R, np.float64).reshape(3, 3)
    score = _field(o, "score", "confidence")
    inst = _field(o, "instance_id", "id")
    label = name + (f" #{inst}" if inst is not None else "") + (f" {float(score):.2f}" if score is not None else "")
    return {"class_name": name, "center": center, "size": size, "R": R, "label": label}


def _pack_rgba(rgb: np.ndarray) -> np.ndarray:
    """(M, 3) uint8 -> (M,) uint32 0xRRGGBBAA, which rerun takes without per-point conversion."""
    c = np.asarray(rgb, np.uint32)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | np.uint32(255)


def _auto_frustum_depth(depth_m: np.ndarray | None) -> float:
    if depth_m is None:
        return 0.2
    d = np.asarray(depth_m)[::4, ::4]
    d = d[d > 0]
    return float(np.clip(0.05 * np.median(d), 0.03, 2.0)) if d.size else 0.1


def _quote(url: str) -> str:
    from urllib.parse import quote

    return quote(url, safe="")


# ----------------------------------------------------------------- command-line helpers
def has_display() -> bool:
    """A desktop to open a native viewer on: macOS, Windows, or X11 / Wayland."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_listening(port: int = DEFAULT_GRPC_PORT, host: str = "127.0.0.1") -> bool:
    """Whether something (a running rerun viewer) accepts connections on ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def build_viewer(viz: bool, rrd: Path | None, serve: bool, **options: Any) -> Viewer:
    """The viewer for the flags ``--viz``, ``--rrd FILE``, ``--serve`` (NullViewer when none is given).

    ``--viz`` connects to a viewer already listening on 127.0.0.1:9876, else spawns one when there is
    a display, else fails with a hint. ``--rrd`` alone records; with ``--viz`` or ``--serve`` it also
    records. ``--viz`` and ``--serve`` together serve (the web viewer works everywhere).
    ``options``: ``RerunViewer`` keyword options (``RerunViewerConfig`` fields, ports).
    """
    if serve:
        return RerunViewer("serve", also_rrd=rrd, **options)
    if viz:
        if viewer_listening(options.get("grpc_port", DEFAULT_GRPC_PORT)):
            return RerunViewer("connect", also_rrd=rrd, **options)
        if has_display():
            return RerunViewer("spawn", also_rrd=rrd, **options)
        raise ViewerError("--viz: no display and no rerun viewer on 127.0.0.1:9876; record with --rrd FILE "
                          "(open it later with `rerun FILE`) or use --serve and open the printed address")
    if rrd is not None:
        return RerunViewer("rrd", rrd_path=rrd, **options)
    return NullViewer()


def finish_viewer(viewer: Viewer, run_dir: Path | None = None) -> None:
    """After the run: link the recording into the results folder as ``recording.rrd``, then, in
    serve mode, keep serving until Ctrl-C."""
    path = getattr(viewer, "rrd_path", None)
    if run_dir is not None and path is not None and Path(path).is_file():
        link = Path(run_dir) / "recording.rrd"
        if Path(path).resolve() != link.resolve():
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(Path(path).resolve())
    wait = getattr(viewer, "wait", None)
    if wait is not None:
        wait()


# ----------------------------------------------------------------- re-opening a finished run
def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _rerun_cli() -> list[str]:
    return [sys.executable, "-m", "rerun"]


def view_results(result_dir: str | Path, serve: bool = False, rrd_out: str | Path | None = None, *,
                 wait: bool = True, web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT) -> Path | str | None:
    """Re-open a finished run: its ``recording.rrd`` when it has one, else a recording rebuilt from its files.

    Rebuilt from poses_tum.txt (every frame), gt_tum.txt, keyframes.csv, map_points.npz (xyz, rgb,
    point_id), semantic_points.npz (point_id, label, label_names), camera.json, timings.csv,
    loops.csv (query_kf, match_kf, status) and objects.json, those present; images are not part
    of a results folder.
    ``rrd_out``: write the recording there and return its path (nothing is shown). ``serve``: host
    it for the web viewer on 127.0.0.1 and return the web address (blocks until Ctrl-C when
    ``wait``). Otherwise a native viewer opens (needs a display).
    """
    d = Path(result_dir)
    if not (d / "poses_tum.txt").is_file():
        raise ViewerError(f"{d}: not a results folder (no poses_tum.txt)")
    recorded = d / "recording.rrd"
    if recorded.is_file() and rrd_out is None:
        if serve:
            web = f"http://127.0.0.1:{web_port}/?url={_quote(f'rerun+http://127.0.0.1:{grpc_port}/proxy')}"
            cmd = _rerun_cli() + ["--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port), "--web-viewer-port", str(web_port), str(recorded)]
            proc = subprocess.Popen(cmd)
            if wait:
                try:
                    proc.wait()
                except KeyboardInterrupt:
                    proc.terminate()
            return web
        if not has_display():
            raise ViewerError(f"{d}: no display for the native viewer; use --serve, or copy {recorded} and open it with `rerun`")
        subprocess.Popen(_rerun_cli() + [str(recorded)])
        return recorded

    if rrd_out is not None:
        viewer = RerunViewer("rrd", rrd_path=rrd_out, recording_name=d.name)
    elif serve:
        viewer = RerunViewer("serve", grpc_port=grpc_port, web_port=web_port, recording_name=d.name)
    elif has_display():
        viewer = RerunViewer("spawn", grpc_port=grpc_port, recording_name=d.name)
    else:
        raise ViewerError(f"{d}: no display for the native viewer; use --serve, or --rrd FILE to write a recording")
    try:
        _log_results_folder(viewer, d)
    except SemslamError:
        raise
    except (KeyError, ValueError, TypeError, IndexError, OSError, EOFError, zipfile.BadZipFile) as e:
        # A damaged or foreign file (a hand-edited CSV, a truncated npz): say which folder, not where in the code.
        raise ViewerError(f"{d}: cannot rebuild the recording from its files ({type(e).__name__}: {e}); "
                          "expected the files of a semslam run") from None
    viewer.rec.flush(timeout_sec=60.0)
    if viewer.mode == "serve":
        url = viewer.web_url
        if wait:
            viewer.wait()
        return url
    viewer.close()
    return Path(rrd_out) if rrd_out is not None else None


def _log_results_folder(viewer: RerunViewer, d: Path) -> None:
    """Everything a results folder holds, as one recording: final state static, the camera over time."""
    t_est, poses = read_tum(d / "poses_tum.txt")
    gt = read_tum(d / "gt_tum.txt")[1] if (d / "gt_tum.txt").is_file() else None
    rec = viewer._open(gt is not None)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
    viewer._log_classes()

    kfs = _read_csv(d / "keyframes.csv") if (d / "keyframes.csv").is_file() else []
    kf_pose = {}
    for r in kfs:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([float(r[k]) for k in ("qx", "qy", "qz", "qw")]).as_matrix()
        T[:3, 3] = [float(r[k]) for k in ("tx", "ty", "tz")]
        kf_pose[int(r["kf_id"])] = T

    xyz = rgb = ids = None
    if (d / "map_points.npz").is_file():
        with np.load(d / "map_points.npz", allow_pickle=False) as z:
            xyz, rgb = z["xyz"], z["rgb"] if "rgb" in z else None
            point_id = z["point_id"] if "point_id" in z else None
        # Labels: semantic_points.npz (point_id, label into label_names; 0 = background).
        if point_id is not None and (d / "semantic_points.npz").is_file():
            with np.load(d / "semantic_points.npz", allow_pickle=False) as z:
                pid, lab, names = z["point_id"], z["label"].astype(np.int64), [str(n) for n in z["label_names"]]
            lut = viewer.classes.lut(names)
            order = np.argsort(point_id)
            pos = np.clip(np.searchsorted(point_id, pid, sorter=order), 0, len(point_id) - 1)
            hit = point_id[order[pos]] == pid
            ids = np.zeros(len(xyz), np.uint16)
            ids[order[pos[hit]]] = lut[np.clip(lab[hit] + 1, 0, len(names))]

    # Frustum size from the map: 5 % of the median distance of points to their keyframe.
    depth = 0.1
    if xyz is not None and len(xyz) and kf_pose:
        with np.load(d / "map_points.npz", allow_pickle=False) as z:
            ref = z["ref_kf"].astype(np.int64) if "ref_kf" in z else None
        if ref is not None:
            centre = np.full((max(max(kf_pose), int(ref.max(initial=0))) + 1, 3), np.nan)
            for k, T in kf_pose.items():
                centre[k] = T[:3, 3]
            dist = np.linalg.norm(xyz - centre[np.clip(ref, 0, None)], axis=1)
            dist = dist[(ref >= 0) & np.isfinite(dist)]
            if dist.size:
                depth = float(np.clip(0.05 * np.median(dist), 0.03, 2.0))
    cam = json.loads((d / "camera.json").read_text()) if (d / "camera.json").is_file() else {}
    K = np.asarray(cam.get("K", [[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.float64)
    strips = _frustum_strips(K, int(cam.get("width", 640)), int(cam.get("height", 480)), depth)

    if gt is not None and len(gt):
        viewer.log_trajectory("world/trajectory/gt", (np.linalg.inv(gt[0]) @ gt)[:, :3, 3], _GT_RGB, static=True)
    viewer.log_trajectory("world/trajectory/estimated", poses[:, :3, 3], _TRAJ_RGB, static=True)
    for k, T in kf_pose.items():
        rec.log(f"world/keyframes/{k}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        rec.log(f"world/keyframes/{k}", rr.LineStrips3D(strips, colors=_KF_RGB, radii=rr.Radius.ui_points(1.0)), static=True)
    if xyz is not None:
        viewer.log_map(xyz, rgb, ids, static=True)
    if (d / "loops.csv").is_file():
        loops = [(int(r["query_kf"]), int(r["match_kf"]), r.get("status", "").lower() == "accepted") for r in _read_csv(d / "loops.csv")]
        viewer.log_loops(loops, {k: T[:3, 3] for k, T in kf_pose.items()}, static=True)
    if (d / "objects.json").is_file():
        objs = json.loads((d / "objects.json").read_text())
        objs = objs.get("objects", objs) if isinstance(objs, dict) else objs
        viewer.log_objects([_object_dict(o) for o in objs], static=True)

    # The camera and the plots over time.
    rows = _read_csv(d / "timings.csv") if (d / "timings.csv").is_file() else []
    index = [int(r["frame_index"]) for r in rows] if len(rows) == len(poses) else list(range(len(poses)))
    rec.log("world/camera", rr.TransformAxes3D(axis_length=depth), static=True)
    rec.log("world/camera", rr.LineStrips3D(strips, colors=_CAMERA_RGB, radii=rr.Radius.ui_points(1.5)), static=True)
    for i, (fi, t, T) in enumerate(zip(index, t_est, poses)):
        viewer._set_time(fi, t)
        viewer._log_camera(T)
        if rows and len(rows) == len(poses):
            r = rows[i]
            rec.log("plots/tracking/inliers", rr.Scalars(float(r["n_inliers"])))
            rec.log("plots/tracking/matches", rr.Scalars(float(r["n_matches"])))
            for k, v in r.items():
                if k.endswith("_ms") and v:
                    rec.log(f"plots/timing_ms/{k[:-3]}", rr.Scalars(float(v)))
        if gt is not None and 3 <= i + 1 <= len(gt):
            rmse = _ate_rmse(poses[:i + 1, :3, 3], gt[:i + 1, :3, 3])
            if rmse is not None:
                rec.log("plots/error/ate_m", rr.Scalars(rmse))
        viewer.n_frames_logged += 1
