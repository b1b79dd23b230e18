"""Label fusion, object instances and the semantic map on the synthetic loop (oracle detector)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from maps.objects import ObjectMap, ObjectsConfig, estimate_floor, estimate_up, oriented_box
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


def test_parts_of_one_detection_merge_only_with_two_shared_keyframes():
    rng = np.random.default_rng(3)
    body = rng.normal([0, 0, 0], 0.05, (60, 3))
    corner = rng.normal([0.5, 0, 0], 0.01, (30, 3))  # 0.3 m gap, same boxes: one object
    xyz = np.vstack([body, corner])
    labels, usable = np.ones(90, np.int64), np.ones(90, bool)
    det_label, det_kf = np.array([1, 1]), np.array([4, 5])
    both = (np.concatenate([np.arange(90), np.arange(90)]), np.repeat([0, 1], 90))
    one = (np.concatenate([np.arange(90), np.arange(60)]), np.repeat([0, 1], [90, 60]))
    om = ObjectMap(ObjectsConfig(min_points=10))
    om.recluster(xyz, labels, ["background", "cat"], usable, *both, det_label, det_kf)
    assert len(om.instance_ids) == 1
    om = ObjectMap(ObjectsConfig(min_points=10, min_keyframes=1))
    om.recluster(xyz, labels, ["background", "cat"], usable, *one, det_label, det_kf)
    assert len(om.instance_ids) == 2, "one shared keyframe is not enough"


def test_support_completion_extends_bottom_cut_boxes_to_the_floor():
    rng = np.random.default_rng(4)
    top = np.column_stack([rng.uniform(-0.4, 0.4, 300), rng.uniform(-0.3, 0.3, 300), rng.uniform(0.55, 0.6, 300)])
    floor = np.column_stack([rng.uniform(-1, 1, 400), rng.uniform(-1, 1, 400), rng.normal(0, 0.005, 400)])
    floor = floor[(np.abs(floor[:, 0]) > 0.45) | (np.abs(floor[:, 1]) > 0.35)]
    up = np.array([0, 0, 1.0])
    n, h = estimate_floor(np.vstack([floor, top]), up, np.array([1.4, 1.5]))
    assert np.allclose(n, up, atol=0.01) and h == pytest.approx(0, abs=0.01)
    assert estimate_floor(floor, up, np.array([-0.1])) is None, "the floor lies below the cameras"
    om = ObjectMap(ObjectsConfig(min_points=10, min_keyframes=1))
    om.recluster(top, np.ones(300, np.int64), ["background", "cup"], np.ones(300, bool),
                 np.arange(300), np.zeros(300, np.int64), np.array([1]), np.array([0]))

    def boxes(bottom_cut, top_cut, background, floor_h=None):
        info = lambda pts, name: (0.9, [0], bottom_cut, top_cut)  # noqa: E731
        return om.instances(top, lambda p, n: np.ones(len(p)), info, up, background, floor_h)[0]

    o = boxes(True, False, floor)
    assert o.support_extension_m == pytest.approx(0.55, abs=0.02)
    assert o.center_world[2] == pytest.approx(0.3, abs=0.02) and o.size_m[2] == pytest.approx(0.6, abs=0.02)
    assert boxes(False, False, floor).support_extension_m == 0, "a seen bottom is not moved"
    assert boxes(True, True, floor).support_extension_m == 0, "cut at both ends: no completion"
    far = floor[np.hypot(floor[:, 0], floor[:, 1]) > 0.9]
    assert boxes(True, False, far).support_extension_m == 0, "no surface under the footprint"
    assert boxes(True, False, far, floor_h=0.0).support_extension_m == pytest.approx(0.55, abs=0.02), "the map's floor"
    assert boxes(True, False, far, floor_h=-2.0).support_extension_m == 0, "floor beyond support_max_gap_m"


def test_floor_plane_corrects_a_tilted_camera_up():
    """Cameras pitched 20 deg down along a straight path: their mean up is tilted; the floor is not."""
    rng = np.random.default_rng(6)
    floor = np.column_stack([rng.uniform(-3, 3, 2000), rng.uniform(0, 8, 2000), rng.normal(0, 0.005, 2000)])
    wall = np.column_stack([rng.uniform(-3, 3, 1000), np.full(1000, 8.0), rng.uniform(0, 3, 1000)])
    pitch = np.radians(-20)
    fwd = np.array([0, np.cos(pitch), np.sin(pitch)])
    right = np.array([1.0, 0, 0])
    R = np.stack([right, np.cross(fwd, right), fwd], axis=1)
    up0 = estimate_up(np.array([R] * 10))
    assert np.degrees(np.arccos(up0 @ [0, 0, 1])) == pytest.approx(20, abs=0.5)
    n, h = estimate_floor(np.vstack([floor, wall]), up0, np.full(10, 1.4))
    assert np.degrees(np.arccos(np.clip(n @ [0, 0, 1], -1, 1))) < 0.5 and h == pytest.approx(0, abs=0.01)


def test_border_sliver_gives_no_evidence():
    mp, uv, z, kind = _scene()
    sem = _semantic(mp)
    sliver = Detections(np.array([[0, 60, 30, 180]], np.float32), [0], [0.9], CLASSES)  # cut by the left border
    sem.add_detections(_keyframe(0, uv, z), sliver)
    inside = (uv[:, 0] <= 30) & (uv[:, 1] >= 60) & (uv[:, 1] <= 180)
    assert inside.sum() > 3
    assert np.all(sem.point_labels[inside] == 0) and np.all(sem.n_gated[inside] == 0)
    assert np.all(sem._evidence[inside, 0] == 0), "no background evidence either"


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
        # The crates' lower parts never enter the image (seen from 1.4 m up, the image's lower edge
        # cuts them): support completion extends them to the floor. At this resolution and frame
        # step the cat's far side is barely seen (11 cm); the demo's 300 frames at 640x480 give < 10 cm.
        assert np.linalg.norm(err) < 0.12, (ob["class_name"], err)
        crate = ob["class_name"] in ("cat", "cup", "book")
        assert (o.support_extension_m > 0.2) == crate, (ob["class_name"], o.support_extension_m)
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


def _crate_model(size: np.ndarray, n: int = 6000) -> np.ndarray:
    """Points on the six faces of a box of ``size`` (3,) metres centred at the origin (a model cloud)."""
    rng = np.random.default_rng(5)
    faces = []
    for ax in range(3):
        for s in (-1, 1):
            p = rng.uniform(-0.5, 0.5, (n // 6, 3)) * size
            p[:, ax] = s * size[ax] / 2
            faces.append(p)
    return np.vstack(faces)


def _rotation_error_deg(R: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle between two box orientations, up to the box's 180-degree symmetries."""
    flips = [np.diag(d) for d in ([1, 1, 1], [-1, -1, 1], [-1, 1, -1], [1, -1, -1])]
    return min(float(np.degrees(np.arccos(np.clip((np.trace((R @ F).T @ R_gt) - 1) / 2, -1, 1)))) for F in flips)


