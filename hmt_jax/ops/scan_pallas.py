"""``pallas``: the selective scan as a Pallas GPU kernel (Triton lowering), with its VJP.

One program per (batch, block of ``block_d`` channels) keeps that block's float32 state
``x (block_d, N)`` in registers and walks L in blocks of ``block_l`` positions; inside a
block the positions are unrolled at trace time. Per position it loads ``u, delta`` for its
channels and ``B, C`` for its group (a few hundred bytes), discretises, updates the state
and stores ``y``: HBM traffic is the minimum (read u, delta, B, C; write y), and the state
of every block start is written out for the backward pass.

Backward (``custom_vjp``): a second kernel walks the L blocks in reverse. Per block it
reloads the saved start state, recomputes the block's states (kept in registers: the
block is unrolled, so they are ``block_l`` separate values, no dynamic register
indexing), then runs the adjoint recurrence backwards through the block and stores
``du, ddelta`` and this channel block's partial sums of ``dB, dC``; ``dA`` accumulates in
registers. The partial ``dB, dC`` of the channel blocks of one group, and ``dA`` over the
batch, are summed outside the kernel (deterministic, no atomics).

Shapes handed to the kernels are padded so that every loaded tile is a power of two (a
Triton requirement): N to a power of two (A, B, C padded with 0: those states stay 0),
L to a multiple of ``block_l`` (delta = 0: identity steps). ``block_d`` is the largest
power of two dividing ``D / G`` that does not exceed the requested one, so a channel block
never straddles two groups.

Verified here (CPU only): the kernels in ``interpret=True`` mode (the Pallas HLO
interpreter: the grid becomes a loop and every ref access a slice) against the reference,
outputs and gradients; and that both kernels lower to Triton IR for the ``cuda`` platform
(``jax.export`` without a GPU). Not verified without a GPU: Triton compilation to PTX,
runtime behaviour and speed; ``benchmarks/gpu_check.sh`` runs those checks on a GPU.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from hmt_jax.ops.scan_common import core_reference, selective_scan_reference, with_core

__all__ = [
    "PallasConfig",
    "selective_scan_pallas",
    "selective_scan_reference",
    "pallas_core",
    "core_reference",
    "make_pallas",
]


@dataclasses.dataclass(frozen=True)
class PallasConfig:
    """Block sizes and launch parameters of the Pallas kernels.

    block_d: channels per program in the forward kernel (an upper bound: see module doc).
    block_d_bwd: channels per program in the backward kernel, smaller because it holds
        ``block_l`` recomputed states in registers.
    block_l: positions per L block, unrolled at trace time; the forward saves one state
        per block for the backward.
    num_warps, num_stages: Triton launch parameters.
    interpret: run the kernels in the Pallas interpreter; None means "when the default
        backend is not a GPU" (the tests' CPU mode).
    """

    block_d: int = 32
    block_d_bwd: int = 16
    block_l: int = 16
    num_warps: int = 4
    num_stages: int = 1
    interpret: bool | None = None

    def __post_init__(self):
        for name in ("block_d", "block_d_bwd", "block_l"):
            v = getattr(self, name)
            if v < 1 or v & (v - 1):
                raise ValueError(f"PallasConfig.{name} must be a power of two, got {v}")


def _pow2_divisor(n: int, cap: int) -> int:
    """Largest power of two dividing n and at most cap."""
    p = 1
    while p * 2 <= cap and n % (p * 2) == 0:
        p *= 2
    return p


def _next_pow2(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


def _params(cfg: PallasConfig):
    interpret = cfg.interpret
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    # Triton, not the default Mosaic GPU lowering: the kernel is a per-thread register
    # recurrence with pointer loads, which is Triton's model.
    from jax.experimental.pallas import triton as plt

    params = plt.CompilerParams(num_warps=cfg.num_warps, num_stages=cfg.num_stages)
    return dict(interpret=interpret, compiler_params=params)


def _fwd_kernel(block_l, nblk, u_ref, dt_ref, a_ref, b_ref, c_ref, y_ref, xs_ref):
    """u, dt, y: (bd, Lp); a: (bd, Np); b, c: (Np, Lp); xs: (nblk, bd, Np)."""
    A = a_ref[...]  # (bd, Np)

    def block(k, x):  # x: (bd, Np) float32 state
        xs_ref[k] = x
        l0 = k * block_l
        for i in range(block_l):  # unrolled: independent loads can be issued early
            t = l0 + i
            dt = dt_ref[:, t]  # (bd,)
            x = jnp.exp(dt[:, None] * A) * x + (dt * u_ref[:, t])[:, None] * b_ref[:, t][None, :]
            y_ref[:, t] = jnp.sum(x * c_ref[:, t][None, :], axis=1)
        return x

    jax.lax.fori_loop(0, nblk, block, jnp.zeros(A.shape, jnp.float32))


def _bwd_kernel(
    block_l, nblk, u_ref, dt_ref, a_ref, b_ref, c_ref, xs_ref, dy_ref,
    du_ref, ddt_ref, da_ref, db_ref, dc_ref,
):  # fmt: skip
    """Inputs as the forward plus dy (bd, Lp); outputs du, ddt (bd, Lp), da (bd, Np) and
    this channel block's partial db, dc (Np, Lp)."""
    A = a_ref[...]  # (bd, Np)

    def block(kk, carry):
        g, dA = carry  # g = exp(delta[l+1] A) h[l+1], (bd, Np); dA (bd, Np)
        k = nblk - 1 - kk
        l0 = k * block_l
        x = xs_ref[k]
        xprev = []
        for i in range(block_l):  # recompute the block's states from its saved start
            t = l0 + i
            dt = dt_ref[:, t]
            xprev.append(x)
            x = jnp.exp(dt[:, None] * A) * x + (dt * u_ref[:, t])[:, None] * b_ref[:, t][None, :]
        for i in reversed(range(block_l)):
            t = l0 + i
            dt, ut = dt_ref[:, t], u_ref[:, t]  # (bd,)
            bt, ct = b_ref[:, t], c_ref[:, t]  # (Np,)
            dy = dy_ref[:, t]
            xp = xprev[i]
            a = jnp.exp(dt[:, None] * A)  # recomputed rather than held: registers are scarce
            x = a * xp + (dt * ut)[:, None] * bt[None, :]
            h = g + dy[:, None] * ct[None, :]  # dL/dx[t]
            s = h * xp * a
            hb = jnp.sum(h * bt[None, :], axis=1)  # (bd,)
            du_ref[:, t] = dt * hb
            ddt_ref[:, t] = jnp.sum(s * A, axis=1) + ut * hb
            db_ref[:, t] = jnp.sum(h * (dt * ut)[:, None], axis=0)  # (Np,)
            dc_ref[:, t] = jnp.sum(x * dy[:, None], axis=0)
            dA = dA + s * dt[:, None]
            g = a * h
        return g, dA

    zero = jnp.zeros(A.shape, jnp.float32)
    _, dA = jax.lax.fori_loop(0, nblk, block, (zero, zero))
    da_ref[...] = dA


