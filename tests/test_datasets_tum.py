"""TUM RGB-D loader on generated folders in TUM's own format, plus the shared GT files and depth PNGs."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.datasets import build_dataset
from slam.datasets.base import interpolate_poses, nearest_index, pose_from_tum, read_tum_trajectory
from slam.datasets.tum import read_tum_depth
from slam.errors import DatasetError

T0 = 1305031102.175304  # a TUM-like start time, seconds
YAW_RATE = 0.5  # rad/s of the generated GT


def write_camera(path: Path, w: int = 16, h: int = 12) -> Path:
    path.write_text(f"fx: 20.0\nfy: 20.0\ncx: {w / 2}\ncy: {h / 2}\nwidth: {w}\nheight: {h}\n")
    return path


def make_tum(folder: Path, n: int = 6, size=(16, 12), depth: bool = True, gt: bool = True, gt_start: float = 0.0) -> Path:
    """A TUM RGB-D folder: n RGB frames at 30 Hz, depth 5 ms later, GT at 100 Hz (x = t - T0, yaw)."""
    w, h = size
    (folder / "rgb").mkdir(parents=True)
    lines = ["# color images", "# file: 'test'", "# timestamp filename"]
    for k in range(n):
        t = T0 + k / 30
        cv2.imwrite(str(folder / "rgb" / f"{t:.6f}.png"), np.full((h, w, 3), (10 * k, 0, 255), np.uint8))
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (folder / "rgb.txt").write_text("\n".join(lines) + "\n")
    if depth:
        (folder / "depth").mkdir()
        lines = ["# depth maps", "# timestamp filename"]
        for k in range(n):
            t = T0 + k / 30 + 0.005
            raw = np.full((h, w), 5000 + 500 * k, np.uint16)
            raw[0, 0] = 0
            cv2.imwrite(str(folder / "depth" / f"{t:.6f}.png"), raw)
            lines.append(f"{t:.6f} depth/{t:.6f}.png")
        (folder / "depth.txt").write_text("\n".join(lines) + "\n")
    if gt:
        lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        for k in range(int(gt_start * 100), int(n / 30 * 100) + 5):
            dt = k / 100
            qx, qy, qz, qw = Rotation.from_euler("z", YAW_RATE * dt).as_quat()
            lines.append(f"{T0 + dt:.4f} {dt:.4f} 0.0 1.0 {qx:.6f} {qy:.6f} {qz:.6f} {qw:.6f}")
        (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture
def tum_dir(tmp_path: Path) -> Path:
    return make_tum(tmp_path / "seq")


def test_generated_sequence_depth_and_interpolated_gt(tum_dir: Path, tmp_path: Path):
    ds = build_dataset("tum", tum_dir, camera=str(write_camera(tmp_path / "cam.yaml")))
    assert (len(ds), ds.has_depth, ds.has_stereo, ds.sequence) == (6, True, False, "seq")
    np.testing.assert_allclose(ds.timestamps_s, T0 + np.arange(6) / 30, atol=1e-6)
    # The GT is sampled at 100 Hz; RGB times fall between samples and are interpolated.
    dt = ds.timestamps_s - T0
    np.testing.assert_allclose(ds.gt_poses[:, 0, 3], dt, atol=1e-4)
    yaw = Rotation.from_matrix(ds.gt_poses[:, :3, :3]).as_euler("zyx")[:, 0]
    np.testing.assert_allclose(yaw, YAW_RATE * dt, atol=1e-4)
    f = ds[3]
    assert f.rgb.shape == (12, 16, 3) and f.rgb.dtype == np.uint8
    assert tuple(f.rgb[0, 0]) == (255, 0, 30)  # written as BGR, read as RGB
    assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (12, 16)
    assert f.depth_m[0, 0] == 0.0 and f.depth_m[5, 5] == pytest.approx((5000 + 1500) / 5000)
    np.testing.assert_allclose(f.T_world_cam, ds.gt_poses[3])


def test_frames_without_depth_or_gt_are_dropped(tmp_path: Path):
    folder = make_tum(tmp_path / "seq", gt_start=0.06)  # frame 1 (t = 0.033 s) is 27 ms before the GT
    lines = (folder / "depth.txt").read_text().splitlines()
    (folder / "depth.txt").write_text("\n".join(lines[:-1]) + "\n")  # the last RGB frame loses its depth
    ds = build_dataset("tum", folder, camera=str(write_camera(tmp_path / "cam.yaml")))
    np.testing.assert_allclose(ds.timestamps_s, T0 + np.arange(2, 5) / 30, atol=1e-6)
    assert ds.gt_poses.shape == (3, 4, 4)


def test_rgb_only_without_gt(tmp_path: Path):
    folder = make_tum(tmp_path / "seq", depth=False, gt=False)
    ds = build_dataset("tum", folder, camera=str(write_camera(tmp_path / "cam.yaml")))
    assert len(ds) == 6 and not ds.has_depth and ds.gt_poses is None
    assert ds[0].depth_m is None and ds[0].T_world_cam is None


def test_camera_presets_guessed_from_folder_name(tmp_path: Path):
    folder = make_tum(tmp_path / "rgbd_dataset_freiburg2_desk", n=2, size=(640, 480), depth=False, gt=False)
    ds = build_dataset("tum", folder)
    assert (ds.camera.fx, ds.camera.fy, ds.camera.cx, ds.camera.cy) == (520.9, 521.0, 325.1, 249.7)
    np.testing.assert_array_equal(ds.camera.dist, [0.2312, -0.7849, -0.0033, -0.0001, 0.9172])
    assert (ds.camera.width, ds.camera.height) == (640, 480)
    assert ds[1].rgb.shape == (480, 640, 3)
    fr1 = build_dataset("tum", folder, camera="fr1").camera
    assert (fr1.fx, fr1.cy, fr1.dist[4]) == (517.3, 255.3, 1.1633)
    assert build_dataset("tum", folder, camera="fr3").camera.dist.tolist() == [0.0] * 5


def test_default_camera_for_unknown_folder_name(tum_dir: Path):
    # The 640x480 default preset is guessed, and it is the preset, not the 16x12 image, that is blamed.
    with pytest.raises(DatasetError, match=r"TUM camera preset 'default': camera is 640x480, but the images are 16x12"):
        build_dataset("tum", tum_dir)


def test_sequence_inside_root(tum_dir: Path, tmp_path: Path):
    ds = build_dataset("tum", tum_dir.parent, sequence="seq", camera=str(write_camera(tmp_path / "cam.yaml")))
    assert ds.sequence == "seq" and len(ds) == 6


def test_unknown_camera_name(tum_dir: Path):
    with pytest.raises(DatasetError, match="unknown TUM camera 'fr9'"):
        build_dataset("tum", tum_dir, camera="fr9")


def test_missing_camera_yaml(tum_dir: Path):
    with pytest.raises(DatasetError, match="nope.yaml: camera file not found"):
        build_dataset("tum", tum_dir, camera=str(tum_dir / "nope.yaml"))


def test_missing_folder_and_rgb_txt(tmp_path: Path):
    with pytest.raises(DatasetError, match="nowhere: no such folder"):
        build_dataset("tum", tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="rgb.txt: not found"):
        build_dataset("tum", tmp_path)


def test_empty_rgb_list(tum_dir: Path):
    (tum_dir / "rgb.txt").write_text("# nothing here\n")
    with pytest.raises(DatasetError, match="rgb.txt: lists no images"):
        build_dataset("tum", tum_dir)


def test_malformed_list_line(tum_dir: Path):
    (tum_dir / "depth.txt").write_text("# header\n1305031102.18 depth/a.png\nbad-line\n")
    with pytest.raises(DatasetError, match="depth.txt: line 3 is not 'timestamp filename'"):
        build_dataset("tum", tum_dir)


def test_rgb_timestamps_out_of_order(tum_dir: Path):
    lines = (tum_dir / "rgb.txt").read_text().splitlines()
    lines[-1], lines[-2] = lines[-2], lines[-1]
    (tum_dir / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="rgb.txt: timestamps out of order"):
        build_dataset("tum", tum_dir)


def test_no_depth_near_any_rgb(tum_dir: Path):
    (tum_dir / "depth.txt").write_text("1.0 depth/x.png\n")
    with pytest.raises(DatasetError, match="depth.txt: no depth timestamp within 0.02 s"):
        build_dataset("tum", tum_dir)


def test_gt_outside_sequence(tum_dir: Path):
    (tum_dir / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="groundtruth.txt: no GT pose near any frame"):
        build_dataset("tum", tum_dir)


def test_malformed_gt_line(tum_dir: Path):
    (tum_dir / "groundtruth.txt").write_text("# header\n1305031102.2 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="groundtruth.txt: line 2 is not 'timestamp tx ty tz qx qy qz qw'"):
        build_dataset("tum", tum_dir)


def test_missing_and_8bit_depth_images(tum_dir: Path, tmp_path: Path):
    ds = build_dataset("tum", tum_dir, camera=str(write_camera(tmp_path / "cam.yaml")))
    ds._depth[0].unlink()
    cv2.imwrite(str(ds._depth[1]), np.zeros((12, 16), np.uint8))
    with pytest.raises(DatasetError, match=f"{ds._depth[0]}: cannot read depth image"):
        ds[0]
    with pytest.raises(DatasetError, match="expected 16-bit single-channel PNG"):
        ds[1]


def test_pose_from_tum():
    T = pose_from_tum(1, 2, 3, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4))
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_array_equal(T[:, 3], [1, 2, 3, 1])


def test_interpolate_poses_by_hand():
    t_ref = np.array([0.0, 1.0, 3.0])
    T_ref = np.stack([pose_from_tum(x, 0, 0, 0, 0, np.sin(a / 2), np.cos(a / 2)) for x, a in [(0, 0), (2, np.pi / 2), (4, 0)]])
    T, ok = interpolate_poses(np.array([0.25, 2.0, 2.95, 3.02, 3.2]), t_ref, T_ref, max_dt_s=0.05, max_gap_s=1.5)
    assert ok.tolist() == [True, False, True, True, False]  # 1..3 s is a gap; 3.2 s is past the end
    np.testing.assert_allclose(T[0, :3, 3], [0.5, 0, 0])
    np.testing.assert_allclose(T[0, :3, :3], Rotation.from_euler("z", np.pi / 8).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(T[2:4], T_ref[[2, 2]])  # nearest sample, within 50 ms


def test_nearest_index():
    assert nearest_index(np.array([0.9, 1.6, 5.0]), np.array([1.0, 2.0]), 0.5).tolist() == [0, 1, -1]
    assert nearest_index(np.array([1.0]), np.array([]), 0.5).tolist() == [-1]


def test_real_tum_groundtruth_interpolation(shared_data: Path):
    p = shared_data / "tum_rgbd_groundtruth_only_evo" / "rgbd_dataset_freiburg1_xyz" / "groundtruth.txt"
    if not p.is_file():
        pytest.skip(f"shared data {p} not present")
    t, T = read_tum_trajectory(p)
    assert T.shape == (3000, 4, 4)
    # At the GT's own times the interpolation returns the GT; half-way it lies between neighbours.
    Ti, ok = interpolate_poses(t[100:110], t, T, max_dt_s=0.02, max_gap_s=0.1)
    assert ok.all()
    np.testing.assert_allclose(Ti, T[100:110], atol=1e-9)
    mid = 0.5 * (t[200] + t[201])
    Tm, ok = interpolate_poses(np.array([mid, t[0] - 1.0]), t, T, max_dt_s=0.02, max_gap_s=0.1)
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(Tm[0, :3, 3], 0.5 * (T[200, :3, 3] + T[201, :3, 3]), atol=1e-9)


def test_real_tum_groundtruth_with_repeated_timestamp(shared_data: Path):
    p = shared_data / "tum_rgbd_groundtruth_only_evo" / "rgbd_dataset_freiburg2_desk" / "groundtruth.txt"
    if not p.is_file():
        pytest.skip(f"shared data {p} not present")
    t, T = read_tum_trajectory(p)
    assert len(t) == 20956 and np.all(np.diff(t) > 0)  # 20957 poses, one repeated timestamp dropped


def test_real_tum_depth_png(shared_data: Path):
    p = shared_data / "tum_rgbd_fr1_frames_slambook2" / "pair_ch7" / "1_depth.png"
    if not p.is_file():
        pytest.skip(f"shared data {p} not present")
    depth = read_tum_depth(p)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    valid = depth[depth > 0]
    assert valid.size > 0.5 * depth.size
    assert 0.3 < float(np.median(valid)) < 5.0  # an office desk scene, metres
