"""Helpers shared by the test suites (tests/, data/*/): paths of the reference fixtures and of
the ../shared data beside the repository, the C++-compiler marker, child-process launchers
for multi-device and signal tests, and the tiny export model. Pytest fixtures are in the
repository's root conftest.py; test modules import these names from here.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# Where the native C++ scan kernel can be built: a CPU backend and the compiler it uses.
HAVE_CXX = jax.default_backend() == "cpu" and shutil.which(os.environ.get("CXX", "c++")) is not None
needs_cxx = pytest.mark.skipif(
    not HAVE_CXX, reason="no C++ compiler ($CXX / c++): 'native' cannot be built"
)


def two_cpu_devices_env() -> dict:
    """The environment of a subprocess whose JAX has two CPU devices (the count is fixed
    when jax starts, so multi-device checks run in a child process)."""
    return {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
        "JAX_PLATFORMS": "cpu",
    }


# train.py in a child process with a hook (train.main's on_step) that, after step AT, sends
# the process the signal HOW: SIGKILL once the latest checkpoint is on disk (no cleanup runs,
# as with a machine that dies), or SIGINT / SIGTERM at once (a save may be in flight).
TRAIN_WITH_SIGNAL = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
import train
from hmt_jax import cli

at, how = int(sys.argv[2]), getattr(signal, sys.argv[3])
# As in a terminal: a shell's background job (CI, this test's parent) starts ignoring SIGINT.
signal.signal(signal.SIGINT, signal.default_int_handler)

def hook(step, checkpoints):
    if step == at:
        if how == signal.SIGKILL:
            checkpoints.wait_until_finished()
        os.kill(os.getpid(), how)

sys.exit(cli.run(lambda argv: train.main(argv, on_step=hook), sys.argv[4:], prog="train.py"))
"""


def train_with_signal(args, at: int, how: str, timeout: int = 900):
    """Runs train.py ``args`` in a child process that gets signal ``how`` after step ``at``."""
    return subprocess.run(
        [sys.executable, "-c", TRAIN_WITH_SIGNAL, str(REPO), str(at), how, *map(str, args)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def bind_checkout_datasets() -> None:
    """Makes ``hmt_jax.datasets`` this checkout's data/ folder (pyproject's package-dir)
    where an editable install of another checkout maps it to that one's builders: a git
    worktree run with PYTHONPATH=<it> gets hmt_jax from the worktree but the builders from
    the installed checkout, and the builders under test must be the worktree's."""
    import importlib.util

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


FIXTURES = REPO / "tests" / "fixtures"
# The real Jacquard sample pack lives beside the repository and is never copied into it.
SHARED = Path(os.environ.get("HMT_SHARED", REPO.parent / "shared"))
JACQUARD_SAMPLES = SHARED / "data" / "jacquard_samples"


def fixture_paths(kind_prefix: str = "") -> list[Path]:
    return sorted(p for p in FIXTURES.glob("*.npz") if p.name.startswith(kind_prefix))


def tiny_export_model():
    """(model, config): the tiny preset in eval mode, its quality head steepened and lifted:
    a random network's quality map never reaches the 0.2 peak threshold, and the exports'
    in-graph top-k needs peaks to find."""
    from flax import nnx

    from hmt_jax.config import Config
    from hmt_jax.train.trainer import build_model

    config = Config.create(preset="tiny")
    model = build_model(config, rngs=nnx.Rngs(0))
    model.eval()
    heads = model.decoder.heads
    heads.kernel[...] = heads.kernel[...].at[..., 0].multiply(30.0)
    heads.bias[...] = heads.bias[...].at[0].set(0.3)
    return model, config


def peak_images(n):
    """(n, 64, 64, 4) inputs for tiny_export_model; seeds 0 and 1 each give a peak."""
    keys = [jax.random.key(s) for s in range(n)]
    return np.stack([np.asarray(jax.random.normal(k, (64, 64, 4))) for k in keys])


def assert_matches_live(got, live, rel):
    """An export's outputs against the live model's: maps within ``rel`` of each map's
    largest magnitude, the same peaks, angle/width at them and corners likewise."""
    for k in ("q", "angle", "width"):
        scale = np.abs(live[k]).max()
        np.testing.assert_allclose(got[k], live[k], rtol=0, atol=rel * scale, err_msg=k)
    g, lg = got["grasps"], live["grasps"]
    assert g.shape == lg.shape
    np.testing.assert_array_equal(np.isnan(g), np.isnan(lg))
    assert np.isfinite(lg[..., 0]).any(), "no peak at all: the grasp comparison says nothing"
    # The peaks are the same pixels (a rounding-level change in q could only move a peak
    # between two candidates equal to 1e-7 of scale); angle and width at them agree as the
    # maps do.
    np.testing.assert_array_equal(g[..., :2], lg[..., :2])
    for i, k in ((2, "angle"), (3, "width"), (4, "width")):
        atol = rel * np.abs(live[k]).max()
        np.testing.assert_allclose(g[..., i], lg[..., i], rtol=0, atol=atol)
    np.testing.assert_allclose(got["corners"], live["corners"], rtol=0, atol=rel * 64)


BOX_URDF = """<?xml version="1.0"?>
<robot name="box"><link name="base">
  <contact><lateral_friction value="0.8"/></contact>
  <inertial><mass value="0.2"/><inertia ixx="2e-4" ixy="0" ixz="0" iyy="2e-4" iyz="0" izz="2e-4"/>
  </inertial>
  <visual><geometry><box size="{0} {1} {2}"/></geometry>
    <material name="red"><color rgba="0.8 0.2 0.2 1"/></material></visual>
  <collision><geometry><box size="{0} {1} {2}"/></geometry></collision>
</link></robot>
"""


def box_object(objects_dir: Path, size: tuple[float, float, float], name: str = "box") -> Path:
    """Writes ``objects_dir/name/model.urdf``: a box of ``size`` (x, y, z metres), 0.2 kg,
    friction 0.8, for the simulator's ``--objects-dir``; -> ``objects_dir``."""
    d = Path(objects_dir) / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "model.urdf").write_text(BOX_URDF.format(*size))
    return Path(objects_dir)
