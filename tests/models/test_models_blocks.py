"""The model blocks: parity with the PyTorch fixtures, shapes/dtypes, the reference's special
rules (small-map window, shifted mask), torch-import strictness, BatchNorm semantics and the
VM-UNet initialisation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmt_jax.models.conv import BatchNorm, ConvBNAct, DoubleConv, load_torch_double_conv
from hmt_jax.models.swin import (
    MASK_VALUE,
    PatchMerging,
    SwinTransformerBlock,
    load_torch_swin_block,
    relative_position_index,
    shifted_window_mask,
    window_partition,
    window_reverse,
)
from hmt_jax.models.vmamba import (
    SS2D,
    VSSBlock,
    depthwise_conv,
    depthwise_conv_reference,
    load_torch_ss2d,
)
from hmt_jax.testing import fixture_paths
from hmt_jax.tools.parity import check_file, load_fixture

BLOCK_FIXTURES = [
    p
    for prefix in ("swin_block", "patch_merging", "ss2d", "vss_block", "double_conv")
    for p in fixture_paths(prefix)
]


def test_every_block_kind_has_a_fixture():
    kinds = {load_fixture(p).kind for p in BLOCK_FIXTURES}
    assert kinds == {"swin_block", "patch_merging", "ss2d", "vss_block", "double_conv"}


@pytest.mark.parametrize("path", BLOCK_FIXTURES, ids=lambda p: p.stem)
def test_block_parity_with_torch(path):
    # Output and gradients of input and of every parameter (torch layout) within 1e-5 of each
    # array's scale (parity.close): float32 sums in a different order than torch cost a few
    # ulps of the scale; the recorded worst is ~1e-6. A layout or semantic slip (transposed
    # kernel, wrong shift sign, biased BN variance) shows up as 1e-3 or more.
    _, comparisons = check_file(path)
    names = {c.name for c in comparisons}
    fx = load_fixture(path)
    assert {k for k in fx.arrays if k.startswith("grad/")} <= names  # every gradient compared
    bad = [c.describe() for c in comparisons if not c.ok]
    assert not bad, bad


def shape_of(module: nnx.Module, *xs) -> jax.ShapeDtypeStruct:
    """The module's output shape/dtype by abstract evaluation: nothing is compiled."""
    graphdef, state = nnx.split(module)
    return jax.eval_shape(lambda st, *xs: nnx.merge(graphdef, st)(*xs), state, *xs)


@nnx.jit
def run(module: nnx.Module, *xs):
    """One compiled call (cheaper on CPU than compiling every op of an eager call)."""
    return module(*xs)


# --- Swin --------------------------------------------------------------------------------


def test_window_partition_roundtrip_and_order():
    x = jnp.arange(2 * 4 * 6 * 3, dtype=jnp.float32).reshape(2, 4, 6, 3)
    w = window_partition(x, 2)
    assert w.shape == (2, 6, 4, 3)
    # window 1 is the second window of the first window row: rows 0-1, columns 2-3
    np.testing.assert_array_equal(w[0, 1].reshape(2, 2, 3), x[0, 0:2, 2:4])
    np.testing.assert_array_equal(window_reverse(w, 2, 4, 6), x)


def test_relative_position_index_matches_reference_formula():
    idx = relative_position_index(7)
    assert idx.shape == (49, 49) and idx.min() == 0 and idx.max() == 13 * 13 - 1
    # token 0 is (0, 0), token 48 is (6, 6): offset (-6, -6) -> 0 and (6, 6) -> 168
    assert idx[0, 48] == 0 and idx[48, 0] == 168 and np.all(np.diag(idx) == 6 * 13 + 6)


def test_shifted_mask_equals_fixture_buffer():
    fx = load_fixture(fixture_paths("swin_block_1")[0])
    c = fx.config
    got = shifted_window_mask(c["height"], c["width"], c["window_size"], c["shift_size"])
    np.testing.assert_array_equal(got, fx["param/attn_mask"])
    assert set(np.unique(got)) == {0.0, MASK_VALUE}


@pytest.mark.parametrize(
    "res, window, shift, want",
    [((7, 7), 7, 3, (7, 0)), ((4, 8), 7, 3, (4, 0)), ((14, 14), 7, 3, (7, 3))],
)
def test_small_map_rule(res, window, shift, want):
    # The reference: if min(H, W) <= window, one window of min(H, W) and no shift.
    blk = SwinTransformerBlock(8, res, 2, window_size=window, shift_size=shift, rngs=nnx.Rngs(0))
    assert (blk.window_size, blk.shift_size) == want
    y = shape_of(blk, jnp.ones((1, *res, 8)))
    assert y.shape == (1, *res, 8) and y.dtype == jnp.float32


def test_swin_block_rejects_wrong_shape_and_indivisible_resolution():
    blk = SwinTransformerBlock(8, (8, 8), 2, window_size=4, shift_size=2, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match=r"\(B, 8, 8, 8\)"):
        shape_of(blk, jnp.ones((1, 8, 4, 8)))
    with pytest.raises(ValueError, match="not divisible by the window 4"):
        SwinTransformerBlock(8, (8, 10), 2, window_size=4, rngs=nnx.Rngs(0))


