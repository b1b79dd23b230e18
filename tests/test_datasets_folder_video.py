"""Image-folder and video-file loaders, on generated inputs and the shared RTAB-Map image sequence."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam.datasets import build_dataset
from slam.errors import DatasetError

W, H = 64, 48


def write_camera(path: Path, w: int = W, h: int = H) -> Path:
    path.write_text(f"fx: 50.0\nfy: 51.0\ncx: {w / 2}\ncy: {h / 2}\nwidth: {w}\nheight: {h}\ndist: [0.1, 0, 0, 0]\n")
    return path


def make_folder(folder: Path, names=("img1.png", "img2.jpg", "img10.png")) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(names):
        cv2.imwrite(str(folder / name), np.full((H, W, 3), (0, 0, 20 * (k + 1)), np.uint8))
    write_camera(folder / "camera.yaml")
    (folder / "notes.txt").write_text("not an image\n")
    return folder


def make_video(path: Path, n: int = 6, fps: float = 10.0) -> Path:
    """An MJPG .avi whose frame k is uniformly gray at 20 + 40 k."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for k in range(n):
        writer.write(np.full((H, W, 3), 20 + 40 * k, np.uint8))
    writer.release()
    return path


def test_folder_natural_order_camera_and_fps(tmp_path: Path):
    ds = build_dataset("folder", make_folder(tmp_path / "seq"), fps=20)
    assert len(ds) == 3 and ds.sequence == "seq" and ds.gt_poses is None and not ds.has_depth
    assert [p.name for p in ds._files] == ["img1.png", "img2.jpg", "img10.png"]
    np.testing.assert_allclose(ds.timestamps_s, [0.0, 0.05, 0.1])
    assert (ds.camera.fx, ds.camera.fy, ds.camera.width, ds.camera.dist[0]) == (50.0, 51.0, W, 0.1)
    f = ds[2]
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
    assert f.rgb[0, 0, 0] == 60  # img10 written last: red 60, read back as RGB


def test_folder_timestamps_file_and_camera_option(tmp_path: Path):
    folder = make_folder(tmp_path / "seq")
    (folder / "timestamps.txt").write_text("5.0\n5.5\n7.0\n")
    cam = write_camera(tmp_path / "other.yaml")
    (folder / "camera.yaml").unlink()
    ds = build_dataset("folder", folder, camera=str(cam))
    assert ds.timestamps_s.tolist() == [5.0, 5.5, 7.0]


def test_folder_real_rtabmap_samples(shared_data: Path, tmp_path: Path):
    p = shared_data / "rtabmap_loop_closure_samples" / "samples"
    if not p.is_dir():
        pytest.skip(f"shared data {p} not present")
    ds = build_dataset("folder", p, camera=write_camera(tmp_path / "cam.yaml", 512, 384))
    assert len(ds) == 84 and ds._files[9].name == "10.jpg" and ds._files[-1].name == "84.jpg"
    assert ds[83].rgb.shape == (384, 512, 3)


def test_folder_errors(tmp_path: Path):
    with pytest.raises(DatasetError, match="nowhere: no such folder"):
        build_dataset("folder", tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty: no images"):
        build_dataset("folder", tmp_path / "empty")
    folder = make_folder(tmp_path / "seq")
    (folder / "camera.yaml").unlink()
    with pytest.raises(DatasetError, match="seq/camera.yaml: camera file not found"):
        build_dataset("folder", folder)


def test_folder_timestamps_mismatch_and_order(tmp_path: Path):
    folder = make_folder(tmp_path / "seq")
    (folder / "timestamps.txt").write_text("0.0\n0.1\n")
    with pytest.raises(DatasetError, match="timestamps.txt: 2 timestamps for 3 images"):
        build_dataset("folder", folder)
    (folder / "timestamps.txt").write_text("0.0\n0.1\n0.1\n")
    with pytest.raises(DatasetError, match="timestamps.txt: timestamps out of order"):
        build_dataset("folder", folder)


def test_folder_bad_images(tmp_path: Path):
    folder = make_folder(tmp_path / "seq")
    cv2.imwrite(str(folder / "img2.jpg"), np.zeros((H, W + 1, 3), np.uint8))
    (folder / "img10.png").write_bytes(b"\x89PNG broken")
    ds = build_dataset("folder", folder)
    with pytest.raises(DatasetError, match="img2.jpg: image is 65x48, expected 64x48"):
        ds[1]
    with pytest.raises(DatasetError, match="img10.png: cannot read image"):
        ds[2]


def test_video_sequential_and_seek(tmp_path: Path):
    video = make_video(tmp_path / "clip.avi")
    write_camera(tmp_path / "clip.yaml")
    ds = build_dataset("video", video)
    assert len(ds) == 6 and ds.sequence == "clip" and ds.fps == pytest.approx(10.0)
    np.testing.assert_allclose(ds.timestamps_s, np.arange(6) / 10)
    means = [float(f.rgb.mean()) for f in ds]
    np.testing.assert_allclose(means, 20 + 40 * np.arange(6), atol=4)  # MJPG is lossy
    f = ds[4]  # jump back: seeks
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8 and abs(f.rgb.mean() - 180) < 4
    assert abs(ds[1].rgb.mean() - 60) < 4 and abs(ds[2].rgb.mean() - 100) < 4


def test_video_camera_fallback_and_fps_option(tmp_path: Path):
    video = make_video(tmp_path / "clip.avi", n=3)
    write_camera(tmp_path / "camera.yaml")
    ds = build_dataset("video", video, fps=5)
    assert ds.timestamps_s.tolist() == [0.0, 0.2, 0.4]


def test_video_errors(tmp_path: Path):
    with pytest.raises(DatasetError, match="nope.avi: no such video file"):
        build_dataset("video", tmp_path / "nope.avi")
    video = make_video(tmp_path / "clip.avi", n=2)
    with pytest.raises(DatasetError, match=r"clip.avi: no camera file; expected .*clip.yaml or .*camera.yaml"):
        build_dataset("video", video)
    bogus = tmp_path / "bogus.avi"
    bogus.write_text("this is not a video\n")
    write_camera(tmp_path / "camera.yaml")
    with pytest.raises(DatasetError, match="bogus.avi: OpenCV (cannot open|decodes no frames)"):
        build_dataset("video", bogus)


def test_video_size_mismatch(tmp_path: Path):
    video = make_video(tmp_path / "clip.avi", n=2)
    # The camera file is what disagrees with the video, so it is the one named.
    with pytest.raises(DatasetError, match=r"small.yaml: camera is 32x24, but the images are 64x48 \(.*clip.avi\)"):
        build_dataset("video", video, camera=write_camera(tmp_path / "small.yaml", 32, 24))
