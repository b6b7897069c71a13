"""TFDS feature connectors shared by the builders in ``data/``."""

from __future__ import annotations

import zlib

import numpy as np
import tensorflow_datasets as tfds


class FastZlibTensor(tfds.features.Tensor):
    """A zlib-encoded ``Tensor`` written at compression level 1 instead of tfds' default 6.

    Depth maps are noisy floats: level 6 costs ~8 ms per 224x224 map (and far more at
    Jacquard's 1024x1024) for files only ~20% smaller than level 1, which takes ~1.3 ms.
    The stored bytes are ordinary zlib streams, so decoding is ``Tensor``'s own.
    """

    def __init__(self, *, shape, dtype, doc=None):
        super().__init__(shape=shape, dtype=dtype, encoding=tfds.features.Encoding.ZLIB, doc=doc)
        # Does the shape / dtype checks and the (value, shape) layout for dynamic shapes.
        self._plain = tfds.features.Tensor(
            shape=shape, dtype=dtype, encoding=tfds.features.Encoding.BYTES
        )

    def encode_example(self, example_data):
        out = self._plain.encode_example(example_data)
        if isinstance(out, dict):  # dynamic shape: {"value": bytes, "shape": shape}
            return {**out, "value": zlib.compress(out["value"], 1)}
        return zlib.compress(out, 1)

    @classmethod
    def from_json_content(cls, value) -> FastZlibTensor:
        base = tfds.features.Tensor.from_json_content(value)
        return cls(shape=base.shape, dtype=base.dtype)


def depth_feature() -> FastZlibTensor:
    """(H, W) float32 depth in metres, holes inpainted (see ``hmt_jax.data.raw.prepare_depth``)."""
    return FastZlibTensor(shape=(None, None), dtype=np.float32)


def valid_feature() -> FastZlibTensor:
    """(H, W) bool: True where the sensor gave a depth reading (before inpainting)."""
    return FastZlibTensor(shape=(None, None), dtype=np.bool_)
