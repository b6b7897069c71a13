"""``fused``: a sequential scan that discretises inside its step, with a hand-written VJP.

Forward: ``lax.scan`` over L (nested: chunks of ``chunk`` steps) on the float32 state
``x (B, G, N, Dg)``; each step forms ``exp(delta[l] * A)`` and ``delta[l] * u[l] * B[l]``
for that position only, so no ``(B, D, L, N)`` array ever exists. The state of the first
position of every chunk is kept: ``(L / chunk)`` states are all the residuals it saves
besides its inputs.

Backward (``custom_vjp``): a reverse scan over chunks. For each chunk it recomputes the
chunk's states from the saved boundary state (``chunk`` states live at a time), then runs
the adjoint recurrence ``h[l] = exp(delta[l+1] A) h[l+1] + C[l] dy[l]`` backwards through
the chunk, forming every input gradient in the same step. Memory is O(B D N (L/chunk +
chunk)) instead of autodiff's O(B D N L).

Layout: channels are split as ``D = G * Dg`` and the state keeps ``Dg`` minor, so every
step is vectorised over contiguous channels and the sums over N are plain vector adds
(a minor-axis reduction of length 16 is several times slower on XLA:CPU).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from hmt_jax.ops.scan_common import core_reference, selective_scan_reference, with_core

__all__ = [
    "selective_scan_fused",
    "selective_scan_reference",
    "fused_core",
    "core_reference",
    "make_fused",
]

DEFAULT_CHUNK = 32


def _time_major(u, delta, B, C, groups):
    """(B, D, L) -> (L, B, G, Dg); (B, G, N, L) -> (L, B, G, N)."""
    b, d, l = u.shape
    tm = lambda a: jnp.moveaxis(a.reshape(b, groups, d // groups, l), -1, 0)  # noqa: E731
    return tm(u), tm(delta), jnp.moveaxis(B, -1, 0), jnp.moveaxis(C, -1, 0)


def _pad_chunks(arrays, length, chunk):
    """Pads axis 0 to a multiple of ``chunk`` with zeros and splits it (nc, chunk, ...).

    Zero delta makes the padded steps identities (exp(0) = 1, zero input), so the padding
    never changes a real state; the padded outputs are dropped by the caller.
    """
    nc = -(-length // chunk)
    pad = nc * chunk - length
    out = []
    for a in arrays:
        if pad:
            a = jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1))
        out.append(a.reshape((nc, chunk) + a.shape[1:]))
    return out


def _step(At, x, dt, ut, bt):
    """One recurrence step. x (B, G, N, Dg); dt, ut (B, G, Dg); bt (B, G, N); At (G, N, Dg)."""
    a = jnp.exp(dt[:, :, None, :] * At)  # (B, G, N, Dg)
    return a * x + (dt * ut)[:, :, None, :] * bt[..., None], a


def _forward(At, u_t, d_t, B_t, C_t, chunk):
    """Chunked forward. Inputs time-major; returns y (L, B, G, Dg) and chunk-start states."""
    length = u_t.shape[0]
    b, g, n, dg = B_t.shape[1], B_t.shape[2], B_t.shape[3], u_t.shape[-1]
    xs = _pad_chunks((u_t, d_t, B_t, C_t), length, chunk)

    def inner(x, inp):
        ut, dt, bt, ct = inp
        x, _ = _step(At, x, dt, ut, bt)
        return x, jnp.einsum("bgnd,bgn->bgd", x, ct)  # y: (B, G, Dg)

    def outer(x, inp):
        x_end, y = jax.lax.scan(inner, x, inp)
        return x_end, (y, x)  # x: the state before the chunk's first step

    x0 = jnp.zeros((b, g, n, dg), jnp.float32)
    _, (y, starts) = jax.lax.scan(outer, x0, xs)
    y = y.reshape((-1,) + y.shape[2:])[:length]  # (L, B, G, Dg)
    return y, starts  # starts: (nc, B, G, N, Dg)


def _backward(At, u_t, d_t, B_t, C_t, starts, dy_t, chunk):
    """Reverse scan over chunks; returns (du, ddelta, dA (G, N, Dg), dB, dC) time-major."""
    length = u_t.shape[0]
    xs = _pad_chunks((u_t, d_t, B_t, C_t, dy_t), length, chunk)

    def recompute(x, inp):
        ut, dt, bt = inp
        x_new, _ = _step(At, x, dt, ut, bt)
        return x_new, x  # the state before the step: the x[l-1] the adjoint needs

    def reverse(carry, inp):
        g, dA = carry  # g = exp(delta[l+1] A) h[l+1]: (B, G, N, Dg); dA (B, G, N, Dg)
        xp, ut, dt, bt, ct, dyt = inp
        x, a = _step(At, xp, dt, ut, bt)
        h = g + ct[..., None] * dyt[:, :, None, :]  # dL/dx[l]
        s = h * xp * a  # d/d(delta A) of this step, per state
        hB = jnp.einsum("bgnd,bgn->bgd", h, bt)  # (B, G, Dg)
        du = dt * hB
        ddt = jnp.einsum("bgnd,gnd->bgd", s, At) + ut * hB
        dB = jnp.einsum("bgnd,bgd->bgn", h, dt * ut)
        dC = jnp.einsum("bgnd,bgd->bgn", x, dyt)
        return (a * h, dA + s * dt[:, :, None, :]), (du, ddt, dB, dC)

    def outer(carry, inp):
        x0, ut, dt, bt, ct, dyt = inp
        _, xprev = jax.lax.scan(recompute, x0, (ut, dt, bt))  # (chunk, B, G, N, Dg)
        return jax.lax.scan(reverse, carry, (xprev, ut, dt, bt, ct, dyt), reverse=True)

    zero = jnp.zeros_like(starts[0])
    (_, dA), grads = jax.lax.scan(outer, (zero, zero), (starts, *xs), reverse=True)
    du, ddt, dB, dC = (a.reshape((-1,) + a.shape[2:])[:length] for a in grads)
    return du, ddt, jnp.sum(dA, axis=0), dB, dC


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _core_tm(At, u_t, d_t, B_t, C_t, chunk):
    return _forward(At, u_t, d_t, B_t, C_t, chunk)[0]


def _core_tm_fwd(At, u_t, d_t, B_t, C_t, chunk):
    y, starts = _forward(At, u_t, d_t, B_t, C_t, chunk)
    return y, (At, u_t, d_t, B_t, C_t, starts)


def _core_tm_bwd(chunk, res, dy):
    At, u_t, d_t, B_t, C_t, starts = res
    du, ddt, dA, dB, dC = _backward(At, u_t, d_t, B_t, C_t, starts, dy, chunk)
    return dA, du, ddt, dB, dC


_core_tm.defvjp(_core_tm_fwd, _core_tm_bwd)


def fused_core(u, delta, A, B, C, *, chunk: int = DEFAULT_CHUNK):
    """Scan core: u, delta (B, D, L) f32; A (D, N); B, C (B, G, N, L) -> y (B, D, L) f32.

    ``chunk`` is the recompute granularity of the backward pass (states saved every
    ``chunk`` steps); it does not change the result.
    """
    b, d, l = u.shape
    g, n = B.shape[1], A.shape[1]
    At = jnp.swapaxes(A.reshape(g, d // g, n), 1, 2)  # (G, N, Dg)
    u_t, d_t, B_t, C_t = _time_major(u, delta, B, C, g)
    y = _core_tm(At, u_t, d_t, B_t, C_t, min(chunk, max(l, 1)))  # (L, B, G, Dg)
    return jnp.moveaxis(y, 0, -1).reshape(b, d, l)


def make_fused(chunk: int = DEFAULT_CHUNK):
    """``fused`` with another backward chunk length (same signature as the reference)."""
    return with_core(functools.partial(fused_core, chunk=chunk), "selective_scan_fused")


selective_scan_fused = make_fused()
selective_scan_fused.__doc__ = """Sequential scan with a recomputing ``custom_vjp``.

u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
Returns (B, D, L) in u's dtype; float32 state; never materialises (B, D, L, N).
"""