def test_object_pose_by_icp_to_a_model(synthetic_run, tmp_path):
    import open3d as o3d

    from maps.export import load_objects

    ds, system, sem, truth, before, T_gt_est = synthetic_run
    gt = {ob["class_name"]: ob for ob in ds.objects}
    poses = sem.object_poses(models={c: _crate_model(gt[c]["size_m"]) for c in ("cat", "cup", "book")})
    assert len(poses) == 3
    for o in sem.objects:
        if o.instance_id not in poses:
            continue
        T = T_gt_est @ poses[o.instance_id].T_world_model
        ob = gt[o.class_name]
        assert np.linalg.norm(T[:3, 3] - ob["center_world"]) < 0.06, o.class_name
        # 5.9 deg measured for the cup on the locally bundle-adjusted map (4 deg before local mapping).
        assert _rotation_error_deg(T[:3, :3], ob["R_world_obj"]) < 7, o.class_name
        assert poses[o.instance_id].fitness > 0.9 and poses[o.instance_id].rmse_m < 0.02
    # Through the configuration and objects.json.
    ply = tmp_path / "cup.ply"
    o3d.io.write_point_cloud(str(ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_crate_model(gt["cup"]["size_m"]))))
    cfg = sem.cfg
    try:
        sem.cfg = cfg.model_copy(update={"object_models": {"cup": str(ply)}})
        sem.write(tmp_path)
    finally:
        sem.cfg = cfg
    recs = {r.class_: r for r in load_objects(tmp_path).objects}
    assert recs["cup"].model_pose is not None and recs["cup"].model_pose.fitness > 0.9
    assert recs["cat"].model_pose is None


def test_missing_object_model_is_a_clear_error(tmp_path):
    from maps.object_pose import load_model_points
    from slam.errors import ExportError

    with pytest.raises(ExportError, match="cup.ply: object model not found"):
        load_model_points(tmp_path / "cup.ply")


def test_merge_candidates_are_the_groups_whose_grown_boxes_overlap():
    """``maps.objects._overlapping_boxes`` (the recluster's merge candidates, found by blocks)
    lists, for each group, exactly the later groups whose bounding boxes grown by the reach
    overlap its own, in order, as a test of every pair finds them."""
    from maps.objects import _overlapping_boxes

    rng = np.random.default_rng(3)
    xyz = rng.uniform(0.0, 6.0, (2000, 3))
    groups = sorted(np.split(rng.permutation(2000), np.sort(rng.choice(np.arange(1, 2000), 600, replace=False))), key=len, reverse=True)
    reach = 0.2
    lo = np.array([xyz[g].min(axis=0) for g in groups]) - reach
    hi = np.array([xyz[g].max(axis=0) for g in groups]) + reach
    want = {}
    for i in range(len(groups)):
        for j in range(i + 1, len(groups)):
            if np.all(lo[i] <= hi[j]) and np.all(lo[j] <= hi[i]):
                want.setdefault(i, []).append(j)
    got = _overlapping_boxes(groups, xyz, reach, block=64)
    assert got == sorted(want.items()) and 0 < sum(map(len, want.values())) < len(groups) ** 2 / 2
