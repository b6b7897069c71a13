"""The package as a user installs it: a wheel built from this checkout, installed in a fresh
virtual environment outside the repository, builds a dataset and trains; the robot side
(an exported model, the predictor and the planner) runs with jax, numpy and OpenCV only."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hmt_jax.testing import REPO

# What the robot side needs besides hmt_jax itself: jax (with jaxlib and what they depend
# on, scipy among them; flatbuffers is what jax.export reads a serialized program with),
# numpy and OpenCV.
DEPLOY_REQUIREMENTS = ("jax==0.10.2", "jaxlib==0.10.2", "numpy", "opencv-python-headless",
                       "flatbuffers")  # fmt: skip
TRAINING_ONLY = ("tensorflow_datasets", "grain", "flax", "optax", "orbax", "tensorboardX",
                 "pybullet", "tqdm", "etils")  # fmt: skip


def _run(cmd, cwd, env=None, timeout=900) -> str:
    out = subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert out.returncode == 0, f"{cmd}:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout


def _clean_env() -> dict:
    """The environment without what points Python at this checkout."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "XLA_FLAGS")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", out, REPO], cwd=out)
    (whl,) = out.glob("hmt_jax-*.whl")
    return whl


def test_a_wheel_outside_the_repository_builds_synthetic_grasp_and_trains(wheel, tmp_path):
    """The installed package (not the clone) holds the dataset builders: a venv with the
    wheel alone, run from a folder outside the repository, builds synthetic_grasp and trains
    two steps of GG-CNN2."""
    venv = tmp_path / "venv"
    # The dependencies come from this environment (--system-site-packages); hmt_jax from
    # the wheel, installed into the venv, which Python searches first.
    _run([sys.executable, "-m", "venv", "--system-site-packages", venv], cwd=tmp_path)
    py = venv / "bin" / "python"
    _run([py, "-m", "pip", "install", "-q", "--no-deps", wheel], cwd=tmp_path, env=_clean_env())
    script = textwrap.dedent(
        """
        import json, sys
        import hmt_jax, hmt_jax.datasets
        assert "site-packages" in hmt_jax.__file__, hmt_jax.__file__
        assert "site-packages" in hmt_jax.datasets.__path__[0], hmt_jax.datasets.__path__
        from hmt_jax.config import Config
        from hmt_jax.data import prepare
        from hmt_jax.train.trainer import train_and_evaluate
        prepare("synthetic_grasp", "tfds", config="smoke")
        # GG-CNN2 compiles in seconds (the tiny HMT in tens): what is tested is the install.
        cfg = Config.create(dataset="synthetic_grasp", dataset_config="smoke", data_dir="tfds",
                     model="ggcnn2", preset="tiny", batch_size=2, epochs=1,
                     max_steps_per_epoch=2, lr=1e-3)
        report = train_and_evaluate(cfg, "run")
        print(json.dumps({"file": hmt_jax.__file__, "step": report["step"]}))
        """
    )
    out = _run([py, "-c", script], cwd=tmp_path, env=_clean_env())
    assert '"step": 2' in out.splitlines()[-1]
    assert (tmp_path / "tfds" / "synthetic_grasp" / "smoke").is_dir()


def test_an_export_is_served_by_jax_numpy_and_opencv_only(wheel, tmp_path):
    """A venv without system packages, holding hmt_jax (no dependencies) and the deploy
    requirements: the predictor loads a .hmt export, predicts and the planner plans, and
    none of the training-side packages is installed or imported."""
    from flax import nnx

    from hmt_jax.config import Config
    from hmt_jax.deploy.export import export_model
    from hmt_jax.train.trainer import build_model

    cfg = Config.create(preset="tiny", image_size=64)
    model = build_model(cfg, rngs=nnx.Rngs(0))
    model.eval()
    path = export_model(model, cfg, tmp_path / "tiny.hmt", platforms=("cpu",))
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", venv], cwd=tmp_path)
    py = venv / "bin" / "python"
    env = _clean_env()
    _run([py, "-m", "pip", "install", "-q", *DEPLOY_REQUIREMENTS], cwd=tmp_path, env=env)
    _run([py, "-m", "pip", "install", "-q", "--no-deps", wheel], cwd=tmp_path, env=env)
    script = textwrap.dedent(
        f"""
        import importlib.util, sys
        import numpy as np
        from hmt_jax import CameraModel, GraspPlanner, GraspPredictor
        p = GraspPredictor.from_export({str(path)!r})
        depth = np.full((120, 160), 0.75, np.float32)
        depth[50:70, 70:90] = 0.70
        rgb = np.full((120, 160, 3), 100, np.uint8)
        g = p.predict(rgb=rgb, depth=depth)
        pose = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.75], [0, 0, 0, 1.0]])
        cam = CameraModel(fx=200.0, fy=200.0, cx=79.5, cy=59.5, cam_to_base=pose)
        GraspPlanner().plan(g, depth, cam)
        installed = [m for m in {TRAINING_ONLY!r} if importlib.util.find_spec(m) is not None]
        loaded = [m for m in {TRAINING_ONLY!r} if m in sys.modules]
        print(g.maps["q"].shape, installed, loaded)
        """
    )
    out = _run([py, "-c", script], cwd=tmp_path, env=env).splitlines()[-1]
    assert out == "(64, 64) [] []", out
