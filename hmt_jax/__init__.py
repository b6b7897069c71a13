"""hmt-jax: HMT-Grasp (Xiong & Kasaei) in JAX/Flax NNX.

Subpackages:
  grasp   -- grasp geometry, rectangle IoU, matching, post-processing, targets, readers.
  ops     -- the selective scan (several implementations behind one op) and SS2D plumbing.
  models  -- Swin, DoubleConv, VMamba SS2D/VSS blocks and the HMT network.
  data    -- input pipelines over the TFDS builders in ``data/``.
  tools   -- command-line tools (``python -m hmt_jax.tools.parity``).
  sim     -- the PyBullet grasping benchmark (``python -m hmt_jax.sim``).

On a robot: ``GraspPredictor`` (an exported model's grasps in pixels and metres) and
``GraspPlanner`` (which of them the hand can execute), numpy, OpenCV and jax only.
"""

__version__ = "0.1.0"

# The deployment entries, imported on first use so that `import hmt_jax` stays cheap:
#   from hmt_jax import GraspPredictor, CameraModel, GraspPlanner
_LAZY = {
    "GraspPredictor": "hmt_jax.deploy.predictor",
    "CameraModel": "hmt_jax.deploy.predictor",
    "GraspPlanner": "hmt_jax.deploy.planning",
    "HandGeometry": "hmt_jax.deploy.planning",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'hmt_jax' has no attribute {name!r}")
