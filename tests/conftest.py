"""Shared test fixtures. ``METADRIVE_DATA`` holds the MetaDrive reference recordings
(``tests/data/metadrive/README.md`` says what each file is and how it was recorded)."""
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
METADRIVE_DATA = REPO / "tests" / "data" / "metadrive"


@pytest.fixture(scope="session")
def metadrive_data() -> Path:
    """The folder of MetaDrive recordings; a missing folder fails the tests that need it."""
    assert METADRIVE_DATA.is_dir(), f"{METADRIVE_DATA} is missing (it is part of the repository)"
    return METADRIVE_DATA
