"""Fixtures shared by several test files."""

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest


def find_shared_data() -> Path:
    """``../shared/data`` beside the repository (or $SEMSLAM_SHARED_DATA); may not exist."""
    env = os.environ.get("SEMSLAM_SHARED_DATA")
    if env:
        return Path(env)
    from slam.paths import shared_dir

    return shared_dir() / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder (tests using it skip when absent)."""
    return find_shared_data()


class OraclePlaceEncoder:
    """A stand-in place encoder for tests: it proposes from ground-truth poses, not from pixels.

    The test registers each frame's image with its GT pose (``register(rgb, T_world_cam)``);
    ``encode`` looks the image up (by its bytes) and returns (position (3,), view direction (3,)).
    ``query`` scores every stored keyframe at once:
    ``exp(-|p_q - p_k| / distance_scale_m) * max(0, cos(angle between the view directions))``.
    """

    def __init__(self, distance_scale_m: float = 0.5):
        self.distance_scale_m = distance_scale_m
        self._poses: dict[bytes, np.ndarray] = {}
        self._ids: list[int] = []
        self._rows: list = []

    def register(self, rgb: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Remember that image rgb (H, W, 3) uint8 was taken at T_world_cam (4, 4)."""
        self._poses[hashlib.sha1(rgb.tobytes()).digest()] = T_world_cam

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        """(6,) position and view direction of a registered image."""
        T = self._poses[hashlib.sha1(rgb.tobytes()).digest()]
        return np.concatenate([T[:3, 3], T[:3, 2]])

    def add(self, kf_id: int, descriptor) -> None:
        self._ids.append(int(kf_id))
        self._rows.append(descriptor)

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not self._ids:
            return np.zeros(0, np.int64), np.zeros(0)
        D = np.array(self._rows)
        dist = np.linalg.norm(D[:, :3] - descriptor[:3], axis=1)
        cos = D[:, 3:] @ descriptor[3:]
        return np.array(self._ids, np.int64), np.exp(-dist / self.distance_scale_m) * np.maximum(cos, 0.0)


@pytest.fixture(scope="session")
def oracle_place_encoder() -> type:
    """The ``OraclePlaceEncoder`` class (a GT-pose stand-in for a place encoder)."""
    return OraclePlaceEncoder
