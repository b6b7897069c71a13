"""hmt-jax: HMT-Grasp (Xiong & Kasaei) in JAX/Flax NNX.

Subpackages:
  grasp   -- grasp geometry, rectangle IoU, matching, post-processing, targets, readers.
  ops     -- the selective scan (several implementations behind one op) and SS2D plumbing.
  models  -- Swin, DoubleConv, VMamba SS2D/VSS blocks and the HMT network.
  data    -- input pipelines over the TFDS builders in ``data/``.
  tools   -- command-line tools (``python -m hmt_jax.tools.parity``).
"""

__version__ = "0.1.0"
