"""Shared pieces of every selective-scan implementation, and the ``reference`` oracle.

The recurrence, per batch b, channel d and state n, over positions l = 0..L-1::

    delta'  = softplus(delta + delta_bias)       (each optional)
    x[l]    = exp(delta'[l] * A[d, n]) * x[l-1] + delta'[l] * B[n, l] * u[l]
    y[l]    = sum_n C[n, l] * x[l, n]  +  D[d] * u[l]
    out[l]  = y[l] * silu(z[l])                  (optional gate)

Layouts follow mamba's ``selective_scan_ref``: ``u, delta, z: (B, D, L)``; ``A: (D, N)``;
``B, C: (B, N, L)`` or grouped ``(B, G, N, L)`` where group g serves channels
``g*D/G .. (g+1)*D/G - 1``; ``D, delta_bias: (D,)``. State is float32 whatever the input
dtype; the output is ``(B, D, L)`` in ``u``'s dtype.

Every fast implementation splits the op the same way (``with_core``): the bias, softplus,
skip term and gate are elementwise and left to XLA and plain autodiff, and only the scan
``y = core(u, delta', A, B, C)`` is implemented (and differentiated) by hand, on float32
inputs with B and C always grouped ``(B, G, N, L)``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

__all__ = ["selective_scan_reference", "with_core", "check_shapes", "groups_of"]

# core(u, delta, A, B, C) -> y: u, delta (B, D, L) f32; A (D, N) f32; B, C (B, G, N, L) f32
Core = Callable[[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


def _expand_groups(M: jax.Array, dim: int) -> jax.Array:
    """(B, N, L) -> (B, 1, N, L) broadcastable; (B, G, N, L) -> (B, D, N, L) per channel."""
    if M.ndim == 3:
        return M[:, None]
    groups = M.shape[1]
    if dim % groups:
        raise ValueError(f"B/C have {groups} groups, which does not divide D={dim}")
    return jnp.repeat(M, dim // groups, axis=1)


def check_shapes(u, delta, A, B, C, D, z, delta_bias):
    """Raises ValueError naming the argument whose shape does not fit ``u: (B, D, L)``."""
    if u.ndim != 3:
        raise ValueError(f"u must be (B, D, L), got shape {u.shape}")
    b, d, l = u.shape
    if delta.shape != u.shape:
        raise ValueError(f"delta must be (B, D, L) = {u.shape}, got {delta.shape}")
    if A.ndim != 2 or A.shape[0] != d:
        raise ValueError(f"A must be (D, N) with D={d}, got {A.shape}")
    n = A.shape[1]
    for name, M in (("B", B), ("C", C)):
        ok = (M.ndim == 3 and M.shape == (b, n, l)) or (
            M.ndim == 4 and M.shape[0] == b and M.shape[2:] == (n, l) and d % M.shape[1] == 0
        )
        if not ok:
            raise ValueError(
                f"{name} must be (B, N, L) = {(b, n, l)} or (B, G, N, L) with G dividing D={d}, "
                f"got {M.shape}"
            )
    if B.ndim == 4 and C.ndim == 4 and B.shape[1] != C.shape[1]:
        raise ValueError(f"B and C must have the same groups, got {B.shape} and {C.shape}")
    if z is not None and z.shape != u.shape:
        raise ValueError(f"z must be (B, D, L) = {u.shape}, got {z.shape}")
    for name, v in (("D", D), ("delta_bias", delta_bias)):
        if v is not None and v.shape != (d,):
            raise ValueError(f"{name} must be (D,) = ({d},), got {v.shape}")


def _discretised_delta(delta, delta_bias, delta_softplus):
    delta = delta.astype(jnp.float32)
    if delta_bias is not None:
        delta = delta + delta_bias.astype(jnp.float32)[:, None]
    if delta_softplus:
        delta = jax.nn.softplus(delta)
    return delta


def _finish(y, u, D, z, dtype):
    """y: (B, D, L) float32 -> skip term, gate and cast, exactly as the reference."""
    u = u.astype(jnp.float32)
    out = y if D is None else y + u * D.astype(jnp.float32)[:, None]
    if z is not None:
        out = out * jax.nn.silu(z.astype(jnp.float32))
    return out.astype(dtype)


def groups_of(M: jax.Array) -> jax.Array:
    """B or C as float32 ``(B, G, N, L)``: an ungrouped ``(B, N, L)`` is one group."""
    M = M.astype(jnp.float32)
    return M[:, None] if M.ndim == 3 else M


def with_core(core: Core, name: str):
    """The full op around a scan ``core``: checks, discretisation, skip, gate and casts.

    The returned function has the signature of ``selective_scan_reference``. ``core`` sees
    float32 ``u, delta' (B, D, L)``, ``A (D, N)`` and grouped ``B, C (B, G, N, L)`` and
    returns ``y (B, D, L)`` float32 without the skip term.
    """

    def impl(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False):
        check_shapes(u, delta, A, B, C, D, z, delta_bias)
        dt = _discretised_delta(delta, delta_bias, delta_softplus)  # (B, D, L)
        y = core(
            u.astype(jnp.float32), dt, A.astype(jnp.float32), groups_of(B), groups_of(C)
        )  # (B, D, L)
        return _finish(y, u, D, z, u.dtype)

    impl.__name__ = impl.__qualname__ = name
    return impl


def selective_scan_reference(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False
):
    """Literal mirror of mamba's ``selective_scan_ref`` with ``lax.scan`` over L.

    u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
    Returns (B, D, L) in u's dtype. It materialises the (B, D, L, N) ``deltaA`` and
    ``deltaB_u`` arrays like the reference does, so it is the oracle, not the fast path.
    """
    check_shapes(u, delta, A, B, C, D, z, delta_bias)
    dtype_in = u.dtype
    dim = u.shape[1]
    delta = _discretised_delta(delta, delta_bias, delta_softplus)  # (B, D, L)
    uf = u.astype(jnp.float32)
    Af = A.astype(jnp.float32)
    Bf = _expand_groups(B.astype(jnp.float32), dim)  # (B, D|1, N, L)
    Cf = _expand_groups(C.astype(jnp.float32), dim)  # (B, D|1, N, L)
    deltaA = jnp.exp(jnp.einsum("bdl,dn->bdln", delta, Af))  # (B, D, L, N)
    deltaB_u = (delta * uf)[..., None] * jnp.moveaxis(Bf, -1, -2)  # (B, D, L, N)

    def step(x, inputs):  # x: (B, D, N)
        dA, dBu, c = inputs  # (B, D, N), (B, D, N), (B, D|1, N)
        x = dA * x + dBu
        return x, jnp.sum(x * c, axis=-1)

    x0 = jnp.zeros((u.shape[0], dim, A.shape[1]), jnp.float32)
    xs = (jnp.moveaxis(deltaA, 2, 0), jnp.moveaxis(deltaB_u, 2, 0), jnp.moveaxis(Cf, -1, 0))
    _, ys = jax.lax.scan(step, x0, xs)  # ys: (L, B, D)
    y = jnp.moveaxis(ys, 0, -1)  # (B, D, L)
    return _finish(y, u, D, z, dtype_in)


def core_reference(u, delta, A, B, C):
    """The scan core of ``reference``: u, delta (B, D, L); A (D, N); B, C (B, G, N, L) -> y.

    Plain ``lax.scan`` over L on per-channel state (B, D, N); the twin every core is tested
    against in isolation.
    """
    y = selective_scan_reference(u, delta, A, B, C)
    return y.astype(jnp.float32)
