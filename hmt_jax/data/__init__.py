"""Grasp datasets: TFDS builders by name, transforms, splits and grain input pipelines."""

from hmt_jax.data.builders import (
    BUILDERS,
    build_summary,
    builder_class,
    data_source,
    load_builder,
    prepare,
)

__all__ = ["BUILDERS", "build_summary", "builder_class", "data_source", "load_builder", "prepare"]
