"""The semantic point map: multi-view label fusion over the SLAM map points, and object instances.

On every keyframe (``on_keyframe``, a ``SlamSystem`` keyframe listener) the detector runs on the
image, and each map point the keyframe observes (``kf.point_ids >= 0``, at its keypoint pixel)
gathers evidence:

1. **Depth gate.** For each detection, the dominant depth of the box is the mode of a
   centre-weighted kernel density of the log-depths of the keypoints inside it; a point inside
   the box takes the detection's class evidence only if its depth lies within a band around that
   depth (``depth_band_rel`` of the depth, widened to ``depth_band_extent`` times the metric width
   the box implies). Background seen through the box, and occluders in front of it, fail the gate.
2. **Soft evidence.** Per point and class the map keeps a log-evidence sum (nats), a naive-Bayes /
   log-odds fusion over keyframes: a gated detection adds ``detection_nats * score * w`` to its
   class (``w`` falls from 1 at the box centre to ``edge_weight`` at its border); a point seen
   outside every detection, or rejected by the depth gate, adds ``background_nats`` to background.
   Low-scoring detections are kept: they move a point a little, many of them a lot, and one wrong
   detection among several right ones does not flip a label.
3. **Posterior.** ``softmax(prior + evidence)`` over [background, classes...]; a point's label is
   the argmax (0 = background = unlabelled) and its confidence that probability.

Labelled points form object instances (``maps.objects``). The map holds a reference to the
frontend's ``MapPoints`` so instances and exports always use the current (corrected) positions.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from maps.object_pose import ObjectPose, load_model_points, register_to_model
from maps.objects import ObjectInstance, ObjectMap, ObjectsConfig, estimate_floor, estimate_up
from slam.detection import Detections, Detector, detect_frame
from slam.files import atomic_savez, atomic_write_text
from slam.frontend import Keyframe, MapPoints
from slam.geometry import inv_se3, transform
from slam.map import grow_views
from slam.labels import BACKGROUND, canonical_name, resolve_classes
from slam.types import Camera, Frame

log = logging.getLogger(__name__)


class SemanticConfig(BaseModel):
    """Label fusion and object instances."""

    model_config = ConfigDict(extra="forbid")

    classes: list[str] | str | None = None
    """Label space: class names or presets (``coco``, ``voc``, ``indoor5``); None = the detector's classes."""
    score_floor: float = Field(0.05, ge=0, le=1)
    """Detections scoring below this are ignored; those above are soft evidence weighted by score."""
    detection_nats: float = Field(4.0, gt=0)
    """Log-evidence a detection of score 1 gives its class, at the box centre."""
    edge_weight: float = Field(0.4, ge=0, le=1)
    """Weight of a detection's evidence at the border of its box (1 at the centre)."""
    background_nats: float = Field(1.0, ge=0)
    """Log-evidence for background each time a point is seen outside every detection."""
    depth_rejected_nats: float = Field(1.0, ge=0)
    """Log-evidence for background when a point inside a box fails the depth gate."""
    background_prior_nats: float = Field(1.5, ge=0)
    """Prior log-odds of background against any one class."""
    depth_kde_rel: float = Field(0.05, gt=0)
    """Bandwidth of the box's depth density, in log-depth (relative depth)."""
    depth_band_rel: float = Field(0.12, gt=0)
    """Half-width of the depth gate relative to the dominant depth."""
    depth_band_extent: float = Field(0.4, ge=0)
    """The gate widens to this times the object's metric size implied by the box (its short side, or
    the side the image border does not cut)."""
    min_box_points: int = Field(4, ge=1)
    """A detection with fewer keypoints with depth inside gives no evidence."""
    min_cut_width: float = Field(0.12, ge=0, lt=1)
    """A detection cut by the left or right image border and narrower than this fraction of the image
    width gives no evidence (neither class nor background): such a sliver of an object is mostly
    the background beside it, which then dominates the box's depth."""
    objects: ObjectsConfig = ObjectsConfig()
    """Instance clustering."""
    object_models: dict[str, str] = Field(default_factory=dict)
    """Class name -> model point cloud (PLY/PCD, metres, model frame): instances of the class get a
    6-DoF pose by ICP to it in ``objects.json`` (``maps.object_pose``; seed 003's second stage)."""
    model_max_corr_m: float = Field(0.02, gt=0)
    """ICP correspondence distance of the final stage, and the fitness radius."""


