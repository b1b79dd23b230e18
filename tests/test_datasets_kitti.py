"""KITTI odometry loader: the shared 07 (mono) and 06 (stereo) excerpts and generated sequences."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam.datasets import build_dataset
from slam.datasets.kitti import read_kitti_calib
from slam.errors import DatasetError

FX, CX, CY = 707.0912, 601.8873, 183.1104
# KITTI-like projections: P1 right gray (b = 0.54 m), P2/P3 colour cameras offset from camera 0.
P = {
    "P0": [FX, 0, CX, 0, 0, FX, CY, 0, 0, 0, 1, 0],
    "P1": [FX, 0, CX, -0.54 * FX, 0, FX, CY, 0, 0, 0, 1, 0],
    "P2": [FX, 0, CX, 46.88783, 0, FX, CY, 0.1178601, 0, 0, 1, 0.006203223],
    "P3": [FX, 0, CX, -333.4597, 0, FX, CY, 1.930130, 0, 0, 1, 0.003318498],
}


@pytest.fixture
def kitti07(shared_data: Path) -> Path:
    p = shared_data / "kitti_odometry_07_f0000-0159"
    if not p.is_dir():
        pytest.skip(f"shared data {p} not present")
    return p


@pytest.fixture
def kitti06(shared_data: Path) -> Path:
    p = shared_data / "kitti_odometry_06_f0000-0050_stereo"
    if not p.is_dir():
        pytest.skip(f"shared data {p} not present")
    return p


def make_sequence(root: Path, seq: str = "00", n: int = 3, folders=("image_0",), keys=("P0", "P1", "P2", "P3"),
                  poses: bool = True, size=(16, 12)) -> Path:
    """A tiny KITTI odometry tree ROOT/sequences/SEQ with ``n`` frames; returns the sequence folder."""
    seq_dir = root / "sequences" / seq
    for name in folders:
        (seq_dir / name).mkdir(parents=True)
        for k in range(n):
            img = np.full((size[1], size[0], 3 if name in ("image_2", "image_3") else 1), 10 * k, np.uint8)
            cv2.imwrite(str(seq_dir / name / f"{k:06d}.png"), img)
    (seq_dir / "calib.txt").write_text("".join(f"{k}: {' '.join(f'{v:e}' for v in P[k])}\n" for k in keys))
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * k:e}\n" for k in range(n)))
    if poses:
        (root / "poses").mkdir(exist_ok=True)
        rows = [[1, 0, 0, 0.1 * k, 0, 1, 0, 0, 0, 0, 1, 1.0 * k] for k in range(n)]
        (root / "poses" / f"{seq}.txt").write_text("".join(" ".join(f"{v:e}" for v in r) + "\n" for r in rows))
    return seq_dir


def test_real_07_mono_with_gt(kitti07: Path):
    ds = build_dataset("kitti", kitti07)
    assert (len(ds), ds.sequence, ds.has_stereo, ds.has_depth) == (160, "07", False, False)
    assert (ds.camera.width, ds.camera.height) == (1226, 370)
    np.testing.assert_allclose(ds.camera.K, [[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
    assert ds.camera.baseline_m is None
    assert ds.timestamps_s.shape == (160,) and ds.timestamps_s[0] == 0.0
    assert ds.timestamps_s[1] == pytest.approx(0.1038752)
    np.testing.assert_allclose(ds.gt_poses[0], np.eye(4), atol=1e-9)
    last = np.loadtxt(kitti07 / "poses" / "07.txt")[159].reshape(3, 4)
    np.testing.assert_allclose(ds.gt_poses[159, :3], last)
    f = ds[159]
    assert f.rgb.shape == (370, 1226, 3) and f.rgb.dtype == np.uint8 and f.rgb_right is None
    assert np.array_equal(f.rgb[..., 0], f.rgb[..., 2])
    np.testing.assert_allclose(f.T_world_cam, ds.gt_poses[159])


def test_real_07_color_falls_back_to_gray(kitti07: Path):
    ds = build_dataset("kitti", kitti07, sequence="7", color=True)
    assert ds.color is False and len(ds) == 160
    np.testing.assert_allclose(ds.gt_poses[0], np.eye(4), atol=1e-9)


def test_real_06_stereo_from_sequence_folder(kitti06: Path):
    ds = build_dataset("kitti", kitti06 / "sequences" / "06")
    assert (len(ds), ds.sequence, ds.has_stereo) == (51, "06", True)
    assert ds.camera.baseline_m == pytest.approx(379.8145 / 707.0912, abs=1e-6)
    assert ds.camera.baseline_m == pytest.approx(0.537, abs=1e-3)
    assert ds.gt_poses.shape == (51, 4, 4)
    assert ds.gt_poses[50, 2, 3] == pytest.approx(59.83857)
    f = ds[10]
    assert f.rgb_right.shape == f.rgb.shape == (370, 1226, 3)
    assert not np.array_equal(f.rgb, f.rgb_right)


def test_generated_color_stereo_pose_and_baseline(tmp_path: Path):
    make_sequence(tmp_path, folders=("image_0", "image_2", "image_3"))
    ds = build_dataset("kitti", tmp_path, color=True)
    assert ds.color and ds.has_stereo
    K = ds.camera.K
    t2 = np.linalg.solve(K, P["P2"][3::4])
    t3 = np.linalg.solve(K, P["P3"][3::4])
    assert t2[0] == pytest.approx((46.88783 - CX * 0.006203223) / FX)  # 0.061 m, by hand
    assert ds.camera.baseline_m == pytest.approx(t2[0] - t3[0])
    # Camera 0 at (0.1 k, 0, k); camera 2 sits at -t2 in camera 0's frame.
    np.testing.assert_allclose(ds.gt_poses[2, :3, 3], np.array([0.2, 0, 2.0]) - t2)
    np.testing.assert_allclose(ds.gt_poses[:, :3, :3], np.tile(np.eye(3), (3, 1, 1)))
    assert ds[1].rgb.shape == (12, 16, 3)


def test_generated_gray_without_poses_or_right_calib(tmp_path: Path):
    make_sequence(tmp_path, folders=("image_0", "image_1"), keys=("P0",), poses=False)
    ds = build_dataset("kitti", tmp_path / "sequences" / "00")
    assert ds.gt_poses is None and not ds.has_stereo and ds[0].T_world_cam is None


def test_right_folder_with_fewer_frames_loads_mono(tmp_path: Path):
    seq = make_sequence(tmp_path, folders=("image_0", "image_1"))
    (seq / "image_1" / "000002.png").unlink()
    assert not build_dataset("kitti", tmp_path).has_stereo


def test_calib_parses_optional_keys(tmp_path: Path):
    p = tmp_path / "calib.txt"
    p.write_text("P0: " + " ".join(map(str, P["P0"])) + "\nTr: " + " ".join(["0"] * 12) + "\nR0_rect: 1 0 0\n")
    calib = read_kitti_calib(p)
    assert sorted(calib) == ["P0", "Tr"] and calib["P0"].shape == (3, 4)


def test_missing_folder(tmp_path: Path):
    with pytest.raises(DatasetError, match="nowhere: no such folder"):
        build_dataset("kitti", tmp_path / "nowhere")


def test_not_a_kitti_folder(tmp_path: Path):
    with pytest.raises(DatasetError, match="no sequences/ or image_0/"):
        build_dataset("kitti", tmp_path)


def test_several_sequences_need_a_choice(tmp_path: Path):
    make_sequence(tmp_path, "00")
    make_sequence(tmp_path, "05")
    with pytest.raises(DatasetError, match="pass a sequence; found 00, 05"):
        build_dataset("kitti", tmp_path)
    with pytest.raises(DatasetError, match="sequences/09: no such sequence"):
        build_dataset("kitti", tmp_path, sequence="09")
    assert build_dataset("kitti", tmp_path, sequence="05").sequence == "05"


def test_empty_image_folder(tmp_path: Path):
    seq = make_sequence(tmp_path, n=0)
    with pytest.raises(DatasetError, match=f"{seq / 'image_0'}: no .png images"):
        build_dataset("kitti", tmp_path)


def test_missing_calib(tmp_path: Path):
    seq = make_sequence(tmp_path)
    (seq / "calib.txt").unlink()
    with pytest.raises(DatasetError, match="calib.txt: calibration file not found"):
        build_dataset("kitti", tmp_path)


def test_malformed_calib_line(tmp_path: Path):
    seq = make_sequence(tmp_path)
    (seq / "calib.txt").write_text("P0: " + " ".join(map(str, P["P0"])) + "\nP1: 1 2 3\n")
    with pytest.raises(DatasetError, match=r"calib.txt: line 2 \(P1\) must hold 12 numbers"):
        build_dataset("kitti", tmp_path)


def test_calib_without_left_projection(tmp_path: Path):
    make_sequence(tmp_path, keys=("P1",))
    with pytest.raises(DatasetError, match="calib.txt: no P0 line"):
        build_dataset("kitti", tmp_path)


def test_times_count_mismatch(tmp_path: Path):
    seq = make_sequence(tmp_path)
    (seq / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(DatasetError, match="times.txt: 2 timestamps for 3 images"):
        build_dataset("kitti", tmp_path)


def test_times_out_of_order(tmp_path: Path):
    seq = make_sequence(tmp_path)
    (seq / "times.txt").write_text("0.0\n0.2\n0.1\n")
    with pytest.raises(DatasetError, match="times.txt: timestamps out of order"):
        build_dataset("kitti", tmp_path)


def test_poses_count_mismatch(tmp_path: Path):
    make_sequence(tmp_path)
    lines = (tmp_path / "poses" / "00.txt").read_text().splitlines()
    (tmp_path / "poses" / "00.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(DatasetError, match="00.txt: 2 poses for 3 images"):
        build_dataset("kitti", tmp_path)


def test_malformed_pose_line(tmp_path: Path):
    make_sequence(tmp_path)
    (tmp_path / "poses" / "00.txt").write_text("1 0 0 0\n")
    with pytest.raises(DatasetError, match="00.txt: line 1 must hold 12 numbers"):
        build_dataset("kitti", tmp_path)


def test_image_size_mismatch_and_unreadable_image(tmp_path: Path):
    seq = make_sequence(tmp_path)
    cv2.imwrite(str(seq / "image_0" / "000001.png"), np.zeros((10, 16), np.uint8))
    (seq / "image_0" / "000002.png").write_bytes(b"not a png")
    ds = build_dataset("kitti", tmp_path)
    assert ds[0].rgb.shape == (12, 16, 3)
    with pytest.raises(DatasetError, match="000001.png: image is 16x10, expected 16x12"):
        ds[1]
    with pytest.raises(DatasetError, match="000002.png: cannot read image"):
        ds[2]
