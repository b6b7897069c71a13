"""synthetic_grasp: seeded procedural tabletop RGB-D grasp scenes, built with no download.

Configs (the paper's real-robot tables): ``light`` (5 objects, the default), ``single``
(1 object, Cornell-like), ``moderate`` (10) and ``heavy`` (20); 2000 scenes each at 224x224;
``clutter`` (1-15 objects that may touch, some tall, grasps kept only where the robot hand
fits: the clutter-clearing model's data); plus ``smoke``, 48 light-clutter scenes for tests
and quick checks.
The scenes come from ``hmt_jax.data.synthetic`` (see its docstring for the geometry, the
sensor model and the grasp rule). Build::

    from hmt_jax.data import prepare
    prepare("synthetic_grasp", data_dir="~/tensorflow_datasets")          # config "light"
    prepare("synthetic_grasp", data_dir="...", config="heavy")
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os

import numpy as np
import tensorflow_datasets as tfds

from hmt_jax.data import features, raw
from hmt_jax.data.builders import GraspBuilder
from hmt_jax.data.synthetic import CONFIGS, SHAPES, SceneConfig, SceneGenerator


@dataclasses.dataclass
class SyntheticConfig(tfds.core.BuilderConfig):
    """A scene family; ``scenes`` is the :class:`SceneConfig` it renders."""

    scenes: SceneConfig | None = None


def _config(sc: SceneConfig, description: str) -> SyntheticConfig:
    return SyntheticConfig(name=sc.name, description=description, scenes=sc)


_GEN: SceneGenerator | None = None  # one per rendering process


def _init_worker(sc: SceneConfig) -> None:
    global _GEN
    _GEN = SceneGenerator(sc)


def _render(i: int) -> dict:
    """Scene ``i`` as a TFDS example plus its counts (runs in a worker process)."""
    s = _GEN.scene(i)
    depth, valid = raw.prepare_depth(s.depth, f"scene {i}")
    example = {
        "image_id": f"{_GEN.config.name}_{i:05d}",
        "object_id": i,
        "rgb": raw.encode_png(s.rgb),
        "depth": depth,
        "depth_valid": valid,
        "grasps": s.points,
        "grasp_object": s.grasp_object,
        "mask": raw.encode_png(s.labels),
        "object_shape": s.object_shape,
        "object_height": s.object_height,
    }
    return {"example": example, "grasps": len(s.points), "rejected": s.dropped}


def _workers(num_images: int) -> int:
    # Rendering and PNG encoding run in worker processes while TFDS serialises in this one.
    if num_images < 200:
        return 0
    return min(4, os.cpu_count() or 1)


class Builder(GraspBuilder, tfds.core.GeneratorBasedBuilder):
    """Procedural tabletop grasp scenes (RGB, depth in metres, antipodal grasp rectangles)."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}
    BUILDER_CONFIGS = [
        _config(CONFIGS["light"], "Light clutter: 5 objects per scene."),
        _config(CONFIGS["single"], "One object per scene (Cornell-like)."),
        _config(CONFIGS["moderate"], "Moderate clutter: 10 objects per scene."),
        _config(CONFIGS["heavy"], "Heavy clutter: 20 objects per scene."),
        _config(CONFIGS["smoke"], "48 light-clutter scenes for tests and quick checks."),
        _config(
            CONFIGS["clutter"],
            "1-15 objects that may touch, some tall; grasps kept where the hand's fingers and "
            "palm fit.",
        ),
    ]
    DEFAULT_CONFIG_NAME = "light"

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict(
                {
                    "image_id": tfds.features.Text(),
                    # Objects are generated afresh for every scene, so the scene index is the
                    # object identity: object-wise and image-wise splits coincide.
                    "object_id": np.int32,
                    "rgb": tfds.features.Image(shape=(None, None, 3)),
                    "depth": features.depth_feature(),
                    "depth_valid": features.valid_feature(),
                    "grasps": tfds.features.Tensor(shape=(None, 4, 2), dtype=np.float32),
                    "grasp_object": tfds.features.Tensor(shape=(None,), dtype=np.int32),
                    "mask": tfds.features.Image(shape=(None, None, 1)),
                    "object_shape": tfds.features.Tensor(shape=(None,), dtype=np.int32),
                    "object_height": tfds.features.Tensor(shape=(None,), dtype=np.float32),
                }
            ),
            metadata=tfds.core.MetadataDict(shape_names=list(SHAPES)),
            disable_shuffling=True,  # record i is scene i (see hmt_jax.data.builders)
        )

    def _split_generators(self, dl_manager):
        del dl_manager  # generated, nothing to download
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        sc = self.builder_config.scenes
        workers = _workers(sc.num_images)
        if workers:
            # Not fork: a forked OpenCV thread pool can hang in the child.
            ctx = multiprocessing.get_context("spawn")
            pool = ctx.Pool(workers, initializer=_init_worker, initargs=(sc,))
            results = pool.imap(_render, range(sc.num_images), chunksize=8)
        else:
            pool = None
            _init_worker(sc)
            results = map(_render, range(sc.num_images))
        image_ids, object_ids = [], []
        try:
            for i, r in enumerate(results):
                image_ids.append(r["example"]["image_id"])
                object_ids.append(i)
                self.summary.count("grasps", r["grasps"])
                self.summary.count("grasps_rejected", r["rejected"])
                self.summary.written += 1
                yield i, r["example"]
        finally:
            if pool is not None:
                pool.terminate()
        self._finish({"image_id": image_ids, "object_id": object_ids, "groups": object_ids})
