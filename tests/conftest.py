"""Fixtures shared by several test files."""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder ``../shared/data`` beside the repository (tests using it skip when absent)."""
    return Path(__file__).resolve().parents[2] / "shared" / "data"
