"""The viewer interface the run loop talks to. The core never calls a viewer.

``NullViewer`` does nothing (tests, ``--no-viz``); the rerun viewer implements the same methods.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from slam.frontend import FrameResult
from slam.types import Camera, Frame


class Viewer(Protocol):
    def start(self, camera: Camera, gt_poses: np.ndarray | None) -> None:
        """Called once before the first frame."""

    def update(self, frame: Frame, result: FrameResult, depth_m: np.ndarray, state: "RunState") -> None:
        """Called after every frame with its result and the run's state."""

    def close(self) -> None:
        """Called once at the end (also after a crash or Ctrl-C)."""


class RunState(Protocol):
    """What a viewer may read from the running pipeline (see ``app.pipeline.Pipeline``)."""

    system: object
    trajectory: list


class NullViewer:
    """A viewer that shows nothing."""

    def start(self, camera: Camera, gt_poses: np.ndarray | None) -> None:
        pass

    def update(self, frame: Frame, result: FrameResult, depth_m: np.ndarray, state) -> None:
        pass

    def close(self) -> None:
        pass
