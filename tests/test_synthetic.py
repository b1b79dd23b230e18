"""The synthetic room: determinism, exact depth, trajectories, ORB texture, object annotations."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from slam.datasets import build_dataset
from slam.datasets.synthetic import SyntheticScene
from slam.errors import DatasetError


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return SyntheticScene()


def look_at(eye, target) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera at ``eye`` looking at ``target`` (world z up)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def backproject_world(depth_m: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 world points of every pixel."""
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = depth_m.astype(np.float64)
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    return pc @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def test_same_seed_is_bit_identical_and_noise_is_deterministic(scene):
    a = SyntheticScene(n_frames=20, seed=0, depth_noise_m=0.01, image_noise=4.0)
    b = SyntheticScene(n_frames=20, seed=0, depth_noise_m=0.01, image_noise=4.0)
    fa, fb = a[7], b[7]
    assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth_m, fb.depth_m)
    assert np.array_equal(fa.annotations["instance_mask"], fb.annotations["instance_mask"])
    # Noise-free geometry and texture equal the default scene's (same seed, same pose).
    rgb, depth, mask = scene.render(fa.T_world_cam)
    assert np.array_equal(rgb, a.render(fa.T_world_cam)[0])
    assert np.array_equal(mask, fa.annotations["instance_mask"])
    # Depth noise has std depth_noise_m * z^2; image noise is one gray value on all channels.
    rel = (fa.depth_m.astype(np.float64) - depth) / depth.astype(np.float64) ** 2
    assert abs(rel.std() - 0.01) < 0.001 and abs(rel.mean()) < 0.001
    diff = fa.rgb.astype(np.int16) - rgb.astype(np.int16)
    unclipped = np.all((rgb > 30) & (rgb < 225), axis=2)
    assert 3.0 < diff[unclipped].std() < 5.0
    assert np.abs(diff[unclipped][:, 0] - diff[unclipped][:, 1]).max() <= 1
    assert not np.array_equal(a[8].depth_m - scene.render(a.gt_poses[8])[1], fa.depth_m - depth)


def test_other_seed_changes_textures_not_geometry(scene):
    other = SyntheticScene(seed=1)
    T = scene.gt_poses[0]
    rgb0, depth0, mask0 = scene.render(T)
    rgb1, depth1, mask1 = other.render(T)
    assert np.array_equal(depth0, depth1) and np.array_equal(mask0, mask1)
    room = mask0 == 0
    assert np.abs(rgb0.astype(np.int16) - rgb1.astype(np.int16))[room].mean() > 20


def test_room_depth_is_exact_ray_box_distance(scene):
    T = look_at([0.5, -0.3, 1.6], [2.5, 0.8, 0.0])  # down at the floor and the +x wall
    _, depth, mask = scene.render(T)
    assert depth.dtype == np.float32 and np.all(depth > 0)
    # Independent float64 exit distance of each ray from the room box.
    K = scene.camera.K
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], axis=-1) @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore"):
        t_axis = [np.where(d[..., a] > 0, (scene.room_max_m[a] - o[a]) / d[..., a], (scene.room_min_m[a] - o[a]) / d[..., a]) for a in range(3)]
    t = np.min(t_axis, axis=0)
    room = mask == 0
    assert room.mean() > 0.5
    assert np.max(np.abs(depth[room] - t[room])) < 1e-4
    # Pixels whose ray ends on the floor back-project to world z = 0 through the pose.
    p = backproject_world(depth, K, T)
    floor = room & (np.argmin(t_axis, axis=0) == 2) & (d[..., 2] < 0)
    assert floor.mean() > 0.2
    assert np.max(np.abs(p[floor][:, 2])) < 1e-4


@pytest.mark.parametrize("k", range(5))
def test_object_pixels_lie_on_their_box(scene, k):
    ob = scene.objects[k]
    c = ob["center_world"]
    eye = np.array([0.0, 0.0, 1.5]) + 0.3 * np.array([c[0], c[1], 0.0])
    _, depth, mask = scene.render(look_at(eye, c))
    on = mask == ob["instance_id"]
    assert on.sum() > 2000
    p_obj = (backproject_world(depth, scene.camera.K, look_at(eye, c))[on] - c) @ ob["R_world_obj"]
    half = ob["size_m"] / 2
    assert np.all(np.abs(p_obj) <= half + 1e-4)
    assert np.all(np.max(np.abs(p_obj) - half, axis=1) > -1e-4)  # on the surface, not inside
    assert set(np.unique(mask)) <= {0} | {o["instance_id"] for o in scene.objects}


def test_annotations_match_the_mask_and_see_every_object(scene):
    names = {o["instance_id"]: o["class_name"] for o in scene.objects}
    seen = set()
    W, H = scene.camera.width, scene.camera.height
    for i in range(0, len(scene), 20):
        ann = scene[i].annotations
        mask = ann["instance_mask"]
        assert mask.dtype == np.int32 and mask.shape == (H, W)
        boxes, ids = ann["boxes_xyxy"], ann["instance_ids"]
        assert boxes.shape == (len(ids), 4) and len(ann["labels"]) == len(ids)
        counts = np.bincount(mask.ravel(), minlength=len(names) + 1)
        assert set(ids.tolist()) == {k for k in names if counts[k] >= scene.min_box_pixels}
        for (x0, y0, x1, y1), k, label in zip(boxes, ids, ann["labels"]):
            assert label == names[k]
            assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
            ys, xs = np.nonzero(mask == k)
            assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == (x0, y0, x1, y1)
            seen.add(int(k))
    assert seen == set(names)


