"""The selective scan of Mamba (S6) and the SS2D cross-scan plumbing of VMamba / VM-UNet.

The recurrence, per batch b, channel d and state n, over positions l = 0..L-1::

    delta'  = softplus(delta + delta_bias)       (each optional)
    x[l]    = exp(delta'[l] * A[d, n]) * x[l-1] + delta'[l] * B[n, l] * u[l]
    y[l]    = sum_n C[n, l] * x[l, n]  +  D[d] * u[l]
    out[l]  = y[l] * silu(z[l])                  (optional gate)

Layouts follow mamba's ``selective_scan_ref``: ``u, delta, z: (B, D, L)``; ``A: (D, N)``;
``B, C: (B, N, L)`` or grouped ``(B, G, N, L)`` where group g serves channels
``g*D/G .. (g+1)*D/G - 1``; ``D, delta_bias: (D,)``. State is float32 whatever the input
dtype; the output is ``(B, D, L)`` in ``u``'s dtype.

``reference`` is the oracle every faster implementation is tested against.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["selective_scan", "selective_scan_reference", "cross_scan", "cross_merge", "IMPLS"]


def _expand_groups(M: jax.Array, dim: int) -> jax.Array:
    """(B, N, L) -> (B, 1, N, L) broadcastable; (B, G, N, L) -> (B, D, N, L) per channel."""
    if M.ndim == 3:
        return M[:, None]
    groups = M.shape[1]
    if dim % groups:
        raise ValueError(f"B/C have {groups} groups, which does not divide D={dim}")
    return jnp.repeat(M, dim // groups, axis=1)


def _check_shapes(u, delta, A, B, C, D, z, delta_bias):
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


def selective_scan_reference(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False
):
    """Literal mirror of mamba's ``selective_scan_ref`` with ``lax.scan`` over L.

    u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
    Returns (B, D, L) in u's dtype. It materialises the (B, D, L, N) ``deltaA`` and
    ``deltaB_u`` arrays like the reference does, so it is the oracle, not the fast path.
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias)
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


IMPLS = {"reference": selective_scan_reference}


def selective_scan(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False, *, impl="auto"
):
    """The selective scan, dispatched to one of ``IMPLS`` (``"auto"`` picks per backend).

    u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
    Returns (B, D, L) in u's dtype; differentiable in every array argument.
    """
    if impl == "auto":
        impl = "reference"
    try:
        fn = IMPLS[impl]
    except KeyError:
        raise ValueError(f"unknown selective_scan impl {impl!r}; choose from {sorted(IMPLS)}") from None
    return fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus)


def cross_scan(x: jax.Array) -> jax.Array:
    """(B, D, H, W) -> (B, 4, D, H*W): VM-UNet's four directional sequences.

    k=0 row-major (l = h*W + w); k=1 column-major (l = w*H + h); k=2, k=3 those reversed.
    """
    b, d, h, w = x.shape
    rows = x.reshape(b, d, h * w)
    cols = jnp.swapaxes(x, 2, 3).reshape(b, d, h * w)
    hw = jnp.stack([rows, cols], axis=1)  # (B, 2, D, L)
    return jnp.concatenate([hw, jnp.flip(hw, axis=-1)], axis=1)


def cross_merge(y: jax.Array, height: int, width: int) -> jax.Array:
    """(B, 4, D, H*W) -> (B, D, H, W): undo each direction of ``cross_scan`` and sum them."""
    b, k, d, l = y.shape
    if k != 4 or l != height * width:
        raise ValueError(f"y must be (B, 4, D, {height}*{width}), got {y.shape}")
    fwd = y[:, :2] + jnp.flip(y[:, 2:], axis=-1)  # (B, 2, D, L) in row- and column-major
    rows = fwd[:, 0].reshape(b, d, height, width)
    cols = jnp.swapaxes(fwd[:, 1].reshape(b, d, width, height), 2, 3)
    return rows + cols
