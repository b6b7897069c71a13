"""The HMT network: config validation, input errors, forward + gradient for every ablation
subset with and without skips, the gradient checked by finite differences, fused vs
associative scan, and the loss.

Compile time dominates on CPU, so the whole-model gradient is computed as the chain of two
compiled pieces, encoder (forward with its VJP) and decoder + loss, cached by graph: the
encoder does not depend on ``use_skips`` and the decoder not on the branches, so the 14
variants need 7 encoder and 2 decoder compilations instead of 14 whole-model ones. The chain
is ``HMT.__call__`` itself (``decoder(*encoder(x))``); ``test_chain_gradient_matches_finite_
differences`` checks it against the compiled whole-model loss.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmt_jax.models import HMT, PRESETS, HMTConfig, grasp_loss, grasp_loss_terms
from hmt_jax.models.hmt import OUTPUTS, HMTDecoder, avg_pool3x3, upsample2x
from hmt_jax.models.summary import count_params, summarize
from hmt_jax.models.vmamba import SS2D
from hmt_jax.ops import IMPLS

# Cheaper XLA backend passes: these programs run for milliseconds, compiling them is the cost.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
_COMPILED: dict = {}


def compiled(name, fn, graphdef, *args):
    """``fn(graphdef, *args)`` compiled once per (name, graph, argument shapes)."""
    leaves, tree = jax.tree.flatten(args)
    key = (name, graphdef, tree, tuple((a.shape, a.dtype) for a in leaves))
    if key not in _COMPILED:
        lowered = jax.jit(lambda *a: fn(graphdef, *a)).lower(*args)
        _COMPILED[key] = lowered.compile(compiler_options=FAST_COMPILE)
    return _COMPILED[key]


def _encoder_forward(graphdef, params, rest, x):
    def f(p, x):
        return nnx.merge(graphdef, p, rest, copy=True)(x)

    return jax.vjp(f, params, x)  # ((s0, feats), pullback): the pullback is a pytree


def _pullback(graphdef, vjp, cotangent):
    del graphdef
    return vjp(cotangent)


def _decoder_loss(graphdef, params, rest, s0, feats, target):
    def f(p, s0, feats):
        pred = nnx.merge(graphdef, p, rest, copy=True)(s0, feats)
        return grasp_loss(pred, target), pred

    return jax.value_and_grad(f, argnums=(0, 1, 2), has_aux=True)(params, s0, feats)


def loss_and_grads(model: HMT, x, target):
    """(loss, pred, encoder param grads, decoder param grads) of grasp_loss(model(x), target)."""
    model.check_input(x)
    egd, ep, er = nnx.split(model.encoder, nnx.Param, ...)
    dgd, dp, dr = nnx.split(model.decoder, nnx.Param, ...)
    (s0, feats), vjp = compiled("enc", _encoder_forward, egd, ep, er, x)(ep, er, x)
    dec = compiled("dec", _decoder_loss, dgd, dp, dr, s0, feats, target)
    (loss, pred), (g_dec, g_s0, g_feats) = dec(dp, dr, s0, feats, target)
    g_enc, _ = compiled("pull", _pullback, egd, vjp, (g_s0, g_feats))(vjp, (g_s0, g_feats))
    return loss, pred, g_enc, g_dec


def _batch(config: HMTConfig, batch: int = 2, seed: int = 0):
    kx, kt = jax.random.split(jax.random.key(seed))
    x = jax.random.normal(kx, (batch, *config.input_shape), jnp.float32)
    s = config.image_size
    target = jax.random.uniform(kt, (batch, s, s, 4), jnp.float32, -1.0, 1.0)
    return x, target


def _assert_gradients_live(grads, what):
    # numpy, not jnp: eager jnp ops compile once per array shape, ~0.1 s each on this CPU.
    leaves = jax.tree_util.tree_leaves_with_path(grads)
    assert leaves, what
    for path, g in leaves:
        name, g = jax.tree_util.keystr(path), np.asarray(g)
        assert np.all(np.isfinite(g)), f"{what}: non-finite gradient at {name}"
        # Every parameter influences the loss, so an all-zero gradient means a branch or skip
        # is wired out of the graph.
        assert np.any(g != 0), f"{what}: zero gradient at {name}"


# --- config ------------------------------------------------------------------------------


def test_presets_are_consistent():
    for name in PRESETS:
        c = HMTConfig.preset(name)
        assert c.image_size % 32 == 0 and c.stage_widths[0] == c.base_width
    paper = HMTConfig.preset("paper")
    # The numbers: 224 px, C = 48 (decoder ends at (B, 112, 112, 48)), window 7,
    # D_i/16 heads, d_state 16, expand 2, four stages at 56, 28, 14, 7.
    assert (paper.image_size, paper.base_width, paper.window_size, paper.head_dim) == (
        224,
        48,
        7,
        16,
    )
    assert (paper.d_state, paper.ssm_expand, paper.stage_sizes) == (16, 2, (56, 28, 14, 7))
    assert HMTConfig.preset("small", in_channels=1).in_channels == 1
    with pytest.raises(ValueError, match="unknown HMT preset"):
        HMTConfig.preset("huge")


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(in_channels=2), "in_channels must be 1"),
        (dict(image_size=100), "multiple of 32"),
        (dict(use_cnn=False, use_transformer=False, use_mamba=False), "at least one"),
        (dict(base_width=47), "even"),
        (dict(image_size=288), "not divisible"),  # stage 0 is 72x72, window 7
        (dict(swin_depths=(2, 2, 2)), "4 positive ints"),
        (dict(scan_impl="magic"), "scan_impl 'magic'"),
        (dict(base_width=40), "multiple of head_dim 16"),
    ],
)
def test_config_rejects_bad_values(changes, message):
    with pytest.raises(ValueError, match=message):
        HMTConfig.preset("paper", **changes)


def test_paper_preset_size_and_structure():
    # Built abstractly: no parameters are drawn, only shapes.
    model = nnx.eval_shape(lambda: HMT(HMTConfig.preset("paper"), rngs=nnx.Rngs(0)))
    heads = [b.attn.num_heads for st in model.encoder.stages for b in st.swin]
    assert heads == [3, 3, 6, 6, 12, 12, 24, 24]
    assert [b.shift_size for st in model.encoder.stages for b in st.swin] == [0, 3] * 3 + [0, 0]
    assert [st.vss[0].self_attention.d_inner for st in model.encoder.stages] == [
        192,
        384,
        768,
        1536,
    ]
    assert count_params(model) == 23_044_942  # docs/architecture.md records this figure


@pytest.mark.parametrize(
    "shape, dtype",
    [
        ((2, 64, 64, 3), jnp.float32),
        ((2, 32, 64, 4), jnp.float32),
        ((64, 64, 4), jnp.float32),
        ((2, 64, 64, 4), jnp.int32),
    ],
)
def test_bad_input_names_expected_shape_at_first_call(shape, dtype):
    model = HMT(HMTConfig.preset("tiny"), rngs=nnx.Rngs(0))
    graphdef, state = nnx.split(model)
    x = jax.ShapeDtypeStruct(shape, dtype)
    with pytest.raises(ValueError, match=r"\(B, 64, 64, 4\)|float input"):
        jax.eval_shape(lambda s, x: nnx.merge(graphdef, s)(x), state, x)


def test_train_eval_switch_reaches_every_batch_norm():
    model = HMT(HMTConfig.preset("tiny"), rngs=nnx.Rngs(0))
    bns = [n for _, n in nnx.iter_graph(model) if hasattr(n, "use_running_average")]
    assert len(bns) == 2 + 4 * 2 + 4 * 2  # stem, stage DoubleConvs, decoder DoubleConvs
    assert not any(b.use_running_average for b in bns)  # built in train mode, as torch
    model.eval()
    assert all(b.use_running_average for b in bns)
    model.train()
    assert not any(b.use_running_average for b in bns)


# --- whole-model forward + gradient, every ablation ---------------------------------------

SUBSETS = [s for s in itertools.product((True, False), repeat=3) if any(s)]


def _subset_id(s):
    return "+".join(n for n, on in zip(("cnn", "swin", "mamba"), s, strict=True) if on)


@pytest.mark.parametrize("branches", SUBSETS, ids=_subset_id)
def test_ablation_forward_and_gradient(branches):
    use_cnn, use_transformer, use_mamba = branches
    config = HMTConfig.preset(
        "tiny", use_cnn=use_cnn, use_transformer=use_transformer, use_mamba=use_mamba
    )
    x, target = _batch(config)
    for use_skips in (True, False):
        model = HMT(config.replace(use_skips=use_skips), rngs=nnx.Rngs(1))
        stage = model.encoder.stages[0]
        assert (stage.cnn is not None, stage.swin is not None, stage.vss is not None) == branches
        assert (stage.fuse is not None) == (use_cnn and use_transformer)
        if use_mamba:
            width = 16 * (use_cnn + use_transformer) or 16  # VSS runs on the concatenation
            assert stage.vss[0].hidden_dim == width
        loss, pred, g_enc, g_dec = loss_and_grads(model, x, target)
        what = f"{_subset_id(branches)} skips={use_skips}"
        assert pred.shape == (2, 64, 64, 4) and pred.dtype == jnp.float32, what
        assert bool(jnp.all(jnp.isfinite(pred))) and np.isfinite(float(loss)), what
        _assert_gradients_live(g_enc, what)
        _assert_gradients_live(g_dec, what)


def _masked_unit(grads, keep):
    """grads restricted to the leaves whose path satisfies ``keep``, scaled to unit norm."""
    v = jax.tree_util.tree_map_with_path(
        lambda path, g: np.asarray(g) * keep(jax.tree_util.keystr(path)), grads
    )  # numpy throughout (see _assert_gradients_live)
    norm = float(np.sqrt(sum(np.sum(a.astype(np.float64) ** 2) for a in jax.tree.leaves(v))))
    return jax.tree.map(lambda a: a / norm, v), norm


def test_chain_gradient_matches_finite_differences():
    # Central differences of the loss along unit directions v made of the gradient restricted
    # to one part: the derivative along v must equal <grad, v> = |grad restricted|. Parts:
    # stem1 (reaches the loss through the s0 skip *and* the encoder), stage 3 (through f_3
    # only), the decoder, everything. A dropped or misrouted cotangent makes the two differ
    # by O(1). The loss is strongly curved along its gradient (train-mode BatchNorm on a
    # batch of 2, ReLU kinks): measured, the difference quotient reaches the gradient within
    # ~1% at h = 1e-4 (20% at 1e-2); float32 rounding there is ~1e-7 / 1e-4 relative. So 3%.
    # The CNN-only ablation: the cheapest encoder to compile, and the same chain plumbing
    # (s0 skip, four features) as every other subset; the blocks' own gradients are checked
    # against torch in test_models_blocks.
    config = HMTConfig.preset("tiny", use_transformer=False, use_mamba=False)
    model = HMT(config, rngs=nnx.Rngs(2))
    x, target = _batch(config, seed=3)
    loss0, _, g_enc, g_dec = loss_and_grads(model, x, target)
    egd, ep, er = nnx.split(model.encoder, nnx.Param, ...)
    dgd, dp, dr = nnx.split(model.decoder, nnx.Param, ...)
    enc = compiled("enc", _encoder_forward, egd, ep, er, x)
    (s0, feats), _ = enc(ep, er, x)
    dec = compiled("dec", _decoder_loss, dgd, dp, dr, s0, feats, target)

    def loss(e, d):
        (s0, feats), _ = enc(e, er, x)
        return float(dec(d, dr, s0, feats, target)[0][0])

    np.testing.assert_allclose(loss(ep, dp), float(loss0), rtol=1e-6)
    parts = {
        "stem1": (lambda k: k.startswith("['stem1']"), lambda k: False),
        "stage3": (lambda k: k.startswith("['stages'][3]"), lambda k: False),
        "decoder": (lambda k: False, lambda k: True),
        "all": (lambda k: True, lambda k: True),
    }
    h = 1e-4
    for name, (keep_enc, keep_dec) in parts.items():
        ve, ne = _masked_unit(g_enc, keep_enc) if name != "decoder" else (None, 0.0)
        vd, nd = _masked_unit(g_dec, keep_dec) if name in ("decoder", "all") else (None, 0.0)
        if name == "all":  # one unit direction over both
            n = np.hypot(ne, nd)
            ve = jax.tree.map(lambda a, ne=ne, n=n: a * ne / n, ve)
            vd = jax.tree.map(lambda a, nd=nd, n=n: a * nd / n, vd)

        def shifted(step, ve=ve, vd=vd):
            def move(params, v):
                if v is None:
                    return params
                return jax.tree.map(lambda p, v: jnp.asarray(np.asarray(p) + step * v), params, v)

            return loss(move(ep, ve), move(dp, vd))

        fd = (shifted(h) - shifted(-h)) / (2 * h)
        ad = float(np.hypot(ne, nd))
        assert ad > 0 and abs(fd - ad) <= 3e-2 * ad, (name, fd, ad)


@pytest.mark.skipif(
    not {"fused", "associative"} <= set(IMPLS), reason="scan impls of the scan issue absent"
)
def test_fused_and_associative_scans_give_the_same_model():
    # Same weights, only the selective-scan implementation differs: a sequential scan vs a
    # tree (associative) scan of the same float32 recurrence. In eval mode (BatchNorm on its
    # running statistics) loss, output and every parameter gradient agree to 1e-5 of their
    # scale: measured worst 1.2e-6 (fused, associative and chunked against reference alike).
    # Train mode is not a fair judge of the scan: BatchNorm over 2 samples of 2x2 maps couples
    # every position, and a ReLU flipping on a 1e-6 forward difference then moves whole
    # channels' gradients by ~1e-3 (seen for the decoder, which contains no scan at all).
    config = HMTConfig.preset("tiny", scan_impl="fused")
    model = HMT(config, rngs=nnx.Rngs(4))
    model.eval()
    x, target = _batch(config, seed=5)
    fused = loss_and_grads(model, x, target)
    model.set_attributes(scan_impl="associative")
    ss2d = [n for _, n in nnx.iter_graph(model) if isinstance(n, SS2D)]
    assert len(ss2d) == 4 and all(n.scan_impl == "associative" for n in ss2d)
    assoc = loss_and_grads(model, x, target)

    def rel(a, b):
        a, b = np.asarray(a), np.asarray(b)
        return float(np.max(np.abs(a - b))) / max(float(np.max(np.abs(a))), 1e-30)

    assert rel(fused[0], assoc[0]) <= 1e-5 and rel(fused[1], assoc[1]) <= 1e-5
    for grads_f, grads_a in ((fused[2], assoc[2]), (fused[3], assoc[3])):
        for (path, a), b in zip(
            jax.tree_util.tree_leaves_with_path(grads_f), jax.tree.leaves(grads_a), strict=True
        ):
            assert rel(a, b) <= 1e-5, jax.tree_util.keystr(path)


# --- pieces ------------------------------------------------------------------------------


def test_heads_before_upsampling_equal_heads_after():
    # HMTDecoder.head runs the 1x1 heads at S/2 and upsamples 4 channels: equal (to float32
    # rounding) to the paper's order, upsampling the C-channel map first.
    dec = HMTDecoder(16, True, rngs=nnx.Rngs(0))
    h = jax.random.normal(jax.random.key(0), (2, 8, 8, 16))
    after = dec.heads(upsample2x(h))
    np.testing.assert_allclose(dec.head(h), after, atol=1e-5 * float(jnp.max(jnp.abs(after))))


def _torch_bilinear_x2_axis(x, axis):
    """torch Upsample(scale_factor=2, bilinear, align_corners=False) along one axis: output o
    samples source (o + 0.5) / 2 - 0.5, clamped at 0, linear between the two neighbours."""
    n = x.shape[axis]
    src = np.maximum((np.arange(2 * n) + 0.5) / 2 - 0.5, 0.0)
    i0 = np.floor(src).astype(int)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (src - i0).reshape([-1 if a == axis else 1 for a in range(x.ndim)])
    return np.take(x, i0, axis) * (1 - w) + np.take(x, i1, axis) * w


def test_upsample_and_pool_match_torch_definitions():
    x = np.random.default_rng(1).normal(size=(1, 4, 5, 2)).astype(np.float32)
    # torch AvgPool2d(3, 1, 1), count_include_pad=True: zero-padded 3x3 sum / 9
    pad = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    want = sum(pad[:, i : i + 4, j : j + 5] for i in range(3) for j in range(3)) / 9
    np.testing.assert_allclose(avg_pool3x3(jnp.asarray(x)), want, rtol=1e-6, atol=1e-6)
    want = _torch_bilinear_x2_axis(_torch_bilinear_x2_axis(x, 1), 2)
    np.testing.assert_allclose(upsample2x(jnp.asarray(x)), want, rtol=1e-5, atol=1e-6)


def test_summary_parts_add_up_to_the_network():
    parts, whole = summarize(HMTConfig.preset("tiny"))
    model = HMT(HMTConfig.preset("tiny"), rngs=nnx.Rngs(0))
    assert sum(p.params for p in parts) == count_params(model)
    assert sum(p.xla_flops for p in parts) == pytest.approx(whole, rel=1e-3)
    assert all(p.flops > 0 for p in parts)
    assert [p.out_shape[1:3] for p in parts][:5] == [(16, 16), (16, 16), (8, 8), (4, 4), (2, 2)]


# --- loss --------------------------------------------------------------------------------


def _smooth_l1_numpy(p, t):
    d = np.abs(p.astype(np.float64) - t)
    return np.mean(np.where(d < 1.0, 0.5 * d * d, d - 0.5))


def test_grasp_loss_is_summed_smooth_l1_per_map():
    rng = np.random.default_rng(0)
    pred = rng.normal(0, 1.5, (2, 8, 8, 4)).astype(np.float32)  # both sides of |d| = 1
    target = rng.uniform(-1, 1, (2, 8, 8, 4)).astype(np.float32)
    terms = grasp_loss_terms(jnp.asarray(pred), jnp.asarray(target))
    assert list(terms) == list(OUTPUTS)
    for i, name in enumerate(OUTPUTS):
        np.testing.assert_allclose(
            float(terms[name]), _smooth_l1_numpy(pred[..., i], target[..., i]), rtol=1e-6
        )
    total = float(grasp_loss(jnp.asarray(pred), jnp.asarray(target)))
    np.testing.assert_allclose(total, sum(float(v) for v in terms.values()), rtol=1e-6)
    with pytest.raises(ValueError, match=r"\(B, H, W, 4\)"):
        grasp_loss(jnp.zeros((2, 8, 8, 3)), jnp.zeros((2, 8, 8, 3)))