def _pad(u, delta, A, B, C, cfg):
    """Pads N to a power of two and L to a multiple of block_l (see module doc)."""
    b, d, l = u.shape
    n = A.shape[1]
    npad = _next_pow2(n) - n
    lp = -(-l // cfg.block_l) * cfg.block_l
    pl_ = lp - l
    u = jnp.pad(u, ((0, 0), (0, 0), (0, pl_)))
    delta = jnp.pad(delta, ((0, 0), (0, 0), (0, pl_)))
    A = jnp.pad(A, ((0, 0), (0, npad)))
    B = jnp.pad(B, ((0, 0), (0, 0), (0, npad), (0, pl_)))
    C = jnp.pad(C, ((0, 0), (0, 0), (0, npad), (0, pl_)))
    return u, delta, A, B, C


def _specs(bd, dg, np_, lp, nblk):
    row = pl.BlockSpec((None, bd, lp), lambda b, j: (b, j, 0))  # (B, D, Lp) -> (bd, Lp)
    a = pl.BlockSpec((bd, np_), lambda b, j: (j, 0))
    grp = pl.BlockSpec((None, None, np_, lp), lambda b, j: (b, j * bd // dg, 0, 0))
    xs = pl.BlockSpec((None, nblk, bd, np_), lambda b, j: (b, 0, j, 0))
    return row, a, grp, xs


def _forward(u, delta, A, B, C, cfg):
    """Padded inputs -> y (B, D, Lp), states at block starts (B, nblk, D, Np)."""
    b, d, lp = u.shape
    g, np_ = B.shape[1], A.shape[1]
    dg = d // g
    bd = _pow2_divisor(dg, cfg.block_d)
    nblk = lp // cfg.block_l
    row, a, grp, xs = _specs(bd, dg, np_, lp, nblk)
    return pl.pallas_call(
        functools.partial(_fwd_kernel, cfg.block_l, nblk),
        out_shape=(
            jax.ShapeDtypeStruct((b, d, lp), jnp.float32),
            jax.ShapeDtypeStruct((b, nblk, d, np_), jnp.float32),
        ),
        grid=(b, d // bd),
        in_specs=[row, row, a, grp, grp],
        out_specs=(row, xs),
        name="selective_scan_fwd",
        **_params(cfg),
    )(u, delta, A, B, C)


def _backward(u, delta, A, B, C, xs, dy, cfg):
    """Padded inputs, saved states and dy (B, D, Lp) -> (du, ddelta, dA, dB, dC)."""
    b, d, lp = u.shape
    g, np_ = B.shape[1], A.shape[1]
    dg = d // g
    bd = _pow2_divisor(dg, cfg.block_d_bwd)
    nblk = lp // cfg.block_l
    row, a, grp, xs_spec = _specs(bd, dg, np_, lp, nblk)
    part = pl.BlockSpec((None, None, np_, lp), lambda b, j: (b, j, 0, 0))
    da = pl.BlockSpec((None, bd, np_), lambda b, j: (b, j, 0))
    du, ddt, dA, dB, dC = pl.pallas_call(
        functools.partial(_bwd_kernel, cfg.block_l, nblk),
        out_shape=(
            jax.ShapeDtypeStruct((b, d, lp), jnp.float32),
            jax.ShapeDtypeStruct((b, d, lp), jnp.float32),
            jax.ShapeDtypeStruct((b, d, np_), jnp.float32),
            jax.ShapeDtypeStruct((b, d // bd, np_, lp), jnp.float32),
            jax.ShapeDtypeStruct((b, d // bd, np_, lp), jnp.float32),
        ),
        grid=(b, d // bd),
        in_specs=[row, row, a, grp, grp, xs_spec, row],
        out_specs=(row, row, da, part, part),
        name="selective_scan_bwd",
        **_params(cfg),
    )(u, delta, A, B, C, xs, dy)
    # the channel blocks of one group are consecutive: sum their partial dB, dC
    dB = dB.reshape(b, g, dg // bd, np_, lp).sum(axis=2)
    dC = dC.reshape(b, g, dg // bd, np_, lp).sum(axis=2)
    return du, ddt, dA.sum(axis=0), dB, dC


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _core(u, delta, A, B, C, cfg):
    l = u.shape[-1]
    y, _ = _forward(*_pad(u, delta, A, B, C, cfg), cfg)
    return y[..., :l]


def _core_fwd(u, delta, A, B, C, cfg):
    l = u.shape[-1]
    padded = _pad(u, delta, A, B, C, cfg)
    y, xs = _forward(*padded, cfg)
    return y[..., :l], (padded, xs, l, A.shape[1])


def _core_bwd(cfg, res, dy):
    padded, xs, l, n = res
    dy = jnp.pad(dy, ((0, 0), (0, 0), (0, padded[0].shape[-1] - l)))
    du, ddt, dA, dB, dC = _backward(*padded, xs, dy, cfg)
    return du[..., :l], ddt[..., :l], dA[:, :n], dB[:, :, :n, :l], dC[:, :, :n, :l]


_core.defvjp(_core_fwd, _core_bwd)


def pallas_core(u, delta, A, B, C, *, config: PallasConfig = PallasConfig()):
    """Scan core: u, delta (B, D, L) f32; A (D, N); B, C (B, G, N, L) -> y (B, D, L) f32."""
    return _core(u, delta, A, B, C, config)


def make_pallas(config: PallasConfig = PallasConfig()):
    """``pallas`` with other block sizes (same signature as the reference)."""
    return with_core(functools.partial(pallas_core, config=config), "selective_scan_pallas")


selective_scan_pallas = make_pallas()
selective_scan_pallas.__doc__ = """Pallas GPU kernel (interpreted on CPU), ``custom_vjp``.

u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
Returns (B, D, L) in u's dtype; float32 state in registers; see ``PallasConfig``.
"""
