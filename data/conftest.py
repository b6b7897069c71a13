"""Fixtures of the builder tests in data/*/ (tests/conftest.py does not reach this folder)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Same location rule as tests/conftest.py: the real samples live beside the repository.
SHARED = Path(os.environ.get("HMT_SHARED", REPO.parent / "shared"))
JACQUARD_SAMPLES = SHARED / "data" / "jacquard_samples"


@pytest.fixture(scope="session")
def jacquard_samples() -> Path:
    if not JACQUARD_SAMPLES.is_dir():
        pytest.skip(f"real Jacquard samples not found at {JACQUARD_SAMPLES} (../shared absent)")
    return JACQUARD_SAMPLES


@pytest.fixture
def dummy_copy(tmp_path):
    """Copy of ``data/<name>/dummy_data`` in a temporary folder, to damage in a test."""

    def make(name: str) -> Path:
        dst = tmp_path / f"{name}_manual"
        shutil.copytree(REPO / "data" / name / "dummy_data", dst)
        return dst

    return make
