"""Where the shared read-only data and weights live: ``../shared`` beside the repository.

``$SEMSLAM_SHARED`` overrides it; otherwise the first ancestor folder of the repository that holds
a ``shared/`` folder is used (so a clone anywhere below the project root still finds it).
"""

from __future__ import annotations

import os
from pathlib import Path


def project_weights_dir() -> Path:
    """``weights/`` at the repository root: what the project trains itself (committed, see its MODEL_CARD.md)."""
    return Path(__file__).resolve().parents[1] / "weights"


DEFAULT_DEPTH_WEIGHTS = "depth_mobilenet_kitti.pth"
"""File name of the shipped depth network in ``weights/`` (trained by ``configs/train_depth_default.yaml``)."""


def default_depth_weights() -> Path | None:
    """The shipped depth network ``weights/depth_mobilenet_kitti.pth`` (see weights/MODEL_CARD.md), or
    None when this checkout has no such file."""
    p = project_weights_dir() / DEFAULT_DEPTH_WEIGHTS
    return p if p.is_file() else None


def shared_dir() -> Path:
    """The shared folder (may not exist: callers check and explain what is missing)."""
    env = os.environ.get("SEMSLAM_SHARED")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[1]
    for parent in repo.parents:
        if (parent / "shared").is_dir():
            return parent / "shared"
    return repo.parent / "shared"


def shared_dataset(name: str) -> Path | None:
    """The shared data set ``name`` (``<shared>/data/<name>``), or None when it is not on this machine."""
    path = shared_dir() / "data" / name
    return path if path.is_dir() else None
