"""Grasp datasets: TFDS builders by name, transforms, splits and grain input pipelines.

Builders (``data/<name>/``): ``synthetic_grasp`` (procedural, no download), ``sim_grasp``
(physics-labelled benchmark scenes, no download), ``cornell``, ``jacquard``, ``ocid_grasp``
(manual download). See docs/datasets.md.
"""

from hmt_jax.data.builders import (
    BUILDERS,
    DEFAULT_SPLIT,
    BuildSummary,
    GraspBuilder,
    build_summary,
    builder_class,
    data_source,
    load_builder,
    prepare,
)
from hmt_jax.data.pipeline import (
    EvalBatcher,
    EvalTransform,
    GraspTask,
    IndexedSource,
    TrainTransform,
    default_data_dir,
    eval_dataset,
    make_task,
    pad_batch,
    train_dataset,
)
from hmt_jax.data.raw import DataFileError
from hmt_jax.data.splits import SPLIT_KINDS, split_indices
from hmt_jax.data.transforms import MODALITIES, PROTOCOLS, Protocol

__all__ = [
    "BUILDERS",
    "DEFAULT_SPLIT",
    "MODALITIES",
    "PROTOCOLS",
    "SPLIT_KINDS",
    "BuildSummary",
    "DataFileError",
    "EvalBatcher",
    "EvalTransform",
    "GraspBuilder",
    "GraspTask",
    "IndexedSource",
    "Protocol",
    "TrainTransform",
    "build_summary",
    "builder_class",
    "data_source",
    "default_data_dir",
    "eval_dataset",
    "load_builder",
    "make_task",
    "pad_batch",
    "prepare",
    "split_indices",
    "train_dataset",
]
