"""Shared test helpers: fixture paths and the ../shared data the brief puts beside the repo."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
# The real Jacquard sample pack lives beside the repository and is never copied into it.
SHARED = Path(os.environ.get("HMT_SHARED", REPO.parent / "shared"))
JACQUARD_SAMPLES = SHARED / "data" / "jacquard_samples"


def fixture_paths(kind_prefix: str = "") -> list[Path]:
    return sorted(p for p in FIXTURES.glob("*.npz") if p.name.startswith(kind_prefix))


@pytest.fixture(scope="session")
def jacquard_samples() -> Path:
    if not JACQUARD_SAMPLES.is_dir():
        pytest.skip(f"real Jacquard samples not found at {JACQUARD_SAMPLES} (../shared absent)")
    return JACQUARD_SAMPLES
