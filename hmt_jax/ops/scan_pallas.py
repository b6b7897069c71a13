"""``pallas``: the selective scan as a Pallas GPU kernel (Triton lowering), with its VJP.

One program per (batch, block of ``block_d`` channels, L segment) keeps that block's
float32 state ``x (block_d, N)`` in registers and walks its segment of L in blocks of
``block_l`` positions; inside a block the positions are unrolled at trace time. Per
position it loads ``u, delta`` for its channels and ``B, C`` for its group (a few hundred
bytes), discretises, updates the state and stores ``y``: HBM traffic is the minimum (read
u, delta, B, C; write y), and the state of every block start is written out for the
backward pass.

Backward (``custom_vjp``): a second kernel walks the L blocks in reverse. Per block it
reloads the saved start state, recomputes the block's states (kept in registers: the
block is unrolled, so they are ``block_l`` separate values, no dynamic register
indexing), then runs the adjoint recurrence backwards through the block and stores
``du, ddelta`` and this channel block's partial sums of ``dB, dC``; ``dA`` accumulates in
registers. The partial ``dB, dC`` of the channel blocks of one group, and ``dA`` over the
batch, are summed outside the kernel (deterministic, no atomics).

Segments: a sequential walk over all of L leaves a GPU idle when B * D / block_d is small
(24 programs for one 56x56 SS2D map), so L is cut into S segments scanned in parallel.
The recurrence is affine in its entry state, ``x_end = P x_entry + x_end|zero`` with the
diagonal decay ``P = exp(A * sum(delta over the segment))``, so a first kernel computes
each segment's end state from zero, a short scan over S outside the kernels gives every
segment its true entry state, and the main kernel rescans each segment from it (twice the
exps, S times the parallelism). The backward does the same for the adjoint carry, whose
recurrence ``g = exp(delta A) (g + dy C)`` is affine too.

Shapes handed to the kernels are padded so that every loaded tile is a power of two (a
Triton requirement): N to a power of two (A, B, C padded with 0: those states stay 0),
L to a multiple of ``block_l`` (delta = 0: identity steps). ``block_d`` is the largest
power of two dividing ``D / G`` that does not exceed the requested one, so a channel block
never straddles two groups.

Tests (on a CPU): the kernels in ``interpret=True`` mode (the Pallas HLO interpreter: the
grid becomes a loop and every ref access a slice) against the reference, outputs and
gradients, with and without segments; and that all four kernels lower to Triton IR for the
``cuda`` platform (``jax.export`` without a GPU). Triton's compilation to PTX, the run on a
GPU and its speed are what ``benchmarks/gpu_check.sh`` checks on a GPU (not yet run:
docs/roadmap.md).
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
    segments: L is cut into this many segments scanned by separate programs (None: enough
        for about ``target_programs`` programs, see ``_segments``); the carries between
        segments are combined outside the kernels (module doc).
    target_programs: programs to aim for when ``segments`` is None (a few per GPU SM).
    num_warps, num_stages: Triton launch parameters.
    interpret: run the kernels in the Pallas interpreter; None means "when the default
        backend is not a GPU" (the tests' CPU mode).
    """

    block_d: int = 32
    block_d_bwd: int = 16
    block_l: int = 16
    segments: int | None = None
    target_programs: int = 512
    num_warps: int = 4
    num_stages: int = 1
    interpret: bool | None = None

    def __post_init__(self):
        for name in ("block_d", "block_d_bwd", "block_l"):
            v = getattr(self, name)
            if v < 1 or v & (v - 1):
                raise ValueError(f"PallasConfig.{name} must be a power of two, got {v}")
        if self.segments is not None and self.segments < 1:
            raise ValueError(f"PallasConfig.segments must be >= 1, got {self.segments}")


def _pow2_divisor(n: int, cap: int) -> int:
    """Largest power of two dividing n and at most cap."""
    p = 1
    while p * 2 <= cap and n % (p * 2) == 0:
        p *= 2
    return p


