"""Folder loader: any folder of images plus a camera YAML, for sequences with no dataset format."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from slam.datasets.base import (
    Dataset,
    check_camera_matches,
    check_image_size,
    check_timestamps,
    list_images,
    load_camera_yaml,
    read_image_rgb,
    read_times,
    register_dataset,
    require_dir,
)
from slam.errors import DatasetError
from slam.types import Frame

logger = logging.getLogger(__name__)


@register_dataset("folder")
class ImageFolder(Dataset):
    """The images in PATH (png, jpg, jpeg, bmp, ppm, pgm, tif; natural name order: 2 before 10).

    Options: ``camera``: camera YAML (see ``load_camera_yaml``), default ``PATH/camera.yaml``.
    ``fps``: frame rate in Hz for timestamps index / fps when there is no ``PATH/timestamps.txt``
    (one time in seconds per image, in image order). No depth and no GT.
    """

    def __init__(self, path: str | Path | None, sequence: str | None = None, *,
                 camera: str | Path | None = None, fps: float = 30.0):
        folder = require_dir(path, "a folder of images")
        self.sequence = sequence or folder.name
        self._files = list_images(folder)
        if not self._files:
            raise DatasetError(f"{folder}: no images (.png, .jpg, .jpeg, .bmp, .ppm, .pgm, .tif)")
        cam_path = folder / "camera.yaml" if camera is None else Path(camera)
        self.camera = load_camera_yaml(cam_path)
        check_camera_matches(read_image_rgb(self._files[0]), self.camera, self._files[0], cam_path)
        times_path = folder / "timestamps.txt"
        if times_path.is_file():
            t = read_times(times_path)
            if len(t) != len(self._files):
                raise DatasetError(f"{times_path}: {len(t)} timestamps for {len(self._files)} images; expected one per image")
        else:
            if not 0 < fps < float("inf"):
                raise DatasetError(f"{folder}: option fps={fps}; expected a frame rate in Hz > 0")
            t = np.arange(len(self._files)) / float(fps)
        self.timestamps_s = check_timestamps(t, times_path)
        self.gt_poses = None
        self.has_depth = False
        self.has_stereo = False
        logger.info("folder %s: %d images", folder, len(self._files))

    def __len__(self) -> int:
        return len(self._files)

    def _load(self, i: int) -> Frame:
        rgb = read_image_rgb(self._files[i])
        check_image_size(rgb, self.camera, self._files[i])
        return Frame(index=i, timestamp_s=float(self.timestamps_s[i]), rgb=rgb)
