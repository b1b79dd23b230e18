"""Fixtures shared by several test files."""

import os
from pathlib import Path

import pytest


def find_shared_data() -> Path:
    """``../shared/data`` beside the repository (or $SEMSLAM_SHARED_DATA); may not exist."""
    env = os.environ.get("SEMSLAM_SHARED_DATA")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[1]
    for parent in repo.parents:
        cand = parent / "shared" / "data"
        if cand.is_dir():
            return cand
    return repo.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder (tests using it skip when absent)."""
    return find_shared_data()
