"""GR-ConvNet and GG-CNN2: the reference's output sizes, parameter counts, train/eval modes, and
the phase-decomposed transposed convolution against lax.conv_transpose."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmt_jax.models.grconvnet import (
    GGCNN2,
    ConvTranspose,
    GRConvNet,
    build_baseline,
    conv_transpose,
    conv_transpose_reference,
    num_params,
    xavier,
)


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


def _assert_close(got, want):
    # float32: the two paths sum the same products in another order, so they agree to a few
    # ulps of the largest term; 1e-5 of the output's scale leaves room for kernel gradients,
    # which sum B*H*W products.
    scale = float(jnp.max(jnp.abs(want)))
    assert got.shape == want.shape
    assert float(jnp.max(jnp.abs(got - want))) <= 1e-5 * scale, (
        float(jnp.max(jnp.abs(got - want))),
        scale,
    )


# (H, W, C_in, C_out, k, stride, padding, output_padding): GR-ConvNet's conv4 / conv5 / conv6
# and GG-CNN2's t1 at small odd and even sizes, stride 3 and a kernel shorter than 2 strides.
CASES = [
    (7, 9, 3, 5, 4, 2, 1, 1),
    (6, 5, 2, 3, 4, 2, 2, 1),
    (9, 8, 2, 2, 9, 1, 4, 0),
    (5, 7, 3, 2, 3, 2, 1, 1),
    (5, 4, 2, 3, 3, 2, 0, 0),
    (4, 5, 2, 2, 5, 3, 1, 2),
]


@pytest.mark.parametrize("h, w, cin, cout, k, s, p, op", CASES)
def test_conv_transpose_matches_lax_conv_transpose(h, w, cin, cout, k, s, p, op):
    kx, kk, kc = jax.random.split(jax.random.key(h * 100 + k), 3)
    x = jax.random.normal(kx, (2, h, w, cin))  # (B, H, W, C_in)
    kernel = jax.random.normal(kk, (k, k, cout, cin))
    lo, hi = k - 1 - p, k - 1 - p + op
    pad = ((lo, hi), (lo, hi))
    want = conv_transpose_reference(x, kernel, s, pad)
    # torch's output size for ConvTranspose2d
    assert want.shape == (2, (h - 1) * s - 2 * p + k + op, (w - 1) * s - 2 * p + k + op, cout)
    _assert_close(conv_transpose(x, kernel, s, pad), want)
    cot = jax.random.normal(kc, want.shape)

    def loss(fn):
        return lambda x, kernel: jnp.sum(fn(x, kernel, s, pad) * cot)

    got_g = jax.grad(loss(conv_transpose), (0, 1))(x, kernel)
    want_g = jax.grad(loss(conv_transpose_reference), (0, 1))(x, kernel)
    for g, wg in zip(got_g, want_g, strict=True):
        _assert_close(g, wg)


def test_conv_transpose_layer_is_nnx_conv_transpose():
    # Same parameters drawn in the same order as nnx.ConvTranspose (with our host-drawn Xavier
    # init), so old checkpoints and the torch weight copy (benchmarks/torch_grconvnet.py)
    # carry over; same function in jit.
    k, s, p, op = 4, 2, 1, 1
    ours = ConvTranspose(3, 5, k, stride=s, padding=p, output_padding=op, rngs=nnx.Rngs(3))
    lo, hi = k - 1 - p, k - 1 - p + op
    theirs = nnx.ConvTranspose(
        3,
        5,
        (k, k),
        strides=(s, s),
        padding=((lo, hi), (lo, hi)),
        transpose_kernel=True,
        kernel_init=xavier,
        rngs=nnx.Rngs(3),
    )
    np.testing.assert_array_equal(ours.kernel[...], theirs.kernel[...])
    np.testing.assert_array_equal(ours.bias[...], theirs.bias[...])
    theirs.bias[...] = ours.bias[...] = jnp.arange(5.0)  # a nonzero bias is added too
    x = jax.random.normal(jax.random.key(0), (2, 7, 6, 3))
    _assert_close(nnx.jit(lambda m, x: m(x))(ours, x), theirs(x))
    with pytest.raises(ValueError, match="output_padding=2 must be in"):
        ConvTranspose(3, 5, 4, stride=2, padding=1, output_padding=2, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="padding=4 must be in"):
        ConvTranspose(3, 5, 4, stride=2, padding=4, rngs=nnx.Rngs(0))
