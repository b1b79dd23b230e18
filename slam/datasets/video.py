"""Video loader: the frames of one video file that OpenCV can decode, plus a camera YAML."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from slam.datasets.base import Dataset, check_camera_matches, check_image_size, check_timestamps, load_camera_yaml, register_dataset
from slam.errors import DatasetError
from slam.types import Frame

logger = logging.getLogger(__name__)


@register_dataset("video")
class VideoFile(Dataset):
    """Frames of the video PATH, read in order (a non-sequential index seeks).

    Options: ``camera``: camera YAML (see ``load_camera_yaml``); default ``<video>.yaml`` beside
    the video, else ``camera.yaml`` in its folder. ``fps``: frame rate in Hz for the timestamps
    index / fps; default the container's rate (30 Hz if it has none). No depth and no GT.
    The frame count is found by grabbing every frame once, as the container's count can be wrong.
    """

    def __init__(self, path: str | Path | None, sequence: str | None = None, *,
                 camera: str | Path | None = None, fps: float | None = None):
        import cv2

        if path is None:
            raise DatasetError("no path given; expected a video file")
        self.path = Path(path).expanduser()
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: no such video file")
        self.sequence = sequence or self.path.stem
        if camera is None:
            candidates = [self.path.with_suffix(".yaml"), self.path.parent / "camera.yaml"]
            found = [c for c in candidates if c.is_file()]
            if not found:
                raise DatasetError(f"{self.path}: no camera file; expected {candidates[0]} or {candidates[1]}, or pass camera=<yaml>")
            camera = found[0]
        self.camera = load_camera_yaml(camera)
        if fps is not None and not 0 < fps < float("inf"):
            raise DatasetError(f"{self.path}: option fps={fps}; expected a frame rate in Hz > 0")

        cap = self._open()
        rate = float(fps) if fps is not None else float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not rate > 0:
            logger.warning("%s: no frame rate in the container, assuming 30 Hz", self.path)
            rate = 30.0
        n = 0
        try:
            while cap.grab():
                if n == 0:
                    ok, bgr = cap.retrieve()
                    if ok and bgr is not None:
                        check_camera_matches(bgr, self.camera, self.path, camera)
                n += 1
        finally:
            cap.release()
        if n == 0:
            raise DatasetError(f"{self.path}: OpenCV decodes no frames from this video")
        self.fps = rate
        self._n = n
        self.timestamps_s = check_timestamps(np.arange(n) / rate, self.path)
        self.gt_poses = None
        self.has_depth = False
        self.has_stereo = False
        self._cap = None
        self._next = 0
        logger.info("video %s: %d frames at %g Hz", self.path, n, rate)

    def _open(self):
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise DatasetError(f"{self.path}: OpenCV cannot open this video")
        return cap

    def __len__(self) -> int:
        return self._n

    def _load(self, i: int) -> Frame:
        import cv2

        # Keep the capture open; seek only when the caller jumps.
        if self._cap is None:
            self._cap, self._next = self._open(), 0
        if i != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            self._cap.release()
            self._cap = None
            raise DatasetError(f"{self.path}: cannot decode frame {i} of {self._n}")
        self._next = i + 1
        rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB) if bgr.ndim == 2 else np.ascontiguousarray(bgr[:, :, 2::-1])
        check_image_size(rgb, self.camera, self.path)
        return Frame(index=i, timestamp_s=float(self.timestamps_s[i]), rgb=rgb)

    def __del__(self):
        if getattr(self, "_cap", None) is not None:
            self._cap.release()
