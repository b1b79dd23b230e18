"""Fixtures shared by several test files."""

import hashlib
import os
import socket
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

# No test downloads anything: weights are looked up offline (subprocesses inherit this), and any
# connection beyond the loopback interface fails loudly (the weights tests serve files on 127.0.0.1).
os.environ["SEMSLAM_OFFLINE"] = "1"
# Depth checkpoints the tests make are exported for onnxruntime into a folder of this session, not ~/.cache.
os.environ.setdefault("SEMSLAM_ONNX_CACHE", tempfile.mkdtemp(prefix="semslam-onnx-"))
_LOOPBACK = ("127.0.0.1", "::1", "localhost")
_real_connect, _real_connect_ex = socket.socket.connect, socket.socket.connect_ex


def _check_loopback(sock: socket.socket, address) -> None:
    if sock.family in (socket.AF_INET, socket.AF_INET6) and address[0] not in _LOOPBACK:
        raise OSError(f"tests make no network traffic: connection to {address!r} refused")


def _connect(self, address):
    _check_loopback(self, address)
    return _real_connect(self, address)


def _connect_ex(self, address):
    _check_loopback(self, address)
    return _real_connect_ex(self, address)


socket.socket.connect, socket.socket.connect_ex = _connect, _connect_ex


@dataclass
class Result:
    """What a ``semslam`` command did: exit code, stdout, stderr."""

    code: int
    out: str
    err: str


def run_cli(capsys, *args) -> Result:
    """``semslam ARGS`` in this process through ``app.cli.main`` (the console script's entry point)."""
    from app import cli

    argv = sys.argv
    sys.argv = ["semslam", *map(str, args)]
    try:
        with pytest.raises(SystemExit) as e:
            cli.main()
    finally:
        sys.argv = argv
    cap = capsys.readouterr()
    return Result(int(e.value.code or 0), cap.out, cap.err)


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