class SemanticMap:
    """Per-point class evidence fused over keyframes, and the object instances it implies.

    Attributes for the viewer and the run loop: ``detections_by_kf`` {keyframe id: Detections},
    ``label_names`` (C + 1) with ``label_names[0] == "background"``, ``point_labels`` (M,) int64,
    ``point_confidence`` (M,) float32, ``objects`` list of ``ObjectInstance``, ``timings_ms``
    {"detect": [...], "fusion": [...]} per keyframe.
    """

    def __init__(self, cfg: SemanticConfig, detector: Detector | None, camera: Camera, map_points: MapPoints | None = None):
        self.cfg, self.detector, self.camera = cfg, detector, camera
        self.map_points = map_points
        self.keyframes: list[Keyframe] | None = None
        classes = resolve_classes(cfg.classes)
        if classes is None:
            if detector is None:
                raise ValueError("SemanticMap: give cfg.classes when there is no detector")
            classes = [canonical_name(n) for n in detector.class_names]
        self.label_names: list[str] = [BACKGROUND, *classes]
        self._label_of = {n: i for i, n in enumerate(self.label_names)}
        self._prior = np.zeros(len(self.label_names), np.float32)
        self._prior[0] = cfg.background_prior_nats
        self._evidence = np.zeros((0, len(self.label_names)), np.float32)
        self.n_seen = np.zeros(0, np.int32)
        """(M,) keyframes that observed each point."""
        self.n_in_box = np.zeros(0, np.int32)
        """(M,) keyframes in which the point fell inside a detection box."""
        self.n_gated = np.zeros(0, np.int32)
        """(M,) keyframes in which it passed a detection's depth gate."""
        self.detections_by_kf: dict[int, Detections] = {}
        self._obs_point: list[np.ndarray] = []
        self._obs_det: list[np.ndarray] = []
        self._det_kf: list[int] = []
        self._det_label: list[int] = []
        self._det_score: list[float] = []
        self._det_cut: list[tuple[bool, bool]] = []  # (bottom, top) image border cuts each detection
        self._objects = ObjectMap(cfg.objects)
        self._dirty = False
        self._version = 0
        self._objects_cache: tuple | None = None
        self.timings_ms: dict[str, list[float]] = {"detect": [], "fusion": []}

    # ----------------------------------------------------------------- wiring
    def attach(self, system) -> "SemanticMap":
        """Listen to ``system``'s keyframes and read its map points and keyframes (a ``SlamSystem``)."""
        self.map_points = system.frontend.map
        self.keyframes = system.frontend.keyframes
        system.add_keyframe_listener(self.on_keyframe, prepare=self.detect)
        return self

    @property
    def source(self) -> str:
        return getattr(self.detector, "name", "none")

    @property
    def is_oracle(self) -> bool:
        return bool(getattr(self.detector, "is_oracle", False))

    # ----------------------------------------------------------------- per keyframe
    def on_keyframe(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None = None,
                    dets: Detections | None = None) -> None:
        """Detect on the keyframe's image (unless ``dets`` has them) and fuse the evidence into its observed map points."""
        self.add_detections(kf, self.detect(kf, frame) if dets is None else dets)

    def detect(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None = None) -> Detections:
        """The detector on the keyframe's image: the part that needs no map (a concurrent system runs it
        without the map lock)."""
        t0 = time.perf_counter()
        dets = detect_frame(self.detector, frame) if self.detector is not None else Detections.empty(self.label_names[1:])
        self.timings_ms["detect"].append((time.perf_counter() - t0) * 1000.0)
        return dets

    def add_detections(self, kf: Keyframe, dets: Detections) -> None:
        """Fuse ``dets`` (on the keyframe's image) into the points ``kf`` observes."""
        t0 = time.perf_counter()
        cfg = self.cfg
        dets = dets.filtered(cfg.score_floor)
        labels = np.array([self._label_of.get(canonical_name(n), -1) for n in dets.names], np.int64)
        dets = dets.select(labels >= 0)
        labels = labels[labels >= 0]
        self.detections_by_kf[kf.id] = dets
        n_map = len(self.map_points) if self.map_points is not None else int(kf.point_ids.max(initial=-1)) + 1
        self._grow(n_map)

        feats = kf.features
        obs = np.nonzero(kf.point_ids >= 0)[0]
        pid = kf.point_ids[obs]
        uv = feats.uv_raw[obs].astype(np.float64)
        z = feats.depth_m[obs].astype(np.float64)
        if self.map_points is not None and np.any(z <= 0):
            # Points matched without a depth measurement: their depth from the map.
            miss = z <= 0
            z[miss] = transform(inv_se3(kf.T_world_cam), self.map_points.xyz[pid[miss]])[:, 2]
        self.n_seen[pid] += 1

        class_ev = np.zeros(len(pid), bool)
        rejected = np.zeros(len(pid), bool)
        in_box_any = np.zeros(len(pid), bool)
        # The depth of every keypoint that has one: measured, else its map point's (monocular).
        kz = feats.depth_m.astype(np.float64).copy()
        kz[obs] = np.where(kz[obs] > 0, kz[obs], z)
        has_d = kz > 0
        all_uv, all_z = feats.uv_raw[has_d].astype(np.float64), kz[has_d]
        for j in range(len(dets)):
            box, lab, s = dets.boxes_xyxy[j].astype(np.float64), int(labels[j]), float(dets.scores[j])
            inside = _inside(uv, box, None if dets.masks is None else dets.masks[j])
            in_box_any |= inside
            cut = _border_cut(box, self.camera)
            if _border_sliver(box, cut, self.camera.width, cfg.min_cut_width):
                continue
            z0 = _dominant_depth(all_uv, all_z, box, cfg.depth_kde_rel, cfg.min_box_points)
            if z0 is None or not inside.any():
                continue
            half = max(cfg.depth_band_rel * z0, cfg.depth_band_extent * _size_px(box, cut) * z0 / self.camera.fx)
            gate = inside & (z > 0) & (np.abs(z - z0) <= half)
            rejected |= inside & ~gate
            idx = np.nonzero(gate)[0]
            if len(idx) == 0:
                continue
            w = _centrality(uv[idx], box, cfg.edge_weight)
            np.add.at(self._evidence, (pid[idx], lab), (cfg.detection_nats * s * w).astype(np.float32))
            class_ev[idx] = True
            uid = len(self._det_kf)
            self._det_kf.append(kf.id)
            self._det_label.append(lab)
            self._det_score.append(s)
            self._det_cut.append((cut[3], cut[2]))
            self._obs_point.append(pid[idx])
            self._obs_det.append(np.full(len(idx), uid, np.int64))
        self.n_in_box[pid[in_box_any]] += 1
        self.n_gated[pid[class_ev]] += 1
        # Background evidence: seen outside every detection, or failed every gate it met.
        bg_seen = ~in_box_any
        bg_rej = rejected & ~class_ev
        self._evidence[pid[bg_seen], 0] += cfg.background_nats
        self._evidence[pid[bg_rej], 0] += cfg.depth_rejected_nats
        self._dirty = True
        self._version += 1
        self.timings_ms["fusion"].append((time.perf_counter() - t0) * 1000.0)

    def on_correction(self) -> None:
        """Poses were corrected: recluster from the moved points when next asked (boxes always use current positions)."""
        self._dirty = True
        self._version += 1

    # ----------------------------------------------------------------- queries
    def _grow(self, n: int) -> None:
        """Cover points up to ``n``: the per-point arrays are views of buffers that grow by doubling,
        so a keyframe costs its own points, not a copy of the whole map (that copy made this
        listener's time under the map lock grow from 6.5 to 36.5 ms per keyframe over 300 keyframes)."""
        if n <= len(self._evidence):
            return
        grow_views(self, ("_evidence", "n_seen", "n_in_box", "n_gated"), n)

    def class_probabilities(self, point_ids: np.ndarray | None = None) -> np.ndarray:
        """(N, C + 1) float32 fused class probabilities (column 0 = background) of ``point_ids`` (all when None)."""
        e = self._evidence if point_ids is None else self._evidence[point_ids]
        e = e + self._prior
        e = e - e.max(axis=1, keepdims=True)
        p = np.exp(e)
        return (p / p.sum(axis=1, keepdims=True)).astype(np.float32)

    @property
    def point_labels(self) -> np.ndarray:
        """(M,) int64 label index of every map point (0 = background/unlabelled); see ``label_names``."""
        return np.argmax(self._evidence + self._prior, axis=1).astype(np.int64)

    @property
    def point_confidence(self) -> np.ndarray:
        """(M,) float32 probability of each point's label."""
        p = self.class_probabilities()
        return p[np.arange(len(p)), np.argmax(p, axis=1)] if len(p) else np.zeros(0, np.float32)

    def _usable(self) -> np.ndarray:
        n = len(self._evidence)
        if self.map_points is None:
            return np.zeros(n, bool)
        return self.map_points.alive[:n].copy()

    def _obs_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self._obs_point:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(self._obs_point), np.concatenate(self._obs_det)

    @property
    def objects(self) -> list[ObjectInstance]:
        """Current object instances, boxes from the current point positions.

        Cached until the labels, the keyframes (local BA moves points at each) or a correction
        change: the writer, the viewer and the summary ask for them many times per keyframe.
        """
        if self.map_points is None:
            return []
        key = (self._version, len(self.keyframes or ()), len(self._evidence))
        if self._objects_cache is not None and self._objects_cache[0] == key:
            return self._objects_cache[1]
        out = self._compute_objects()
        self._objects_cache = (key, out)
        return out

    def _compute_objects(self) -> list[ObjectInstance]:
        self._recluster()
        xyz = self.map_points.xyz[: len(self._evidence)]
        background = xyz[self._usable() & (self.point_labels == 0)]
        up, floor = self.up_axis(), None
        if up is not None and self.keyframes:
            plane = estimate_floor(background, up, np.array([kf.T_world_cam[:3, 3] for kf in self.keyframes]) @ up)
            if plane is not None:
                floor = plane[1]
                if self.cfg.objects.upright_axis is None:
                    up = plane[0]  # the floor's normal corrects the cameras' mean up (tilted by a pitched camera)
        return self._objects.instances(xyz, self._probs_of, self._det_info, up, background, floor)

    def _recluster(self) -> None:
        """Redo the instance clustering when labels or point positions changed since the last one."""
        if self._dirty and self.map_points is not None:
            obs_p, obs_d = self._obs_arrays()
            self._objects.recluster(self.map_points.xyz[: len(self._evidence)], self.point_labels, self.label_names,
                                    self._usable(), obs_p, obs_d,
                                    np.asarray(self._det_label, np.int64), np.asarray(self._det_kf, np.int64))
            self._dirty = False

    def up_axis(self) -> np.ndarray | None:
        """World up (3,) for upright boxes: configured, else estimated from the keyframes' cameras, else None."""
        oc = self.cfg.objects
        if oc.upright_axis is not None:
            return np.asarray(oc.upright_axis, np.float64) / np.linalg.norm(oc.upright_axis)
        if oc.upright_from_cameras and self.keyframes:
            return estimate_up(np.array([kf.T_world_cam[:3, :3] for kf in self.keyframes]))
        return None

    def point_instances(self) -> np.ndarray:
        """(M,) int64 instance id of every map point, -1 for none."""
        self._recluster()
        return self._objects.point_instance(len(self._evidence))

    def _n_objects(self) -> int:
        self._recluster()
        return len(self._objects.instance_ids) if self.map_points is not None else 0

    def _probs_of(self, pts: np.ndarray, name: str) -> np.ndarray:
        return self.class_probabilities(pts)[:, self._label_of[name]]

    def _det_info(self, pts: np.ndarray, name: str) -> tuple[float, list[int], bool, bool]:
        """Mean score, keyframe ids, and whether every detection was cut at the bottom / the top of
        the image, over the detections of ``name`` that contain points ``pts``."""
        obs_p, obs_d = self._obs_arrays()
        lab = self._label_of[name]
        det_label = np.asarray(self._det_label, np.int64)
        sel = np.isin(obs_p, pts) & (det_label[obs_d] == lab) if len(obs_p) else np.zeros(0, bool)
        dets = np.unique(obs_d[sel])
        if len(dets) == 0:
            return 0.0, [], False, False
        scores = np.asarray(self._det_score)[dets]
        cut = np.asarray(self._det_cut, bool).reshape(-1, 2)[dets]
        return float(scores.mean()), sorted({int(self._det_kf[d]) for d in dets}), bool(cut[:, 0].all()), bool(cut[:, 1].all())

    def object_poses(self, objects: list[ObjectInstance] | None = None,
                     models: dict[str, np.ndarray] | None = None) -> dict[int, ObjectPose]:
        """{instance id: pose} of the instances whose class has a model (``models`` {class: (M, 3)
        points}, default: ``cfg.object_models`` loaded from disk), by ICP to the model."""
        if models is None:
            models = {canonical_name(c): load_model_points(p) for c, p in self.cfg.object_models.items()}
        objects = self.objects if objects is None else objects
        xyz = self.map_points.xyz
        return {o.instance_id: register_to_model(xyz[o.point_ids], models[o.class_name], o.center_world, o.R_world_obj,
                                                 self.cfg.model_max_corr_m, o.class_name)
                for o in objects if o.class_name in models}

    def summary(self) -> dict:
        """Counts for logs and metrics: labelled points per class, objects, fusion cost."""
        usable = self._usable()
        labels = self.point_labels[usable]
        per_class = {self.label_names[c]: int(n) for c, n in zip(*np.unique(labels[labels > 0], return_counts=True))}
        t = self.timings_ms
        return {
            "detector": self.source,
            "oracle": self.is_oracle,
            "keyframes": len(self.detections_by_kf),
            "detections": int(sum(len(d) for d in self.detections_by_kf.values())),
            "labelled_points": per_class,
            "objects": self._n_objects(),
            "detect_ms_per_kf": float(np.mean(t["detect"])) if t["detect"] else 0.0,
            "fusion_ms_per_kf": float(np.mean(t["fusion"])) if t["fusion"] else 0.0,
        }

    # ----------------------------------------------------------------- saving and loading
    def state(self) -> tuple[dict[str, np.ndarray], dict]:
        """The fused evidence and the detection records behind the objects, for a saved map
        (``maps.map_file``): arrays evidence (M, C + 1) float32 nats, n_seen / n_in_box / n_gated
        (M,) int32, obs_point / obs_det (O,) int64 (point inside detection), det_kf / det_label
        (D,) int64, det_score (D,) float32, det_cut (D, 2) bool; and JSON: label_names, the
        detections per keyframe."""
        obs_p, obs_d = self._obs_arrays()
        arrays = {"evidence": self._evidence, "n_seen": self.n_seen, "n_in_box": self.n_in_box, "n_gated": self.n_gated,
                  "obs_point": obs_p, "obs_det": obs_d, "det_kf": np.asarray(self._det_kf, np.int64),
                  "det_label": np.asarray(self._det_label, np.int64), "det_score": np.asarray(self._det_score, np.float32),
                  "det_cut": np.asarray(self._det_cut, bool).reshape(-1, 2)}
        meta = {"label_names": self.label_names, "detector": self.source,
                "detections": {str(k): v.to_json() for k, v in self.detections_by_kf.items()}}
        return arrays, meta

    def load_state(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        """Take over a saved ``state``; new keyframes keep fusing into it. The label spaces must agree."""
        if list(meta["label_names"]) != self.label_names:
            raise ValueError(f"the map's labels ({', '.join(meta['label_names'][1:6])}, ...) are not this run's "
                             f"({', '.join(self.label_names[1:6])}, ...)")
        self._evidence = np.asarray(arrays["evidence"], np.float32).reshape(-1, len(self.label_names))
        for name in ("n_seen", "n_in_box", "n_gated"):
            setattr(self, name, np.asarray(arrays[name], np.int32))
        self._obs_point, self._obs_det = [np.asarray(arrays["obs_point"], np.int64)], [np.asarray(arrays["obs_det"], np.int64)]
        self._det_kf = arrays["det_kf"].tolist()
        self._det_label = arrays["det_label"].tolist()
        self._det_score = arrays["det_score"].tolist()
        self._det_cut = [tuple(c) for c in arrays["det_cut"].tolist()]
        names = self.label_names[1:]
        index = {n: i for i, n in enumerate(names)}
        for k, dets in meta["detections"].items():
            self.detections_by_kf[int(k)] = Detections(
                np.array([d["box_xyxy"] for d in dets], np.float32).reshape(-1, 4),
                np.array([index[d["class"]] for d in dets], np.int64), np.array([d["score"] for d in dets], np.float32),
                names, source=meta.get("detector", ""))
        self._dirty = True
        self._version += 1

    # ----------------------------------------------------------------- output
    def write(self, result_dir: str | Path) -> None:
        """Write ``semantic_points.npz``, ``objects.json``, ``detections.json``, ``camera.json`` and,
        when attached to a system, ``observations.npz`` into the results folder (atomically)."""
        d = Path(result_dir)
        usable = np.nonzero(self._usable())[0] if self.map_points is not None else np.arange(len(self._evidence))
        probs = self.class_probabilities(usable)
        labels = np.argmax(probs, axis=1).astype(np.int32)
        inst = self.point_instances()[usable] if len(usable) else np.zeros(0, np.int64)
        _atomic_npz(d / "semantic_points.npz", point_id=usable.astype(np.int64), label=labels,
                    confidence=probs[np.arange(len(usable)), labels].astype(np.float32), instance=inst.astype(np.int32),
                    probs=probs.astype(np.float16), label_names=np.array(self.label_names),
                    n_seen=self.n_seen[usable], n_in_box=self.n_in_box[usable], n_gated=self.n_gated[usable])
        meta = {"detector": self.source, "oracle": self.is_oracle, "label_names": self.label_names}
        if self.is_oracle:
            meta["note"] = "labels come from the synthetic scene's ground-truth boxes (oracle stand-in), not from a detector"
        objects = self.objects
        records = [o.to_json() for o in objects]
        if self.cfg.object_models:
            poses = self.object_poses(objects)
            for rec, o in zip(records, objects):
                if o.instance_id in poses:
                    rec["model_pose"] = poses[o.instance_id].to_json()
        _atomic_text(d / "objects.json", json.dumps({**meta, "objects": records}, indent=1))
        _atomic_text(d / "detections.json", json.dumps({**meta, "keyframes": {str(k): v.to_json() for k, v in self.detections_by_kf.items()}}))
        write_camera(self.camera, d)
        if self.keyframes is not None:
            write_observations(self.keyframes, d)


def write_observations(keyframes: list[Keyframe], result_dir: str | Path, camera: Camera | None = None) -> Path:
    """Write ``observations.npz``: one row per (keyframe, map point) observation.

    kf_id (P,) int64, point_id (P,) int64, u, v (P,) float64 undistorted pixels (``features.uv``).
    With ``camera`` also writes ``camera.json``. Returns the npz path.
    """
    d = Path(result_dir)
    rows = [(np.full(int((kf.point_ids >= 0).sum()), kf.id, np.int64), kf.point_ids[kf.point_ids >= 0], kf.features.uv[kf.point_ids >= 0])
            for kf in keyframes]
    kf_id = np.concatenate([r[0] for r in rows]) if rows else np.zeros(0, np.int64)
    pid = np.concatenate([r[1] for r in rows]).astype(np.int64) if rows else np.zeros(0, np.int64)
    uv = np.concatenate([r[2] for r in rows]) if rows else np.zeros((0, 2))
    path = d / "observations.npz"
    _atomic_npz(path, kf_id=kf_id, point_id=pid, u=uv[:, 0].astype(np.float64), v=uv[:, 1].astype(np.float64))
    if camera is not None:
        write_camera(camera, d)
    return path


def write_camera(camera: Camera, result_dir: str | Path) -> Path:
    """Write ``camera.json`` (K, width, height, dist, baseline_m) for exports that need intrinsics."""
    path = Path(result_dir) / "camera.json"
    _atomic_text(path, json.dumps({"K": camera.K.tolist(), "width": camera.width, "height": camera.height,
                                   "dist": np.asarray(camera.dist).tolist(), "baseline_m": camera.baseline_m}))
    return path


def _inside(uv: np.ndarray, box: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """(N,) bool: pixels uv (N, 2) inside box [x0, y0, x1, y1) (and on ``mask`` (H, W) when given)."""
    ok = (uv[:, 0] >= box[0]) & (uv[:, 0] < box[2]) & (uv[:, 1] >= box[1]) & (uv[:, 1] < box[3])
    if mask is not None and ok.any():
        h, w = mask.shape
        ui = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
        vi = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
        ok &= mask[vi, ui]
    return ok


def _border_cut(box: np.ndarray, camera: Camera, margin: float = 0.02) -> tuple[bool, bool, bool, bool]:
    """Whether ``box`` (xyxy pixels) reaches the (left, right, top, bottom) image border, within
    ``margin`` of the image size (detectors' boxes of cut objects stop a few pixels short)."""
    mx, my = max(1.0, margin * camera.width), max(1.0, margin * camera.height)
    return (bool(box[0] <= mx), bool(box[2] >= camera.width - 1 - mx),
            bool(box[1] <= my), bool(box[3] >= camera.height - 1 - my))


def _size_px(box: np.ndarray, cut: tuple[bool, bool, bool, bool]) -> float:
    """The object's size in pixels implied by ``box`` (xyxy) with border cuts ``cut`` (``_border_cut``):
    its short side, or, when the border cuts one dimension (a crate cut by the lower border), the other one."""
    w, h = box[2] - box[0], box[3] - box[1]
    left, right, top, bottom = cut
    cut_x, cut_y = left or right, top or bottom
    if cut_y and not cut_x:
        return float(w)
    if cut_x and not cut_y:
        return float(h)
    return float(min(w, h) if not cut_x else max(w, h))


def _border_sliver(box: np.ndarray, cut: tuple[bool, bool, bool, bool], width: int, min_width: float) -> bool:
    """True when ``box`` (xyxy pixels, border cuts ``cut``) reaches the left or right image border and
    is narrower than ``min_width`` of the image ``width``."""
    return bool((cut[0] or cut[1]) and box[2] - box[0] < min_width * width)


def _centrality(uv: np.ndarray, box: np.ndarray, edge_weight: float) -> np.ndarray:
    """(N,) weights: 1 at the box centre, ``edge_weight`` on its border (separable parabola)."""
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    hx, hy = max((box[2] - box[0]) / 2, 1e-6), max((box[3] - box[1]) / 2, 1e-6)
    c = np.clip(1 - ((uv[:, 0] - cx) / hx) ** 2, 0, 1) * np.clip(1 - ((uv[:, 1] - cy) / hy) ** 2, 0, 1)
    return edge_weight + (1 - edge_weight) * c


def _dominant_depth(uv: np.ndarray, z: np.ndarray, box: np.ndarray, bandwidth: float, min_points: int,
                    max_samples: int = 400) -> float | None:
    """Mode of the centre-weighted density of log-depth of the keypoints (uv (N, 2), z (N,) metres)
    inside ``box``; None when fewer than ``min_points`` fall inside."""
    inside = _inside(uv, box, None) & (z > 0)
    if inside.sum() < min_points:
        return None
    lz = np.log(z[inside])
    w = _centrality(uv[inside], box, 0.05)
    if len(lz) > max_samples:
        keep = np.random.default_rng(0).choice(len(lz), max_samples, replace=False)
        lz, w = lz[keep], w[keep]
    dens = (w[None, :] * np.exp(-0.5 * ((lz[:, None] - lz[None, :]) / bandwidth) ** 2)).sum(axis=1)
    m = lz[np.argmax(dens)]
    near = np.abs(lz - m) < bandwidth
    return float(np.exp(np.average(lz[near], weights=w[near])))


def _atomic_npz(path: Path, **arrays) -> None:
    atomic_savez(path, **arrays)


def _atomic_text(path: Path, text: str) -> None:
    atomic_write_text(path, text)
