"""GR-ConvNet and GG-CNN2: the reference's output sizes, parameter counts, train/eval modes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmt_jax.models.grconvnet import GGCNN2, GRConvNet, build_baseline, num_params


def test_grconvnet_matches_reference_sizes():
    model = GRConvNet(4, rngs=nnx.Rngs(0))
    # grconvnet3 with 4 input channels and channel_size 32 has 1,900,900 parameters in torch
    # (conv weights + biases + BatchNorm affine); running stats are not parameters.
    assert num_params(model) == 1_900_900
    model.eval()
    y = model(jnp.ones((1, 224, 224, 4)))
    assert y.shape == (1, 224, 224, 4) and y.dtype == jnp.float32


def test_ggcnn2_output_and_size():
    model = GGCNN2(1, rngs=nnx.Rngs(0))
    # 11x11x1x16+16, 5x5x16x16+16 (x3), 5x5x16x32+32, 5x5x32x32+32, 3x3 transposed 32->16 and
    # 16->16 (+16 each), four 1x1 heads (16+1 each).
    want = (121 * 16 + 16) + 3 * (25 * 256 + 16) + (25 * 16 * 32 + 32) + (25 * 32 * 32 + 32)
    want += (9 * 32 * 16 + 16) + (9 * 16 * 16 + 16) + 4 * (16 + 1)
    assert num_params(model) == want
    y = model(jnp.ones((2, 64, 96, 1)))
    assert y.shape == (2, 64, 96, 4)
    with pytest.raises(ValueError, match=r"\(B, H, W, 1\) with H, W divisible by 4"):
        model(jnp.ones((1, 62, 64, 1)))


def test_grconvnet_dropout_only_in_train_mode_and_gradients_finite():
    model = GRConvNet(1, channel_size=8, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(1), (2, 32, 32, 1))
    model.eval()
    a, b = model(x), model(x)
    np.testing.assert_array_equal(a, b)
    model.train()
    c, d = model(x), model(x)
    assert not np.allclose(c, d)  # dropout masks differ between calls

    def loss(m):
        return jnp.mean(m(x) ** 2)

    grads = nnx.grad(loss)(model)
    leaves = jax.tree.leaves(grads)
    assert leaves and all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert any(float(jnp.max(jnp.abs(g))) > 0 for g in leaves)


def test_build_baseline_names():
    assert isinstance(build_baseline("ggcnn2", 3, rngs=nnx.Rngs(0)), GGCNN2)
    with pytest.raises(ValueError, match="unknown baseline 'resnet'"):
        build_baseline("resnet", 3, rngs=nnx.Rngs(0))
