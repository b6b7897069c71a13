"""Pytest set-up shared by tests/ and data/*/ (helpers importable from ``hmt_jax.testing``)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

# One persistent XLA compilation cache for the whole run, shared with the subprocesses the
# end-to-end tests start and with pytest-xdist workers: the tiny HMT train step takes tens of
# seconds to compile on 2 cores and seconds to load. Set before JAX reads its configuration.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(Path(tempfile.gettempdir()) / "hmt_jax_test_jit_cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import jax  # noqa: E402
import pytest  # noqa: E402

from hmt_jax.testing import JACQUARD_SAMPLES, bind_checkout_datasets  # noqa: E402

bind_checkout_datasets()

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


@pytest.fixture(scope="session")
def jacquard_samples() -> Path:
    if not JACQUARD_SAMPLES.is_dir():
        pytest.skip(f"real Jacquard samples not found at {JACQUARD_SAMPLES} (../shared absent)")
    return JACQUARD_SAMPLES


@pytest.fixture(scope="session")
def smoke_data_dir(tmp_path_factory) -> Path:
    """A TFDS data dir holding ``synthetic_grasp`` ``smoke`` (48 scenes), built once per test
    process for every module that trains on it; tests read it and never write into it."""
    from hmt_jax.data import prepare

    d = tmp_path_factory.mktemp("tfds")
    prepare("synthetic_grasp", d, None, "smoke")
    return d