def test_patch_merging_shapes_and_odd_input():
    pm = PatchMerging(6, rngs=nnx.Rngs(0))
    assert shape_of(pm, jnp.ones((2, 4, 8, 6))).shape == (2, 2, 4, 12)
    with pytest.raises(ValueError, match="even H and W"):
        shape_of(pm, jnp.ones((2, 5, 8, 6)))


def test_drop_path_is_per_sample_in_train_mode_and_off_in_eval():
    blk = SwinTransformerBlock(
        8, (4, 4), 2, window_size=4, drop_path=0.5, rngs=nnx.Rngs(params=0, dropout=1)
    )
    x = jax.random.normal(jax.random.key(0), (16, 4, 4, 8))
    blk.eval()
    ref = run(blk, x)
    blk.train()
    y, y2 = run(blk, x), run(blk, x)
    # With both residual branches dropped a sample passes unchanged; kept ones are rescaled.
    same = np.all(np.isclose(np.asarray(y), np.asarray(x)), axis=(1, 2, 3))
    assert 0 < same.sum() < 16
    assert not np.array_equal(y, y2)  # the rng stream advances between calls
    blk.eval()
    np.testing.assert_allclose(run(blk, x), ref, rtol=0, atol=0)


# --- torch import ------------------------------------------------------------------------


def _swin_fixture_and_block():
    fx = load_fixture(fixture_paths("swin_block_1")[0])
    c = fx.config
    blk = SwinTransformerBlock(
        c["dim"],
        (c["height"], c["width"]),
        c["num_heads"],
        window_size=c["window_size"],
        shift_size=c["shift_size"],
        rngs=nnx.Rngs(0),
    )
    return fx, blk


def test_torch_import_is_strict():
    fx, blk = _swin_fixture_and_block()
    sd = fx.group("param")
    load_torch_swin_block(blk, sd)  # the real thing loads
    np.testing.assert_array_equal(blk.attn.qkv.kernel[...], sd["attn.qkv.weight"].T)
    with pytest.raises(KeyError, match="unexpected keys"):
        load_torch_swin_block(blk, {**sd, "extra.weight": np.zeros(3)})
    missing = {k: v for k, v in sd.items() if k != "mlp.fc1.bias"}
    with pytest.raises(KeyError, match="mlp.fc1.bias"):
        load_torch_swin_block(blk, missing)
    wrong = {**sd, "attn.proj.weight": sd["attn.proj.weight"][:, :-1]}
    with pytest.raises(ValueError, match=r"attn.proj.weight.*expected \(24, 24\)"):
        load_torch_swin_block(blk, wrong)
    # The mask of a shift-3 block does not fit a shift-2 block: caught, not silently ignored.
    c = fx.config
    other = SwinTransformerBlock(
        24, (c["height"], c["width"]), 3, window_size=7, shift_size=2, rngs=nnx.Rngs(0)
    )
    with pytest.raises(ValueError, match="attn_mask"):
        load_torch_swin_block(other, sd)


def test_torch_import_accepts_torch_like_tensors():
    class FakeTensor:  # what load_* sees from a torch state_dict: .detach().cpu().numpy()
        def __init__(self, a):
            self.a = a
            self.shape = a.shape

        def detach(self):
            return self

        def cpu(self):
            return self

        def numpy(self):
            return self.a

    fx = load_fixture(fixture_paths("ss2d_1")[0])
    c = fx.config
    blk = SS2D(c["d_model"], d_state=c["d_state"], dt_rank=c["dt_rank"], rngs=nnx.Rngs(0))
    load_torch_ss2d(blk, {k: FakeTensor(v) for k, v in fx.group("param").items()})
    np.testing.assert_array_equal(blk.A_logs[...], fx["param/A_logs"])


# --- BatchNorm / DoubleConv --------------------------------------------------------------


def test_batch_norm_matches_torch_semantics():
    # torch: normalise with the biased batch variance, update running_var with the unbiased
    # one, momentum 0.1 (= nnx 0.9). Checked against numpy on a random batch.
    x = np.random.default_rng(0).normal(2.0, 3.0, (4, 5, 6, 3)).astype(np.float32)
    bn = BatchNorm(3)
    bn.train()
    y = np.asarray(bn(jnp.asarray(x)))
    mean, var = x.mean((0, 1, 2)), x.var((0, 1, 2))
    np.testing.assert_allclose(y, (x - mean) / np.sqrt(var + 1e-5), atol=2e-5)
    n = x.size // 3
    np.testing.assert_allclose(bn.mean[...], 0.1 * mean, rtol=1e-5)
    np.testing.assert_allclose(bn.var[...], 0.9 + 0.1 * var * n / (n - 1), rtol=1e-5)
    bn.eval()
    stats = (np.asarray(bn.mean[...]), np.asarray(bn.var[...]))
    y_eval = np.asarray(bn(jnp.asarray(x)))
    np.testing.assert_allclose(y_eval, (x - stats[0]) / np.sqrt(stats[1] + 1e-5), atol=2e-5)
    np.testing.assert_array_equal(bn.mean[...], stats[0])  # eval does not update


