"""NYU Depth V2 loader: raw Kinect folders and pairs (generated), the labeled .mat, RGB folders."""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from slam.datasets import build_dataset
from slam.datasets.nyu import NYU_DIST, decode_nyu_depth
from slam.errors import DatasetError


def write_raw_depth(path: Path, raw: np.ndarray) -> None:
    """Write disparity words the way NYU does: little-endian inside a (big-endian) PGM."""
    cv2.imwrite(str(path), raw.astype(np.uint16).byteswap())


def disparity_image(value: int) -> np.ndarray:
    raw = np.full((480, 640), value, np.uint16)
    raw[0, :4] = (2047, 1093, 1200, 0)
    return raw


@pytest.fixture
def densedepth(shared_data: Path) -> Path:
    p = shared_data / "nyu_depth_v2_samples" / "densedepth_examples_rgb_only"
    if not p.is_dir():
        pytest.skip(f"shared data {p} not present")
    return p


def test_decode_depth_by_hand():
    raw = np.array([[0, 1000, 1092], [2047, 1093, 1500]], np.uint16)
    depth = decode_nyu_depth(raw)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth[0], [351.3 / 1092.5, 351.3 / 92.5, 351.3 / 0.5], rtol=1e-6)
    assert depth[1].tolist() == [0.0, 0.0, 0.0]


def test_real_rgb_folder(densedepth: Path):
    ds = build_dataset("nyu", densedepth)
    assert len(ds) == 12 and not ds.has_depth and ds.gt_poses is None
    assert [p.name for p in ds._rgb[:4]] == ["1_image.png", "11_image.png", "119_image.png", "140_image.png"]
    np.testing.assert_allclose(ds.timestamps_s, np.arange(12) / 30)
    assert (ds.camera.fx, ds.camera.fy, ds.camera.cx, ds.camera.cy) == (518.8579, 519.4696, 325.5824, 253.7362)
    assert np.all(ds.camera.dist == 0)
    f = ds[11]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8 and f.depth_m is None


def test_generated_raw_capture_folder(tmp_path: Path):
    stamps_rgb = [1294439283.377657, 1294439283.411002, 1294439283.444312]
    stamps_d = [1294439283.380001, 1294439283.413456, 1294439283.447001]
    for k, (tr, td) in enumerate(zip(stamps_rgb, stamps_d)):
        cv2.imwrite(str(tmp_path / f"r-{tr:.6f}-{2381571548 + k}.ppm"), np.full((480, 640, 3), 40 * k, np.uint8))
        write_raw_depth(tmp_path / f"d-{td:.6f}-{2381571548 + k}.pgm", disparity_image(900 + 50 * k))
    (tmp_path / "a-1294439283.400000-2381571600.dump").write_bytes(b"\0" * 8)  # accelerometer, ignored
    ds = build_dataset("nyu", tmp_path)
    assert len(ds) == 3 and ds.has_depth
    np.testing.assert_allclose(ds.timestamps_s, stamps_rgb)
    np.testing.assert_allclose(ds.camera.dist, NYU_DIST)
    f = ds[2]
    assert f.rgb[0, 0, 0] == 80
    assert f.depth_m.shape == (480, 640) and f.depth_m.dtype == np.float32
    assert f.depth_m[100, 100] == pytest.approx(351.3 / (1092.5 - 1000), rel=1e-6)
    assert f.depth_m[0, :3].tolist() == [0.0, 0.0, 0.0]
    assert f.depth_m[0, 3] == pytest.approx(351.3 / 1092.5)


def test_raw_rgb_without_near_depth_is_dropped(tmp_path: Path):
    for k, t in enumerate([10.0, 10.5]):
        cv2.imwrite(str(tmp_path / f"r-{t:.6f}-{k}.ppm"), np.zeros((480, 640, 3), np.uint8))
    write_raw_depth(tmp_path / "d-10.010000-0.pgm", disparity_image(1000))
    ds = build_dataset("nyu", tmp_path)
    assert ds.timestamps_s.tolist() == [10.0]


def test_generated_raw_pair(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "NYU_color.ppm"), np.full((480, 640, 3), (0, 0, 255), np.uint8))
    write_raw_depth(tmp_path / "NYU_depth.pgm", disparity_image(1000))
    ds = build_dataset("nyu", tmp_path)
    assert len(ds) == 1 and ds.has_depth
    f = ds[0]
    assert tuple(f.rgb[5, 5]) == (255, 0, 0)
    assert float(np.median(f.depth_m)) == pytest.approx(3.798, abs=1e-3)


def test_labeled_mat_needs_h5py(tmp_path: Path, monkeypatch):
    (tmp_path / "nyu_depth_v2_labeled.mat").write_bytes(b"\0" * 16)
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py now raises ImportError
    with pytest.raises(DatasetError, match=r"nyu_depth_v2_labeled.mat: .*pip install h5py"):
        build_dataset("nyu", tmp_path / "nyu_depth_v2_labeled.mat")


def test_labeled_mat(tmp_path: Path):
    h5py = pytest.importorskip("h5py", reason="h5py is not installed (only needed for the labeled .mat)")
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (2, 3, 16, 12), dtype=np.uint8)  # MATLAB order (N, 3, W, H)
    depths = rng.uniform(0.5, 5, (2, 16, 12)).astype(np.float32)  # (N, W, H)
    path = tmp_path / "nyu_depth_v2_labeled.mat"
    with h5py.File(path, "w") as f:
        f["images"], f["depths"] = images, depths
    (tmp_path / "cam.yaml").write_text("fx: 10\nfy: 10\ncx: 8\ncy: 6\nwidth: 16\nheight: 12\n")
    ds = build_dataset("nyu", path, camera=tmp_path / "cam.yaml")
    frame = ds[1]
    assert len(ds) == 2 and frame.rgb.shape == (12, 16, 3)
    assert frame.rgb[3, 7, 2] == images[1, 2, 7, 3] and frame.depth_m[3, 7] == depths[1, 7, 3]


def test_not_a_mat_file(tmp_path: Path):
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(DatasetError, match="x.txt: not a .mat file"):
        build_dataset("nyu", tmp_path / "x.txt")


def test_missing_path_and_empty_folder(tmp_path: Path):
    with pytest.raises(DatasetError, match="nowhere: no such file or folder"):
        build_dataset("nyu", tmp_path / "nowhere")
    with pytest.raises(DatasetError, match=f"{tmp_path}: no r-\\*.ppm, NYU_color.ppm"):
        build_dataset("nyu", tmp_path)


def test_bad_raw_file_name(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "r-abc-1.ppm"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DatasetError, match="r-abc-1.ppm: file name is not '<r|d>-<timestamp>-<counter>'"):
        build_dataset("nyu", tmp_path)


def test_8bit_depth_and_size_mismatch(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "NYU_color.ppm"), np.zeros((240, 320, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "NYU_depth.pgm"), np.zeros((480, 640), np.uint8))
    ds = build_dataset("nyu", tmp_path)
    with pytest.raises(DatasetError, match="NYU_color.ppm: image is 320x240, expected 640x480"):
        ds[0]
    cv2.imwrite(str(tmp_path / "NYU_color.ppm"), np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(DatasetError, match="NYU_depth.pgm: depth image is uint8"):
        ds[0]
