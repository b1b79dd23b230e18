"""EuRoC/ASL loader on the shared V1_01_easy excerpt and on generated ASL folders."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam.datasets import build_dataset
from slam.errors import DatasetError

T0_NS = 1403715273262142976
W, H = 32, 24


@pytest.fixture
def euroc_v101(shared_data: Path) -> Path:
    p = shared_data / "euroc_V1_01_easy_first95"
    if not p.is_dir():
        pytest.skip(f"shared data {p} not present")
    return p


def sensor_yaml(T_bs: np.ndarray, fu: float = 30.0, dist=(0.0, 0.0, 0.0, 0.0)) -> str:
    data = ", ".join(f"{v:.6f}" for v in T_bs.reshape(-1))
    return (f"%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\nrate_hz: 20\n"
            f"resolution: [{W}, {H}]\ncamera_model: pinhole\nintrinsics: [{fu}, {fu}, {W / 2}, {H / 2}] #fu, fv, cu, cv\n"
            f"distortion_model: radial-tangential\ndistortion_coefficients: [{', '.join(map(str, dist))}]\n")


def make_asl(root: Path, n: int = 5, gt: bool = True) -> Path:
    """ROOT/mav0 with n stereo frames at 20 Hz: cam0 = body, cam1 0.1 m to its right, undistorted."""
    mav0 = root / "mav0"
    T_bs1 = np.eye(4)
    T_bs1[0, 3] = 0.1
    for cam, T_bs in (("cam0", np.eye(4)), ("cam1", T_bs1)):
        (mav0 / cam / "data").mkdir(parents=True)
        (mav0 / cam / "sensor.yaml").write_text(sensor_yaml(T_bs))
        rows = ["#timestamp [ns],filename"]
        for k in range(n):
            ns = T0_NS + k * 50_000_000
            img = np.zeros((H, W), np.uint8)
            img[:, 8 + k:12 + k] = 200
            cv2.imwrite(str(mav0 / cam / "data" / f"{ns}.png"), img)
            rows.append(f"{ns},{ns}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(rows) + "\n")
    if gt:
        (mav0 / "state_groundtruth_estimate0").mkdir()
        rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v..."]
        for k in range(0, 10 * n):  # 200 Hz, body moving 1 m/s along x, 2 m up
            rows.append(f"{T0_NS + k * 5_000_000},{0.005 * k},0,2,1,0,0,0,0,0,0,0,0,0,0,0,0")
        (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(rows) + "\n")
    return root


def test_real_v101_stereo_rectified(euroc_v101: Path):
    ds = build_dataset("euroc", euroc_v101)
    assert (len(ds), ds.has_stereo, ds.has_depth) == (95, True, False)
    cam = ds.camera
    assert (cam.width, cam.height) == (752, 480)
    assert cam.baseline_m == pytest.approx(0.110, abs=0.002)  # EuRoC VI-sensor stereo baseline, ~11 cm
    assert np.all(cam.dist == 0) and cam.fx == cam.fy and 400 < cam.fx < 460
    assert ds.timestamps_s[0] == pytest.approx(1403715273.262143, abs=1e-6)
    assert np.all(np.diff(ds.timestamps_s) == pytest.approx(0.05, abs=1e-6))
    assert ds.gt_source.name == "groundtruth_tum.txt"
    path_m = np.linalg.norm(np.diff(ds.gt_poses[:, :3, 3], axis=0), axis=1).sum()
    assert path_m == pytest.approx(0.0171, abs=0.001)  # the MAV sits still before take-off
    # Camera y (image down) points along gravity: the body-to-camera chain is applied right.
    assert ds.gt_poses[0, :3, 1] @ np.array([0.0, 0.0, -1.0]) > 0.9
    f = ds[0]
    assert f.rgb.shape == f.rgb_right.shape == (480, 752, 3) and f.rgb.dtype == np.uint8
    np.testing.assert_allclose(f.T_world_cam, ds.gt_poses[0])


def _row_offsets(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """dy, dx (pixels, left minus right) of ratio-tested ORB matches between two gray images."""
    orb = cv2.ORB_create(1000)
    kl, dl = orb.detectAndCompute(left, None)
    kr, dr = orb.detectAndCompute(right, None)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dl, dr, k=2)
    good = [m for m, n in pairs if m.distance < 0.8 * n.distance]
    d = np.array([np.subtract(kl[m.queryIdx].pt, kr[m.trainIdx].pt) for m in good])
    return d[:, 1], d[:, 0]


def test_real_v101_rectified_rows_match(euroc_v101: Path):
    ds = build_dataset("euroc", euroc_v101)
    f = ds[10]
    dy, dx = _row_offsets(f.rgb[..., 0], f.rgb_right[..., 0])
    same_row = np.abs(dy) < 2.0
    assert len(dy) > 100 and same_row.mean() > 0.4  # rectified: inliers share image rows
    assert np.mean(dx[same_row] > -1.0) > 0.9  # and have non-negative disparity
    # The raw pair is ~12 px apart vertically, so almost no match is on the same row.
    raw_dy, _ = _row_offsets(cv2.imread(str(ds._files0[10]), 0), cv2.imread(str(ds._files1[10]), 0))
    assert np.mean(np.abs(raw_dy) < 2.0) < 0.1


def test_real_v101_raw_mono(euroc_v101: Path):
    ds = build_dataset("euroc", euroc_v101 / "mav0", rectify=False)
    assert not ds.has_stereo and len(ds) == 95 and ds.sequence == "euroc_V1_01_easy_first95"
    np.testing.assert_allclose(ds.camera.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    np.testing.assert_allclose(ds.camera.dist, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    assert ds[3].rgb_right is None


def test_generated_stereo_gt_and_baseline(tmp_path: Path):
    ds = build_dataset("euroc", make_asl(tmp_path))
    assert len(ds) == 5 and ds.has_stereo
    assert ds.camera.baseline_m == pytest.approx(0.1, abs=1e-6)
    assert ds.camera.fx == pytest.approx(30.0, rel=0.05)
    # cam0 = body and the cameras are parallel, so the rectified pose is the body pose.
    np.testing.assert_allclose(ds.gt_poses[:, :3, 3], [[0.05 * k, 0, 2] for k in range(5)], atol=1e-6)
    np.testing.assert_allclose(ds.gt_poses[:, :3, :3], np.tile(np.eye(3), (5, 1, 1)), atol=1e-6)
    f = ds[2]
    assert f.rgb.shape == (H, W, 3) and f.rgb_right.shape == (H, W, 3)


def test_generated_unpaired_and_gt_less_frames_are_dropped(tmp_path: Path):
    root = make_asl(tmp_path, n=6)
    mav0 = root / "mav0"
    rows = (mav0 / "cam1" / "data.csv").read_text().splitlines()
    (mav0 / "cam1" / "data.csv").write_text("\n".join(rows[:-1]) + "\n")  # frame 5 has no right image
    gt = (mav0 / "state_groundtruth_estimate0" / "data.csv").read_text().splitlines()
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(gt[:1] + gt[5:]) + "\n")  # GT from 20 ms
    ds = build_dataset("euroc", root)
    np.testing.assert_allclose(ds.timestamps_s - T0_NS * 1e-9, [0.05, 0.1, 0.15, 0.2], atol=1e-6)
    assert len(ds._files1) == 4


def test_tum_gt_file_option(tmp_path: Path):
    root = make_asl(tmp_path, gt=False)
    gt = tmp_path / "my_gt.txt"
    gt.write_text("".join(f"{T0_NS * 1e-9 + 0.05 * k:.6f} 0 {k} 0 0 0 0 1\n" for k in range(5)))
    ds = build_dataset("euroc", root, gt_file=str(gt))
    np.testing.assert_allclose(ds.gt_poses[:, 1, 3], np.arange(5), atol=1e-4)  # file times have 1 us steps
    assert build_dataset("euroc", root).gt_poses is None


def test_mono_rectify_undistorts(tmp_path: Path):
    root = make_asl(tmp_path, gt=False)
    (root / "mav0" / "cam0" / "sensor.yaml").write_text(sensor_yaml(np.eye(4), dist=(-0.3, 0.08, 0.0, 0.0)))
    ds = build_dataset("euroc", root, stereo=False)
    assert not ds.has_stereo and np.all(ds.camera.dist == 0) and ds.camera.fx == 30.0
    raw = cv2.imread(str(ds._files0[0]), cv2.IMREAD_GRAYSCALE)
    assert not np.array_equal(ds[0].rgb[..., 0], raw)


def test_missing_mav0(tmp_path: Path):
    with pytest.raises(DatasetError, match="mav0: no such folder"):
        build_dataset("euroc", tmp_path)


def test_missing_sensor_yaml(tmp_path: Path):
    root = make_asl(tmp_path)
    (root / "mav0" / "cam1" / "sensor.yaml").unlink()
    with pytest.raises(DatasetError, match="cam1/sensor.yaml: camera sensor file not found"):
        build_dataset("euroc", root)


def test_malformed_sensor_yaml(tmp_path: Path):
    root = make_asl(tmp_path)
    text = (root / "mav0" / "cam0" / "sensor.yaml").read_text().replace("intrinsics:", "intrinsic:")
    (root / "mav0" / "cam0" / "sensor.yaml").write_text(text)
    with pytest.raises(DatasetError, match="cam0/sensor.yaml: bad or missing camera entry"):
        build_dataset("euroc", root)


def test_csv_lists_missing_image(tmp_path: Path):
    root = make_asl(tmp_path)
    (root / "mav0" / "cam0" / "data" / f"{T0_NS + 100_000_000}.png").unlink()
    with pytest.raises(DatasetError, match=f"{T0_NS + 100_000_000}.png: listed in .*cam0/data.csv but not found"):
        build_dataset("euroc", root)


def test_malformed_csv_and_out_of_order(tmp_path: Path):
    root = make_asl(tmp_path)
    csv = root / "mav0" / "cam0" / "data.csv"
    rows = csv.read_text().splitlines()
    csv.write_text("\n".join(rows + ["garbage"]) + "\n")
    with pytest.raises(DatasetError, match="cam0/data.csv: line 7 is not 'timestamp_ns,filename'"):
        build_dataset("euroc", root)
    csv.write_text("\n".join([rows[0], rows[2], rows[1]]) + "\n")
    with pytest.raises(DatasetError, match="cam0/data.csv: timestamps out of order"):
        build_dataset("euroc", root)


def test_empty_csv(tmp_path: Path):
    root = make_asl(tmp_path)
    (root / "mav0" / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n")
    with pytest.raises(DatasetError, match="cam0/data.csv: lists no images"):
        build_dataset("euroc", root)


def test_image_size_mismatch(tmp_path: Path):
    root = make_asl(tmp_path)
    ds = build_dataset("euroc", root)
    cv2.imwrite(str(ds._files1[1]), np.zeros((H, W + 2), np.uint8))
    with pytest.raises(DatasetError, match=f"{ds._files1[1].name}: image is 34x24, expected 32x24"):
        ds[1]


def test_missing_gt_file_option(tmp_path: Path):
    with pytest.raises(DatasetError, match="nope.txt: GT file not found"):
        build_dataset("euroc", make_asl(tmp_path), gt_file=str(tmp_path / "nope.txt"))
