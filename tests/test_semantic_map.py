"""Label fusion, object instances and the semantic map on the synthetic loop (oracle detector)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from maps.objects import ObjectMap, ObjectsConfig, estimate_up, oriented_box
from maps.oracle import OracleDetector
from maps.semantic_map import SemanticConfig, SemanticMap
from slam.detection import Detections
from slam.features import Features
from slam.frontend import Keyframe, MapPoints
from slam.geometry import transform
from slam.types import Camera

CLASSES = ["cat", "dog"]
CAM = Camera(np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]]), 320, 240)


def _scene():
    """Map points: 40 on an object at 2 m in the middle of the box [100, 220] x [60, 180], 40 on a
    wall at 5 m seen through the box around it, 40 on the wall outside the box.
    Returns (MapPoints, uv (120, 2), depth (120,), kind)."""
    rng = np.random.default_rng(0)
    uv_obj = np.column_stack([rng.uniform(125, 195, 40), rng.uniform(85, 155, 40)])
    ring = rng.uniform(0, 2 * np.pi, 40)
    uv_through = np.column_stack([160 + 52 * np.cos(ring), 120 + 52 * np.sin(ring)])
    uv_in = np.vstack([uv_obj, uv_through])
    uv_out = np.column_stack([rng.uniform(0, 90, 40), rng.uniform(0, 240, 40)])
    uv = np.vstack([uv_in, uv_out])
    z = np.concatenate([np.full(40, 2.0) + rng.normal(0, 0.02, 40), np.full(80, 5.0)])
    kind = np.array(["object"] * 40 + ["through"] * 40 + ["outside"] * 40)
    xyz = np.column_stack([(uv[:, 0] - 160) / 200 * z, (uv[:, 1] - 120) / 200 * z, z])
    mp = MapPoints()
    mp.add(xyz, np.zeros((120, 32), np.uint8), np.ones(120), 0, np.zeros((120, 3), np.uint8))
    return mp, uv, z, kind


def _keyframe(kf_id: int, uv: np.ndarray, z: np.ndarray) -> Keyframe:
    feats = Features(uv=uv, uv_raw=uv.astype(np.float32), octave=np.zeros(len(uv), np.int32),
                     desc=np.zeros((len(uv), 32), np.uint8), depth_m=z.astype(np.float32),
                     xyz_cam=np.column_stack([uv, z]))
    return Keyframe(kf_id, kf_id, 0.0, np.eye(4), feats, np.arange(len(uv), dtype=np.int64))


def _dets(name: str, score: float = 0.9) -> Detections:
    return Detections(np.array([[100, 60, 220, 180]], np.float32), [CLASSES.index(name)], [score], CLASSES)


def _semantic(mp) -> SemanticMap:
    return SemanticMap(SemanticConfig(classes=CLASSES), None, CAM, map_points=mp)


def test_depth_gate_rejects_background_seen_through_a_box():
    mp, uv, z, kind = _scene()
    sem = _semantic(mp)
    for k in range(3):
        sem.add_detections(_keyframe(k, uv, z), _dets("cat"))
    lab = sem.point_labels
    assert sem.label_names == ["background", "cat", "dog"]
    assert np.all(lab[kind == "object"] == 1)
    assert np.all(lab[kind == "through"] == 0), "wall points behind the box must stay unlabelled"
    assert np.all(lab[kind == "outside"] == 0)
    assert np.all(sem.n_in_box[kind == "through"] == 3) and np.all(sem.n_gated[kind == "through"] == 0)
    p = sem.class_probabilities()
    assert np.allclose(p.sum(axis=1), 1, atol=1e-5)
    assert p[kind == "through", 0].min() > 0.9 and p[kind == "object", 1].min() > 0.9


def test_soft_fusion_recovers_from_one_wrong_detection():
    mp, uv, z, kind = _scene()
    obj = kind == "object"
    sem = _semantic(mp)
    sem.add_detections(_keyframe(0, uv, z), _dets("dog"))  # the first (and most recent-looking) call is wrong
    assert np.all(sem.point_labels[obj] == 2)
    for k, name in enumerate(["cat", "cat", "cat", "dog", "cat"], start=1):
        sem.add_detections(_keyframe(k, uv, z), _dets(name))
    assert np.all(sem.point_labels[obj] == 1), "four cats outweigh two dogs although the last-but-one said dog"
    p = sem.class_probabilities()[obj]
    assert np.all(p[:, 1] > p[:, 2])


def test_low_scores_are_soft_evidence():
    mp, uv, z, kind = _scene()
    obj = kind == "object"
    sem = _semantic(mp)
    sem.add_detections(_keyframe(0, uv, z), _dets("cat", 0.06))
    assert np.all(sem.point_labels[obj] == 0), "one weak detection alone does not label a point"
    for k in range(1, 12):
        sem.add_detections(_keyframe(k, uv, z), _dets("cat", 0.06))
    assert np.all(sem.point_labels[obj] == 1), "many weak detections do"
    sem2 = _semantic(mp)
    sem2.add_detections(_keyframe(0, uv, z), _dets("cat", 0.04))
    assert len(sem2.detections_by_kf[0]) == 0, "below the score floor nothing is kept"


def test_oriented_box_and_up_estimate():
    rng = np.random.default_rng(1)
    yaw = np.deg2rad(30)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    local = rng.uniform(-0.5, 0.5, (2000, 3)) * [2.0, 1.0, 0.5]
    c, size, Rb = oriented_box(local @ R.T + [1, 2, 3], up=np.array([0, 0, 1.0]))
    assert np.allclose(c, [1, 2, 3], atol=0.03)
    assert np.allclose(size, [2.0, 1.0, 0.5], atol=0.03)
    assert abs(abs(Rb[:, 0] @ R[:, 0]) - 1) < 1e-3 and np.allclose(Rb[:, 2], [0, 0, 1])
    # Cameras looking around, pitched down 15 deg: their mean -y is world up.
    Rs = []
    for h in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        p = np.deg2rad(-15)
        fwd = np.array([np.cos(p) * np.cos(h), np.cos(p) * np.sin(h), np.sin(p)])
        right = np.array([np.sin(h), -np.cos(h), 0])
        Rs.append(np.stack([right, np.cross(fwd, right), fwd], axis=1))
    assert np.allclose(estimate_up(np.array(Rs)), [0, 0, 1], atol=1e-6)
    assert estimate_up(np.array([np.eye(3), -np.eye(3)])) is None


def test_instances_merge_when_seen_again_and_keep_ids():
    rng = np.random.default_rng(2)
    a = rng.normal([0, 0, 0], 0.05, (60, 3))
    b = rng.normal([0.02, 0, 0], 0.05, (60, 3))  # the same object, seen later (other detections)
    c = rng.normal([3, 0, 0], 0.05, (60, 3))  # another object of the class
    xyz = np.vstack([a, b, c])
    labels = np.ones(180, np.int64)
    obs_point = np.arange(180)
    obs_det = np.repeat([0, 1, 2], 60)
    det_label, det_kf = np.array([1, 1, 1]), np.array([0, 5, 9])
    om = ObjectMap(ObjectsConfig(min_keyframes=1, min_points=10))
    om.recluster(xyz, labels, ["background", "cat"], np.ones(180, bool), obs_point, obs_det, det_label, det_kf)
    inst = om.point_instance(180)
    assert len(om.instance_ids) == 2
    assert len(set(inst[:120])) == 1 and inst[120] != inst[0]
    first = inst[0]
    om.recluster(xyz + [0.5, 0, 0], labels, ["background", "cat"], np.ones(180, bool), obs_point, obs_det, det_label, det_kf)
    assert om.point_instance(180)[0] == first, "ids survive reclustering"
    two_kf = ObjectMap(ObjectsConfig(min_keyframes=2, min_points=10))
    two_kf.recluster(xyz, labels, ["background", "cat"], np.ones(180, bool), obs_point, obs_det, det_label, det_kf)
    assert len(two_kf.instance_ids) == 1, "an object detected in one keyframe only is not an instance"


@pytest.fixture(scope="module")
def synthetic_run():
    """The synthetic loop (60 frames, 320x240) with the ground-truth oracle, corrected to GT poses."""
    from slam.datasets import build_dataset
    from slam.system import SlamConfig, SlamSystem

    ds = build_dataset("synthetic", None, n_frames=60, width=320, height=240)
    system = SlamSystem(SlamConfig(), ds.camera)
    sem = SemanticMap(SemanticConfig(), OracleDetector(), ds.camera).attach(system)
    truth = {}

    def record_truth(kf, frame, depth_m):
        # Ground-truth instance of each point created by this keyframe, from the instance mask.
        ids = kf.point_ids
        new = np.nonzero((ids >= 0) & (system.frontend.map.ref_kf[np.maximum(ids, 0)] == kf.id))[0]
        uv = np.rint(kf.features.uv_raw[new]).astype(int)
        m = frame.annotations["instance_mask"]
        truth.update(zip(ids[new].tolist(), m[np.clip(uv[:, 1], 0, m.shape[0] - 1), np.clip(uv[:, 0], 0, m.shape[1] - 1)].tolist()))

    system.add_keyframe_listener(record_truth)
    for i in range(len(ds)):
        system.process(ds[i])
    before = {o.instance_id: o.center_world.copy() for o in sem.objects}
    # A perfect pose graph: keyframes move to ground truth (in the first keyframe's frame); points follow.
    T0_inv = np.linalg.inv(ds.gt_poses[system.keyframes[0].frame_index])
    system.frontend.apply_correction({kf.id: T0_inv @ ds.gt_poses[kf.frame_index] for kf in system.keyframes})
    sem.on_correction()
    return ds, system, sem, truth, before, ds.gt_poses[system.keyframes[0].frame_index]


def test_oracle_objects_recovered_where_they_are(synthetic_run):
    ds, system, sem, truth, before, T_gt_est = synthetic_run
    objs = sem.objects
    assert sorted(o.class_name for o in objs) == sorted(ob["class_name"] for ob in ds.objects), "one instance per object"
    for ob in ds.objects:
        (o,) = [o for o in objs if o.class_name == ob["class_name"]]
        c = transform(T_gt_est, o.center_world[None])[0]
        err = c - ob["center_world"]
        assert np.linalg.norm(err[:2]) < 0.2, (ob["class_name"], err)
        # Billboards are seen whole: 10 cm in 3D. The crates' lower 20-35 cm never enter the image
        # (seen from 1.3 m above, the image's lower edge cuts them), so their centres sit high.
        bound = 0.1 if ob["class_name"] in ("person", "motorcycle") else 0.35
        assert np.linalg.norm(err) < bound, (ob["class_name"], err)
        assert o.score == pytest.approx(0.9) and len(o.keyframe_ids) >= 2
    # Boxes followed the correction (they are recomputed from the moved points).
    moved = [np.linalg.norm(o.center_world - before[o.instance_id]) for o in objs if o.instance_id in before]
    assert moved and max(moved) > 0.01


def test_oracle_labels_right_and_background_in_boxes_unlabelled(synthetic_run):
    ds, system, sem, truth, _, _ = synthetic_run
    alive = system.frontend.map.alive[: len(sem.n_seen)]
    lab = sem.point_labels
    cls_of = {ob["instance_id"]: sem.label_names.index(ob["class_name"]) for ob in ds.objects}
    gt = np.zeros(len(lab), np.int64)
    for p, k in truth.items():
        if k > 0 and p < len(gt):
            gt[p] = cls_of[k]
    on_obj = alive & (gt > 0)
    assert on_obj.sum() > 3000
    assert (lab[on_obj] == gt[on_obj]).mean() >= 0.9
    bg_in_box = alive & (gt == 0) & (sem.n_in_box > 0)
    assert bg_in_box.sum() > 500
    assert (lab[bg_in_box] > 0).mean() < 0.1, "background seen inside boxes stays unlabelled"
    labelled = alive & (lab > 0)
    assert (lab[labelled] == gt[labelled]).mean() > 0.95


def test_write_results(synthetic_run, tmp_path):
    ds, system, sem, *_ = synthetic_run
    sem.write(tmp_path)
    sp = np.load(tmp_path / "semantic_points.npz")
    assert set(sp.files) >= {"point_id", "label", "confidence", "instance", "probs", "label_names"}
    assert sp["probs"].shape == (len(sp["point_id"]), len(sem.label_names))
    assert list(sp["label_names"][:2]) == ["background", "person"]
    assert (sp["instance"] >= 0).sum() > 1000 and np.all(sp["label"][sp["instance"] >= 0] > 0)
    objs = json.loads((tmp_path / "objects.json").read_text())
    assert objs["oracle"] is True and "oracle" in objs["detector"] and "ground-truth" in objs["note"]
    assert len(objs["objects"]) == 5
    obs = np.load(tmp_path / "observations.npz")
    assert len(obs["kf_id"]) == sum(int((kf.point_ids >= 0).sum()) for kf in system.keyframes)
    assert json.loads((tmp_path / "camera.json").read_text())["width"] == 320
    s = sem.summary()
    assert s["objects"] == 5 and s["fusion_ms_per_kf"] > 0
