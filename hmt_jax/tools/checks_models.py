"""Parity checkers for the model blocks (kinds swin_block, patch_merging, ss2d, vss_block,
double_conv), registered in ``hmt_jax.tools.parity.CHECKERS``.

Each builds our block from the fixture's ``config``, imports the fixture's torch state_dict
with the block's own ``load_torch_*`` function, runs the fixture input and compares the
output; then it differentiates ``sum(output * cotangent)`` with respect to the input and to
the *torch-layout* parameters by tracing through the import itself, so the gradients come out
in torch layout and compare key by key with ``grad/param/*``. Layouts are adapted here: Swin
fixtures are tokens (B, H*W, C), DoubleConv NCHW; our blocks are channels-last.

Tolerance: float32 parity at 1e-5 of each array's scale (``parity.close``). Gradients of the
scan and attention blocks sum over hundreds of terms in a different order than torch, which
costs a few ulps of the scale, well inside it.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hmt_jax.models.conv import DoubleConv, load_torch_double_conv
from hmt_jax.models.swin import (
    PatchMerging,
    SwinTransformerBlock,
    load_torch_patch_merging,
    load_torch_swin_block,
)
from hmt_jax.models.vmamba import SS2D, VSSBlock, load_torch_ss2d, load_torch_vss_block
from hmt_jax.tools.parity import Comparison, Fixture, close

TOL = 1e-5
# The scan implementation the checkers run; "auto" is what the model uses by default.
SCAN_IMPL = "auto"


def block_parity(
    fx: Fixture,
    module: nnx.Module,
    loader: Callable[[nnx.Module, dict], None],
    to_ours: Callable[[jax.Array], jax.Array] = lambda x: x,
    from_ours: Callable[[jax.Array], jax.Array] = lambda y: y,
    tol: float = TOL,
) -> list[Comparison]:
    """Output and gradients (input and every ``grad/param/*``) of one block against ``fx``."""
    params = fx.group("param")
    # Parameters with a recorded gradient are differentiated; the rest are buffers (index,
    # mask) that the importer only checks, so they stay concrete numpy.
    trainable = {k: jnp.asarray(v) for k, v in params.items() if f"grad/param/{k}" in fx}
    buffers = {k: v for k, v in params.items() if k not in trainable}
    graphdef, state = nnx.split(module)

    # The module state is an argument (not a closure) so that merge() inside a trace builds
    # Variables at that trace level, which the importer may then overwrite.
    def run(p, x, state):
        m = nnx.merge(graphdef, state, copy=True)
        loader(m, {**buffers, **p})
        return from_ours(m(to_ours(x)))

    def objective(p, x, state):
        y = run(p, x, state)
        return jnp.sum(y * cot), y

    x = jnp.asarray(fx["input/x"])
    cot = jnp.asarray(fx["cotangent"])
    want_y = next(iter(fx.group("output").values()))
    # One compiled program gives the output (as aux) and both gradients.
    grad_fn = jax.jit(jax.grad(objective, argnums=(0, 1), has_aux=True))
    (gp, gx), y = grad_fn(trainable, x, state)
    out = [close("output", y, want_y, tol)]
    out.append(close("grad/input", gx, fx["grad/input"], tol))
    for k in sorted(trainable):
        out.append(close(f"grad/param/{k}", gp[k], fx[f"grad/param/{k}"], tol))
    return out


def _tokens_to_map(h: int, w: int):
    return lambda x: x.reshape(x.shape[0], h, w, x.shape[-1])


def _map_to_tokens(y):
    return y.reshape(y.shape[0], -1, y.shape[-1])


def check_swin_block(fx: Fixture) -> list[Comparison]:
    c = fx.config
    block = SwinTransformerBlock(
        c["dim"],
        (c["height"], c["width"]),
        c["num_heads"],
        window_size=c["window_size"],
        shift_size=c["shift_size"],
        mlp_ratio=c["mlp_ratio"],
        rngs=nnx.Rngs(0),
    )
    return block_parity(
        fx, block, load_torch_swin_block, _tokens_to_map(c["height"], c["width"]), _map_to_tokens
    )


def check_patch_merging(fx: Fixture) -> list[Comparison]:
    c = fx.config
    merge = PatchMerging(c["dim"], rngs=nnx.Rngs(0))
    return block_parity(
        fx, merge, load_torch_patch_merging, _tokens_to_map(c["height"], c["width"]), _map_to_tokens
    )


def check_ss2d(fx: Fixture) -> list[Comparison]:
    c = fx.config
    block = SS2D(
        c["d_model"],
        d_state=c["d_state"],
        d_conv=c["d_conv"],
        expand=c["expand"],
        dt_rank=c["dt_rank"],
        scan_impl=SCAN_IMPL,
        rngs=nnx.Rngs(0),
    )
    return block_parity(fx, block, load_torch_ss2d)


def check_vss_block(fx: Fixture) -> list[Comparison]:
    c = fx.config
    block = VSSBlock(c["hidden_dim"], d_state=c["d_state"], scan_impl=SCAN_IMPL, rngs=nnx.Rngs(0))
    return block_parity(fx, block, load_torch_vss_block)


def check_double_conv(fx: Fixture) -> list[Comparison]:
    """Eval output (running stats), train output (batch stats) and the running stats after that
    one train-mode call (torch momentum 0.1, unbiased variance)."""
    c = fx.config
    block = DoubleConv(c["cin"], c["cout"], c["cmid"], rngs=nnx.Rngs(0))
    load_torch_double_conv(block, fx.group("param"))
    x = jnp.asarray(fx["input/x"]).transpose(0, 2, 3, 1)  # NCHW -> NHWC

    def nchw(y):
        return np.asarray(y).transpose(0, 3, 1, 2)

    block.eval()
    out = [close("output/eval", nchw(block(x)), fx["output/eval"], TOL)]
    block.train()
    out.append(close("output/train", nchw(block(x)), fx["output/train"], TOL))
    after = fx.group("after_train_step")
    for name, bn in (("1", block.bn1), ("4", block.bn2)):
        out.append(close(f"{name}.running_mean", bn.mean[...], after[f"{name}.running_mean"], TOL))
        out.append(close(f"{name}.running_var", bn.var[...], after[f"{name}.running_var"], TOL))
    return out
