"""TFDS builders of the grasp datasets, one folder each in the ``tfds new`` layout.

Load them by name with ``hmt_jax.data.load_builder`` / ``prepare`` / ``data_source``.
"""
