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

import importlib.util  # noqa: E402
import sys  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

from hmt_jax.testing import JACQUARD_SAMPLES, REPO  # noqa: E402


def _bind_checkout_datasets() -> None:
    # hmt_jax.datasets is the data/ folder (pyproject's package-dir). An editable install of
    # another checkout (a git worktree run with PYTHONPATH=<it>) maps it to that checkout's
    # builders while hmt_jax is this one's: the builders under test must be this one's.
    init = REPO / "data" / "__init__.py"
    spec = importlib.util.find_spec("hmt_jax.datasets")
    if spec is None or Path(spec.origin).resolve() == init.resolve():
        return
    spec = importlib.util.spec_from_file_location(
        "hmt_jax.datasets", init, submodule_search_locations=[str(init.parent)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules["hmt_jax.datasets"] = module
    spec.loader.exec_module(module)


_bind_checkout_datasets()

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


@pytest.fixture(scope="session")
def jacquard_samples() -> Path:
    if not JACQUARD_SAMPLES.is_dir():
        pytest.skip(f"real Jacquard samples not found at {JACQUARD_SAMPLES} (../shared absent)")
    return JACQUARD_SAMPLES
