"""Fixtures of the builder tests in data/*/ (the shared ones are in the root conftest.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from hmt_jax.testing import REPO


@pytest.fixture
def dummy_copy(tmp_path):
    """Copy of ``data/<name>/dummy_data`` in a temporary folder, to damage in a test."""

    def make(name: str) -> Path:
        dst = tmp_path / f"{name}_manual"
        shutil.copytree(REPO / "data" / name / "dummy_data", dst)
        return dst

    return make
