"""hmt_jax.ops.conv: ``conv2d`` (kernel gradient as row-wise matmuls) against its twin
``conv2d_reference`` (``lax.conv_general_dilated``): outputs and both gradients, swept over
the kernel sizes, strides, dilations, paddings and dtypes our networks use, and the layouts
that fall back to the reference."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax import lax

from hmt_jax.ops.conv import ROWS_MIN_WORK, conv2d, conv2d_reference, kernel_grad, uses_rows

NHWC = ("NHWC", "HWIO", "NHWC")
# float32: both sides sum the same products in another order (per-row matmuls against XLA's
# window reduction) over B*H_out*W_out*kw*C_in <= ~2,000 terms of O(1) values, ~1e-6
# relative; bfloat16: inputs rounded to 8 bits of mantissa, the kernel gradient accumulated
# in float32 on our side, so about bfloat16's epsilon (2^-8) relative.
TOL = {jnp.float32: dict(rtol=2e-5, atol=2e-5), jnp.bfloat16: dict(rtol=3e-2, atol=3e-2)}

CASES = [
    # kernel (kh, kw), stride, dilation, padding, (H, W), C_in, C_out
    ((3, 3), (1, 1), (1, 1), ((1, 1), (1, 1)), (9, 9), 3, 5),  # DoubleConv / ConvBNAct
    ((9, 9), (1, 1), (1, 1), ((4, 4), (4, 4)), (12, 12), 2, 4),  # GR-ConvNet's first conv
    ((4, 4), (2, 2), (1, 1), ((1, 1), (1, 1)), (10, 10), 3, 4),  # strided down-sampling
    ((3, 3), (1, 1), (2, 2), ((2, 2), (2, 2)), (11, 9), 2, 3),  # GG-CNN2's dilated convs
    ((2, 2), (1, 1), (1, 1), ((0, 0), (0, 0)), (7, 8), 4, 3),  # a transposed conv's phase
    ((1, 1), (1, 1), (1, 1), ((0, 0), (0, 0)), (5, 6), 4, 6),  # pointwise
    ((3, 2), (2, 1), (1, 2), ((1, 0), (0, 2)), (9, 8), 2, 3),  # uneven everything
    ((3, 3), (1, 1), (1, 1), ((-1, 0), (0, -1)), (8, 8), 2, 2),  # negative padding (a crop)
]


def _data(kernel, hw, c_in, c_out, dtype, batch=2):
    kx, kw = jax.random.split(jax.random.key(0))
    x = jax.random.normal(kx, (batch, *hw, c_in), jnp.float32).astype(dtype)
    w = jax.random.normal(kw, (*kernel, c_in, c_out), jnp.float32).astype(dtype)
    return x, w


# The tests' shapes are small, where "auto" would leave XLA's gradient in place: force the row
# path to test it.
rows = functools.partial(conv2d, impl="rows")


def _conv_count(fn, *args) -> int:
    return str(jax.make_jaxpr(fn)(*args)).count("conv_general_dilated")


def _loss(conv, strides, pads, dilation):
    # A fixed random cotangent through a weighted sum: every output element's gradient matters.
    def loss(x, w):
        y = conv(x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=NHWC)
        weight = jax.random.normal(jax.random.key(1), y.shape, jnp.float32)
        return jnp.sum(y.astype(jnp.float32) * weight)

    return loss


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16], ids=["f32", "bf16"])
@pytest.mark.parametrize("kernel, strides, dilation, pads, hw, c_in, c_out", CASES)
def test_conv2d_matches_the_reference_in_value_and_both_gradients(
    kernel, strides, dilation, pads, hw, c_in, c_out, dtype
):
    x, w = _data(kernel, hw, c_in, c_out, dtype)
    want = conv2d_reference(x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=NHWC)
    got = rows(x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=NHWC)
    assert got.shape == want.shape and got.dtype == want.dtype
    np.testing.assert_allclose(
        np.asarray(got, np.float32), np.asarray(want, np.float32), **TOL[dtype]
    )
    gx_ref, gw_ref = jax.grad(_loss(conv2d_reference, strides, pads, dilation), (0, 1))(x, w)
    grad = jax.grad(_loss(rows, strides, pads, dilation), (0, 1))
    # The forward and the input gradient are convolutions, the kernel gradient is not.
    assert _conv_count(grad, x, w) == 2
    gx, gw = jax.jit(grad)(x, w)
    assert gw.dtype == w.dtype and gx.dtype == x.dtype
    scale = float(jnp.max(jnp.abs(gw_ref.astype(jnp.float32))))
    for g, ref in ((gx, gx_ref), (gw, gw_ref)):
        np.testing.assert_allclose(
            np.asarray(g, np.float32) / scale, np.asarray(ref, np.float32) / scale, **TOL[dtype]
        )


def test_kernel_grad_is_the_transpose_of_the_convolution_in_its_kernel():
    # The definition: <dy, conv(x, w)> = <kernel_grad(x, dy), w> for every w, checked
    # through jax.linear_transpose of the reference in float64-free float32 arithmetic.
    kernel, strides, dilation, pads = (3, 2), (2, 1), (1, 2), ((1, 0), (0, 2))
    x, w = _data(kernel, (9, 8), 2, 3, jnp.float32)
    y = conv2d_reference(x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=NHWC)
    dy = jax.random.normal(jax.random.key(2), y.shape)
    (want,) = jax.linear_transpose(
        lambda w: conv2d_reference(
            x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=NHWC
        ),
        w,
    )(dy)
    got = kernel_grad(x, dy, w.shape, strides, pads, dilation)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("padding", ["SAME", "VALID"])
def test_string_padding_is_resolved_as_lax_does(padding):
    x, w = _data((3, 3), (7, 6), 2, 3, jnp.float32)
    args = (x, w, (2, 2), padding)
    want = conv2d_reference(*args, rhs_dilation=(1, 1), dimension_numbers=NHWC)
    got = rows(*args, rhs_dilation=(1, 1), dimension_numbers=NHWC)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)
    loss = lambda f: lambda w: jnp.sum(f(x, w, (2, 2), padding, dimension_numbers=NHWC) ** 2)  # noqa: E731
    np.testing.assert_allclose(
        jax.grad(loss(rows))(w), jax.grad(loss(conv2d_reference))(w), rtol=2e-5, atol=2e-5
    )


def test_layouts_off_the_fast_path_fall_back_to_the_reference():
    # NCHW and grouped convolutions are not what the fast path computes: they must still be
    # lax's own results, not a silently wrong kernel gradient.
    x = jax.random.normal(jax.random.key(3), (2, 4, 6, 6))  # NCHW
    w = jax.random.normal(jax.random.key(4), (6, 2, 3, 3))  # OIHW, 2 groups
    kw = dict(dimension_numbers=("NCHW", "OIHW", "NCHW"), feature_group_count=2)
    pads = ((1, 1), (1, 1))
    np.testing.assert_array_equal(
        rows(x, w, (1, 1), pads, **kw), conv2d_reference(x, w, (1, 1), pads, **kw)
    )
    g = lambda f: jax.grad(lambda w: jnp.sum(f(x, w, (1, 1), pads, **kw) ** 2))(w)  # noqa: E731
    np.testing.assert_array_equal(g(rows), g(conv2d_reference))


def test_nnx_conv_through_conv2d_gives_the_same_function_and_gradients():
    # How the networks use it: nnx.Conv(conv_general_dilated=conv2d) with "SAME" padding.
    make = lambda fn: nnx.Conv(3, 4, (3, 3), strides=2, conv_general_dilated=fn, rngs=nnx.Rngs(0))  # noqa: E731
    fast, ref = make(rows), make(lax.conv_general_dilated)
    x = jax.random.normal(jax.random.key(5), (2, 9, 9, 3))

    def grads(m):
        return nnx.grad(lambda m: jnp.sum(jnp.sin(m(x))))(m)

    np.testing.assert_allclose(fast(x), ref(x), rtol=2e-5, atol=2e-5)
    gf, gr = grads(fast), grads(ref)
    np.testing.assert_allclose(gf.kernel[...], gr.kernel[...], rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(gf.bias[...], gr.bias[...], rtol=2e-5, atol=2e-5)


def test_auto_takes_the_row_path_exactly_where_uses_rows_says():
    # The rule on shapes the networks have (conv_bench's rows): GR-ConvNet's residual 3x3
    # 128 -> 128 at 56 x 56, batch 8, takes rows; GG-CNN2's 16-channel 5x5 does not, nor does
    # a 128 -> 128 3x3 on a 7 x 7 map. Only shapes are traced, nothing is computed at size.
    cases = [((8, 56, 56, 128), (3, 3, 128, 128), True), ((8, 112, 112, 16), (5, 5, 16, 16), False),
             ((8, 7, 7, 128), (3, 3, 128, 128), False)]  # fmt: skip
    for x_shape, k_shape, want in cases:
        out_shape = (*x_shape[:3], k_shape[3])
        assert uses_rows(x_shape, k_shape, out_shape) is want
        x = jax.ShapeDtypeStruct(x_shape, jnp.float32)
        w = jax.ShapeDtypeStruct(k_shape, jnp.float32)
        grad = jax.grad(lambda x, w: jnp.sum(conv2d(x, w, (1, 1), "SAME", dimension_numbers=NHWC)),
                        (0, 1))  # fmt: skip
        assert _conv_count(grad, x, w) == (2 if want else 3)
    # The threshold is on the work: one pixel fewer than 2^25 / (C_in C_out) leaves XLA's.
    assert uses_rows((1, 1, 2**15, 32), (1, 1, 32, 32), (1, 1, ROWS_MIN_WORK // 1024, 32))
    assert not uses_rows((1, 1, 2**15, 32), (1, 1, 32, 32), (1, 1, ROWS_MIN_WORK // 1024 - 1, 32))


def test_an_unknown_impl_is_refused_by_name():
    x, w = _data((3, 3), (5, 5), 2, 2, jnp.float32)
    with pytest.raises(ValueError, match="impl='fast'"):
        conv2d(x, w, (1, 1), "SAME", dimension_numbers=NHWC, impl="fast")
