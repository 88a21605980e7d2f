"""Shared test fixtures. ``SHARED`` is the read-only folder beside the repository."""
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip("the shared/ folder beside the repository is not present")
    return SHARED