def _next_pow2(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


def _segments(cfg: PallasConfig, nblk: int, programs: int) -> int:
    """Segments of L: a divisor of the block count (so no padding). The requested one, or
    the smallest that brings the programs up to ``target_programs`` while keeping >= 4
    blocks per segment (else the largest that keeps them)."""
    if cfg.segments:
        return max(s for s in range(1, nblk + 1) if nblk % s == 0 and s <= cfg.segments)
    want = -(-cfg.target_programs // programs)
    ok = [s for s in range(1, max(1, nblk // 4) + 1) if nblk % s == 0]
    return min([s for s in ok if s >= want], default=ok[-1])


def _params(cfg: PallasConfig):
    interpret = cfg.interpret
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    # Triton, not the default Mosaic GPU lowering: the kernel is a per-thread register
    # recurrence with pointer loads, which is Triton's model.
    from jax.experimental.pallas import triton as plt

    params = plt.CompilerParams(num_warps=cfg.num_warps, num_stages=cfg.num_stages)
    return dict(interpret=interpret, compiler_params=params)


# All kernels see one (batch, channel block, L segment): rows (bd, Ls), A (bd, Np),
# B/C (Np, Ls), states (nbs, bd, Np) with nbs = Ls / block_l; t below is segment-local.


def _update(A, x, dt, u, b):
    """x (bd, Np) -> next state; dt, u (bd,); b (Np,)."""
    return jnp.exp(dt[:, None] * A) * x + (dt * u)[:, None] * b[None, :]


def _fwd_kernel(block_l, nbs, u_ref, dt_ref, a_ref, b_ref, c_ref, x0_ref, y_ref, xs_ref):
    """y = the scan from the segment's entry state x0; xs = the state at each block start."""
    A = a_ref[...]  # (bd, Np)

    def block(k, x):  # x: (bd, Np) float32 state
        xs_ref[k] = x
        for i in range(block_l):  # unrolled: independent loads can be issued early
            t = k * block_l + i
            x = _update(A, x, dt_ref[:, t], u_ref[:, t], b_ref[:, t])
            y_ref[:, t] = jnp.sum(x * c_ref[:, t][None, :], axis=1)
        return x

    jax.lax.fori_loop(0, nbs, block, x0_ref[...])


def _fwd_end_kernel(block_l, nbs, u_ref, dt_ref, a_ref, b_ref, xe_ref):
    """The segment's end state from a zero entry state (first pass of the segment split)."""
    A = a_ref[...]

    def block(k, x):
        for i in range(block_l):
            t = k * block_l + i
            x = _update(A, x, dt_ref[:, t], u_ref[:, t], b_ref[:, t])
        return x

    xe_ref[...] = jax.lax.fori_loop(0, nbs, block, jnp.zeros(A.shape, jnp.float32))


def _bwd_start_kernel(block_l, nbs, dt_ref, a_ref, c_ref, dy_ref, gs_ref):
    """The adjoint carry leaving the segment's start from a zero carry at its end."""
    A = a_ref[...]

    def block(kk, g):
        k = nbs - 1 - kk
        for i in reversed(range(block_l)):
            t = k * block_l + i
            dt = dt_ref[:, t]
            g = jnp.exp(dt[:, None] * A) * (g + dy_ref[:, t][:, None] * c_ref[:, t][None, :])
        return g

    gs_ref[...] = jax.lax.fori_loop(0, nbs, block, jnp.zeros(A.shape, jnp.float32))


def _bwd_kernel(
    block_l, nbs, u_ref, dt_ref, a_ref, b_ref, c_ref, xs_ref, dy_ref, g0_ref,
    du_ref, ddt_ref, da_ref, db_ref, dc_ref,
):  # fmt: skip
    """Gradients of the segment given its block-start states xs and the adjoint carry g0
    entering from its end: du, ddt (bd, Ls), this segment's dA (bd, Np), and this channel
    block's partial db, dc (Np, Ls)."""
    A = a_ref[...]  # (bd, Np)

    def block(kk, carry):
        g, dA = carry  # g = exp(delta[l+1] A) h[l+1], (bd, Np); dA (bd, Np)
        k = nbs - 1 - kk
        x = xs_ref[k]
        xprev = []
        for i in range(block_l):  # recompute the block's states from its saved start
            t = k * block_l + i
            xprev.append(x)
            x = _update(A, x, dt_ref[:, t], u_ref[:, t], b_ref[:, t])
        for i in reversed(range(block_l)):
            t = k * block_l + i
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

    _, dA = jax.lax.fori_loop(0, nbs, block, (g0_ref[...], jnp.zeros(A.shape, jnp.float32)))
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


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Static launch geometry of one call."""

    bd: int  # channels per program
    dg: int  # channels per group
    np_: int  # padded N
    ls: int  # positions per segment
    nseg: int
    nbs: int  # L blocks per segment

    def specs(self):
        bd, dg, np_, ls, nbs = self.bd, self.dg, self.np_, self.ls, self.nbs
        row = pl.BlockSpec((None, bd, ls), lambda b, j, s: (b, j, s))  # (B, D, Lp)
        a = pl.BlockSpec((bd, np_), lambda b, j, s: (j, 0))  # (D, Np)
        grp = pl.BlockSpec((None, None, np_, ls), lambda b, j, s: (b, j * bd // dg, 0, s))
        xs = pl.BlockSpec((None, nbs, bd, np_), lambda b, j, s: (b, s, j, 0))  # (B, nblk, D, Np)
        seg = pl.BlockSpec((None, None, bd, np_), lambda b, j, s: (b, s, j, 0))  # (B, S, D, Np)
        part = pl.BlockSpec((None, None, np_, ls), lambda b, j, s: (b, j, 0, s))  # (B, D/bd, ..)
        return row, a, grp, xs, seg, part


def _layout(d, g, np_, lp, bd_cap, cfg, batch) -> _Layout:
    dg = d // g
    bd = _pow2_divisor(dg, bd_cap)
    nblk = lp // cfg.block_l
    nseg = _segments(cfg, nblk, batch * (d // bd))
    return _Layout(bd, dg, np_, lp // nseg, nseg, nblk // nseg)


def _segment_decay(delta, A, nseg):
    """exp(A * sum of delta over each segment): the decay a segment applies to the state
    entering it, (B, S, D, Np)."""
    b, d, lp = delta.shape
    tot = delta.reshape(b, d, nseg, lp // nseg).sum(-1)  # (B, D, S)
    return jnp.exp(jnp.einsum("bds,dn->bsdn", tot, A))


def _forward(u, delta, A, B, C, cfg):
    """Padded inputs -> y (B, D, Lp), states at block starts (B, nblk, D, Np)."""
    b, d, lp = u.shape
    g, np_ = B.shape[1], A.shape[1]
    lay = _layout(d, g, np_, lp, cfg.block_d, cfg, b)
    row, a, grp, xs_spec, seg, _ = lay.specs()
    grid = (b, d // lay.bd, lay.nseg)
    f32 = jnp.float32
    if lay.nseg == 1:
        x0 = jnp.zeros((b, 1, d, np_), f32)
    else:  # end states of the segments from zero, then the true entry state of each
        xe = pl.pallas_call(
            functools.partial(_fwd_end_kernel, cfg.block_l, lay.nbs),
            out_shape=jax.ShapeDtypeStruct((b, lay.nseg, d, np_), f32),
            grid=grid, in_specs=[row, row, a, grp], out_specs=seg,
            name="selective_scan_fwd_end", **_params(cfg),
        )(u, delta, A, B)  # fmt: skip
        decay = _segment_decay(delta, A, lay.nseg)

        def carry(x, inp):
            p, e = inp
            return p * x + e, x

        _, x0 = jax.lax.scan(
            carry, jnp.zeros((b, d, np_), f32), (jnp.moveaxis(decay, 1, 0), jnp.moveaxis(xe, 1, 0))
        )
        x0 = jnp.moveaxis(x0, 0, 1)  # (B, S, D, Np)
    return pl.pallas_call(
        functools.partial(_fwd_kernel, cfg.block_l, lay.nbs),
        out_shape=(
            jax.ShapeDtypeStruct((b, d, lp), f32),
            jax.ShapeDtypeStruct((b, lay.nseg * lay.nbs, d, np_), f32),
        ),
        grid=grid, in_specs=[row, row, a, grp, grp, seg], out_specs=(row, xs_spec),
        name="selective_scan_fwd", **_params(cfg),
    )(u, delta, A, B, C, x0)  # fmt: skip


def _backward(u, delta, A, B, C, xs, dy, cfg):
    """Padded inputs, saved states and dy (B, D, Lp) -> (du, ddelta, dA, dB, dC)."""
    b, d, lp = u.shape
    g, np_ = B.shape[1], A.shape[1]
    # the forward's block-start states are per block, so any channel block works here
    lay = _layout(d, g, np_, lp, cfg.block_d_bwd, cfg, b)
    row, a, grp, xs_spec, seg, part = lay.specs()
    grid = (b, d // lay.bd, lay.nseg)
    f32 = jnp.float32
    if lay.nseg == 1:
        g0 = jnp.zeros((b, 1, d, np_), f32)
    else:  # adjoint carries leaving each segment from zero, then the true entering ones
        gs = pl.pallas_call(
            functools.partial(_bwd_start_kernel, cfg.block_l, lay.nbs),
            out_shape=jax.ShapeDtypeStruct((b, lay.nseg, d, np_), f32),
            grid=grid, in_specs=[row, a, grp, row], out_specs=seg,
            name="selective_scan_bwd_start", **_params(cfg),
        )(delta, A, C, dy)  # fmt: skip
        decay = _segment_decay(delta, A, lay.nseg)

        def carry(gin, inp):
            p, e = inp
            return p * gin + e, gin

        _, g0 = jax.lax.scan(
            carry, jnp.zeros((b, d, np_), f32),
            (jnp.moveaxis(decay, 1, 0), jnp.moveaxis(gs, 1, 0)), reverse=True,
        )  # fmt: skip
        g0 = jnp.moveaxis(g0, 0, 1)  # (B, S, D, Np): the carry entering each segment's end
    nparts = d // lay.bd
    du, ddt, dA, dB, dC = pl.pallas_call(
        functools.partial(_bwd_kernel, cfg.block_l, lay.nbs),
        out_shape=(
            jax.ShapeDtypeStruct((b, d, lp), f32),
            jax.ShapeDtypeStruct((b, d, lp), f32),
            jax.ShapeDtypeStruct((b, lay.nseg, d, np_), f32),
            jax.ShapeDtypeStruct((b, nparts, np_, lp), f32),
            jax.ShapeDtypeStruct((b, nparts, np_, lp), f32),
        ),
        grid=grid,
        in_specs=[row, row, a, grp, grp, xs_spec, row, seg],
        out_specs=(row, row, seg, part, part),
        name="selective_scan_bwd",
        **_params(cfg),
    )(u, delta, A, B, C, xs, dy, g0)
    # the channel blocks of one group are consecutive: sum their partial dB, dC
    dB = dB.reshape(b, g, lay.dg // lay.bd, np_, lp).sum(axis=2)
    dC = dC.reshape(b, g, lay.dg // lay.bd, np_, lp).sum(axis=2)
    return du, ddt, dA.sum(axis=(0, 1)), dB, dC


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
