"""``associative`` and ``chunked``: the scan as a parallel prefix over (decay, input) pairs.

The recurrence ``x[l] = a[l] * x[l-1] + b[l]`` (``a = exp(delta A)``, ``b = delta u B``, all
diagonal in the state) composes associatively::

    (a1, b1) then (a2, b2)  =  (a1 * a2,  a2 * b1 + b2)

so ``jax.lax.associative_scan`` computes every state in O(log L) dependent levels. The
price: ``a`` and ``b`` are materialised for all positions, ``(L, B, G, N, Dg)`` floats each,
and every one of the ~2 log2(L) levels reads and writes such arrays, so on a CPU (where
the sequential scan already runs at the exp rate) it is memory-bound and several times
slower than ``fused``; it pays off only where parallel depth matters (accelerators).

For SS2D the four directions arrive as one ``(B, 4 E, L)`` problem with grouped
``(B, 4, N, L)`` B/C, so all four go through one scan: the group axis is just another
batch axis of the prefix.

``chunked`` runs an associative scan inside chunks of ``chunk`` positions and carries the
state sequentially across chunks; the chunk body is rematerialised (``jax.checkpoint``), so
backward saves only the L/chunk carried states: O(B D N L / chunk) memory instead of
O(B D N L), at the cost of recomputing each chunk once. Inside a chunk the prefix is the
Hillis-Steele doubling (log2(chunk) levels, each one fused elementwise pass over the chunk)
rather than ``lax.associative_scan``'s odd/even recursion, whose strided slices and
interleaves cost several passes per level; on CPU the doubling with chunk 8 is the faster
of the two, forward and backward (docs/scan.md). The default chunk is 8 on CPU and 64
elsewhere (fewer sequential steps where the parallel levels are cheap).

Layout: time-major ``(L, B, G, N, Dg)`` with channels minor (vectorised, and the prefix
slices whole contiguous slabs along the leading axis).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from hmt_jax.ops.scan_common import core_reference, selective_scan_reference, with_core

__all__ = [
    "selective_scan_associative",
    "selective_scan_chunked",
    "selective_scan_reference",
    "associative_core",
    "chunked_core",
    "core_reference",
]

DEFAULT_CHUNK = {"cpu": 8}  # backend -> chunk length; 64 for the others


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


def _combine(first, second):
    """(a1, b1) then (a2, b2): the composition of two diagonal affine maps."""
    a1, b1 = first
    a2, b2 = second
    return a1 * a2, a2 * b1 + b2


def _discretise(At, d_t, u_t, B_t):
    """a, b (T, B, G, N, Dg) from time-major d_t, u_t (T, B, G, Dg), B_t (T, B, G, N)."""
    a = jnp.exp(d_t[:, :, :, None, :] * At)
    b = (d_t * u_t)[:, :, :, None, :] * B_t[..., None]
    return a, b


def _split(u, delta, A, B):
    b, d, l = u.shape
    g, n = B.shape[1], A.shape[1]
    At = jnp.swapaxes(A.reshape(g, d // g, n), 1, 2)  # (G, N, Dg)
    return At, g


def associative_core(u, delta, A, B, C):
    """Scan core: u, delta (B, D, L) f32; A (D, N); B, C (B, G, N, L) -> y (B, D, L) f32.

    One ``associative_scan`` over L on (L, B, G, N, Dg) pairs; gradients by autodiff.
    """
    b, d, l = u.shape
    At, g = _split(u, delta, A, B)
    u_t, d_t, B_t, C_t = _time_major(u, delta, B, C, g)
    a, bx = _discretise(At, d_t, u_t, B_t)
    _, x = jax.lax.associative_scan(_combine, (a, bx), axis=0)  # x: (L, B, G, N, Dg)
    y = jnp.einsum("lbgnd,lbgn->lbgd", x, C_t)  # (L, B, G, Dg)
    return jnp.moveaxis(y, 0, -1).reshape(b, d, l)


def _doubling_prefix(a, b):
    """Inclusive prefix of (a, b) pairs along axis 0 by Hillis-Steele doubling: after the
    level with shift k every position holds the composition of its last 2k pairs."""
    k = 1
    while k < a.shape[0]:
        pad = [(k, 0)] + [(0, 0)] * (a.ndim - 1)
        a_prev = jnp.pad(a[:-k], pad, constant_values=1.0)  # identity before the start
        b_prev = jnp.pad(b[:-k], pad)
        a, b = _combine((a_prev, b_prev), (a, b))
        k *= 2
    return a, b


def chunked_core(u, delta, A, B, C, *, chunk: int | None = None):
    """Scan core: u, delta (B, D, L) f32; A (D, N); B, C (B, G, N, L) -> y (B, D, L) f32.

    Associative (doubling) prefix within chunks of ``chunk`` positions, sequential carry
    across them, the chunk body rematerialised in backward.
    """
    b, d, l = u.shape
    n = A.shape[1]
    At, g = _split(u, delta, A, B)
    if chunk is None:
        chunk = DEFAULT_CHUNK.get(jax.default_backend(), 64)
    chunk = min(chunk, max(l, 1))
    u_t, d_t, B_t, C_t = _time_major(u, delta, B, C, g)
    xs = _pad_chunks((u_t, d_t, B_t, C_t), l, chunk)  # padding: zero delta = identity steps

    @jax.checkpoint
    def body(x0, inp):  # x0: (B, G, N, Dg)
        uc, dc, bc, cc = inp
        a, bx = _discretise(At, dc, uc, bc)
        a_cum, x_loc = _doubling_prefix(a, bx)
        x = a_cum * x0 + x_loc  # (chunk, B, G, N, Dg): states given the carried-in one
        return x[-1], jnp.einsum("tbgnd,tbgn->tbgd", x, cc)

    x0 = jnp.zeros((b, g, n, d // g), jnp.float32)
    _, y = jax.lax.scan(body, x0, xs)  # (nc, chunk, B, G, Dg)
    y = y.reshape((-1,) + y.shape[2:])[:l]
    return jnp.moveaxis(y, 0, -1).reshape(b, d, l)


selective_scan_associative = with_core(associative_core, "selective_scan_associative")
selective_scan_associative.__doc__ = """``jax.lax.associative_scan`` over L.

u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
Returns (B, D, L) in u's dtype. Materialises (L, B, D, N) decay/input pairs.
"""


def make_chunked(chunk: int | None = None):
    """``chunked`` with another chunk length (same signature as the reference)."""
    return with_core(functools.partial(chunked_core, chunk=chunk), "selective_scan_chunked")


selective_scan_chunked = make_chunked()
selective_scan_chunked.__doc__ = """Associative scan in chunks, sequential carry, remat.

u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
Returns (B, D, L) in u's dtype; backward memory O(B D N L / chunk).
"""