def test_loop_closes_with_moderate_steps(scene):
    T = scene.gt_poses
    assert T.shape == (300, 4, 4)
    R = T[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1.0)
    assert np.linalg.norm(T[0, :3, 3] - T[-1, :3, 3]) < 0.01 and rotation_deg(R[0], R[-1]) < 1.0
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert 4.0 < steps.sum() < 7.0
    assert steps.max() <= 0.03 and max(rotation_deg(R[i], R[i + 1]) for i in range(len(R) - 1)) <= 1.5
    # The camera really travels: it is not spinning in place.
    assert np.ptp(T[:, 0, 3]) > 1.5 and np.ptp(T[:, 1, 3]) > 1.0
    assert np.allclose(scene.timestamps_s, np.arange(300) / 30.0)


def test_rotation_has_zero_translation_and_line_is_straight():
    rot = SyntheticScene(trajectory="rotation", n_frames=120)
    assert rot.sequence == "rotation"
    assert np.all(rot.gt_poses[:, :3, 3] == rot.gt_poses[0, :3, 3])
    fwd = rot.gt_poses[:, :3, 2]
    yaw = np.degrees(np.arctan2(fwd[:, 1], fwd[:, 0]))
    assert np.ptp(yaw) > 90
    line = SyntheticScene(sequence="line", n_frames=50)
    assert line.trajectory == "line"
    p = line.gt_poses[:, :3, 3]
    direction = (p[-1] - p[0]) / np.linalg.norm(p[-1] - p[0])
    off_axis = (p - p[0]) - np.outer((p - p[0]) @ direction, direction)
    assert np.linalg.norm(p[-1] - p[0]) > 1.5 and np.abs(off_axis).max() < 1e-9


def test_orb_finds_features_and_matches_agree_with_ground_truth(scene):
    orb = cv2.ORB_create(2000)
    f0, f5 = scene[0], scene[5]
    k0, d0 = orb.detectAndCompute(cv2.cvtColor(f0.rgb, cv2.COLOR_RGB2GRAY), None)
    k5, d5 = orb.detectAndCompute(cv2.cvtColor(f5.rgb, cv2.COLOR_RGB2GRAY), None)
    assert len(k0) >= 500 and len(k5) >= 500
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d0, d5)
    p0 = np.array([k0[m.queryIdx].pt for m in matches])
    p5 = np.array([k5[m.trainIdx].pt for m in matches])
    # Move each frame-0 keypoint into frame 5 with its exact depth and the GT poses.
    K = scene.camera.K
    z = f0.depth_m[np.round(p0[:, 1]).astype(int), np.round(p0[:, 0]).astype(int)].astype(np.float64)
    pc = np.stack([(p0[:, 0] - K[0, 2]) / K[0, 0] * z, (p0[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
    T_5_0 = np.linalg.inv(f5.T_world_cam) @ f0.T_world_cam
    q = pc @ T_5_0[:3, :3].T + T_5_0[:3, 3]
    uv = (q @ K.T)[:, :2] / q[:, 2:]
    good = np.linalg.norm(uv - p5, axis=1) < 3.0
    assert good.sum() >= 300 and good.mean() > 0.7


def test_frames_camera_and_registry():
    ds = build_dataset("synthetic", None, n_frames=10, width=320, height=240)
    assert isinstance(ds, SyntheticScene) and len(ds) == 10 and ds.has_depth and not ds.has_stereo
    assert ds.sequence == "loop" and ds.description == "synthetic:loop (10 frames)"
    assert np.allclose(ds.camera.K, [[262.5, 0, 159.5], [0, 262.5, 119.5], [0, 0, 1]]) and not ds.camera.dist.any()
    f = ds[3]
    assert f.index == 3 and f.timestamp_s == pytest.approx(0.1)
    assert f.rgb.shape == (240, 320, 3) and f.rgb.dtype == np.uint8
    assert f.depth_m.shape == (240, 320) and f.depth_m.dtype == np.float32 and np.all(f.depth_m > 0)
    assert np.array_equal(f.T_world_cam, ds.gt_poses[3])
    assert set(f.annotations) == {"boxes_xyxy", "labels", "instance_ids", "instance_mask"}
    assert np.allclose(SyntheticScene().camera.K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    with pytest.raises(ValueError, match="outside the room"):
        ds.render(look_at([4.0, 0.0, 1.0], [0.0, 0.0, 1.0]))
    obj = ds.objects[0]
    assert set(obj) == {"instance_id", "class_name", "center_world", "size_m", "R_world_obj"}
    assert obj["center_world"].shape == (3,) and obj["size_m"].shape == (3,) and obj["R_world_obj"].shape == (3, 3)


@pytest.mark.parametrize(
    "options",
    [
        {"n_frames": 1},
        {"n_frames": "many"},
        {"n_frames": 2.5},
        {"width": 0},
        {"height": True},
        {"seed": -1},
        {"trajectory": "spiral"},
        {"depth_noise_m": -0.1},
        {"image_noise": float("nan")},
        {"sequence": "rotation", "trajectory": "line"},
    ],
)
def test_bad_options_raise_one_line_dataset_error(options):
    with pytest.raises(DatasetError) as err:
        SyntheticScene(None, **options)
    assert "\n" not in str(err.value) and "synthetic" in str(err.value)


def test_rendering_pulls_in_no_torch():
    code = (
        "import sys; from slam.datasets.synthetic import SyntheticScene; "
        "SyntheticScene(n_frames=2, width=32, height=24)[0]; "
        "assert not {'torch', 'rerun', 'open3d'} & set(sys.modules), sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
