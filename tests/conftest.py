"""Shared test fixtures. ``METADRIVE_DATA`` holds the MetaDrive reference recordings
(``tests/data/metadrive/README.md`` says what each file is and how it was recorded).

The suite shares one persistent compilation cache (``.pytest_cache/xla``, unless
``LSTC_JAX_CACHE`` says otherwise) between its worker processes and the command-line runs it
starts, so a program two of them compile is compiled once."""
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
METADRIVE_DATA = REPO / "tests" / "data" / "metadrive"

os.environ.setdefault("LSTC_JAX_CACHE", str(REPO / ".pytest_cache" / "xla"))


def pytest_configure(config):
    from lstc_jax import compile_cache

    compile_cache.enable()


@pytest.fixture(scope="session")
def metadrive_data() -> Path:
    """The folder of MetaDrive recordings; a missing folder fails the tests that need it."""
    assert METADRIVE_DATA.is_dir(), f"{METADRIVE_DATA} is missing (it is part of the repository)"
    return METADRIVE_DATA