def test_batch_norm_single_value_in_train_mode_is_an_error():
    bn = BatchNorm(3)
    with pytest.raises(ValueError, match="more than one value per channel"):
        bn(jnp.ones((1, 1, 1, 3)))


def test_double_conv_import_and_modes():
    fx = load_fixture(fixture_paths("double_conv")[0])
    c = fx.config
    blk = DoubleConv(c["cin"], c["cout"], c["cmid"], rngs=nnx.Rngs(0))
    load_torch_double_conv(blk, fx.group("param"))
    x = jnp.asarray(fx["input/x"]).transpose(0, 2, 3, 1)
    blk.eval()
    y = run(blk, x)
    assert y.shape == (2, 9, 11, 6) and y.dtype == jnp.float32 and float(y.min()) >= 0.0
    with pytest.raises(ValueError, match=r"\(B, H, W, 5\)"):
        shape_of(blk, jnp.ones((2, 9, 11, 4)))


def test_conv_bn_act_stride_two_halves_even_sizes():
    blk = ConvBNAct(3, 8, stride=2, rngs=nnx.Rngs(0))
    assert shape_of(blk, jnp.ones((2, 16, 12, 3))).shape == (2, 8, 6, 8)


# --- SS2D / VSS --------------------------------------------------------------------------


def test_ss2d_vm_unet_initialisation():
    blk = SS2D(32, d_state=16, rngs=nnx.Rngs(0))
    e = 64
    assert blk.dt_rank == 2 and blk.x_proj_weight[...].shape == (4, 2 + 32, e)
    dt = np.asarray(jax.nn.softplus(blk.dt_projs_bias[...]))  # (K, E)
    assert dt.shape == (4, e) and dt.min() >= 1e-3 * (1 - 1e-5) and dt.max() <= 0.1 * (1 + 1e-5)
    # log-uniform: about half of the draws below the geometric middle sqrt(1e-3 * 0.1) = 0.01
    assert 0.35 < np.mean(dt < 0.01) < 0.65
    np.testing.assert_allclose(
        -np.exp(blk.A_logs[...]), -np.tile(np.arange(1, 17), (4 * e, 1)), rtol=1e-6
    )
    np.testing.assert_array_equal(blk.Ds[...], np.ones(4 * e))
    bound = 2**-0.5
    assert np.abs(blk.dt_projs_weight[...]).max() <= bound
    assert np.abs(blk.x_proj_weight[...]).max() <= e**-0.5


def test_ss2d_and_vss_shapes_any_spatial_size():
    blk = VSSBlock(16, d_state=4, rngs=nnx.Rngs(0))
    for shape in [(2, 5, 7, 16), (1, 8, 3, 16), (3, 1, 1, 16)]:
        y = shape_of(blk, jnp.ones(shape))
        assert y.shape == shape and y.dtype == jnp.float32
        with pytest.raises(ValueError, match=r"\(B, H, W, 16\)"):
            shape_of(blk, jnp.ones(shape[:-1] + (8,)))
    # A single position (L = 1) is a valid scan: finite output.
    y = run(blk, jax.random.normal(jax.random.key(0), (3, 1, 1, 16)))
    assert bool(jnp.all(jnp.isfinite(y)))


@pytest.mark.parametrize(
    "shape,k,bias",
    [((2, 7, 5, 6), 3, True), ((1, 8, 8, 3), 5, False), ((3, 1, 4, 2), 3, True)],
    ids=["odd-3x3", "5x5-nobias", "one-row"],
)
def test_depthwise_conv_matches_grouped_conv(shape, k, bias):
    """The shift-and-add depthwise conv SS2D uses equals XLA's grouped convolution, output
    and gradients of x, kernel and bias. Both sum the same k*k float32 products in another
    order: 1e-5 of scale is the project's float32 parity bound (observed ~1e-7)."""
    kx, kk, kb, kc = jax.random.split(jax.random.key(0), 4)
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (k, k, 1, shape[-1]))
    b = jax.random.normal(kb, (shape[-1],)) if bias else None
    cot = jax.random.normal(kc, shape)

    def loss(fn):
        return lambda x, w, b: jnp.sum(fn(x, w, b) * cot)

    out, ref = depthwise_conv(x, kernel, b), depthwise_conv_reference(x, kernel, b)
    assert out.shape == ref.shape == shape
    np.testing.assert_allclose(out, ref, atol=1e-5 * float(jnp.abs(ref).max()))
    argnums = (0, 1, 2) if bias else (0, 1)
    got = jax.grad(loss(depthwise_conv), argnums)(x, kernel, b)
    want = jax.grad(loss(depthwise_conv_reference), argnums)(x, kernel, b)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, atol=1e-5 * float(jnp.abs(w).max()))
