"""``fused``: a sequential scan that discretises inside its step, with a hand-written VJP.

Forward: an outer ``lax.scan`` over chunks of ``chunk`` positions slices each chunk out of
the caller's ``(B, D, L)`` arrays, applies ``delta_bias`` / softplus to that slice, and runs
an inner per-position ``lax.scan`` on the float32 state ``x (B, G, N, Dg)``; each step
forms ``exp(delta[l] * A)`` and ``delta[l] * u[l] * B[l]`` for its own position only, so no
``(B, D, L, N)`` array ever exists. The chunk's output, with the skip term and the gate
applied, is written in place into the ``(B, D, L)`` result. The state entering every chunk
is kept: L / chunk states are all the residuals besides the inputs (and the pre-gate
output when there is a gate).

Backward (``custom_vjp`` over all eight inputs): a reverse scan over the chunks. Per chunk
it recomputes the chunk's states from the saved entry state (``chunk`` states live at a
time), then runs the adjoint recurrence ``h[l] = exp(delta[l+1] A) h[l+1] + C[l] dy[l]``
backwards through the chunk, forming every input gradient in the same step and writing
the chunk's ``du, ddelta, dz, dB, dC`` in place. Memory is O(B D N (L/chunk + chunk))
instead of autodiff's O(B D N L).

Why the chunk slicing instead of transposing whole arrays to time-major: every fresh
``(B, D, L)`` buffer costs page faults and a memory pass, which on the CPUs we measured is
comparable to the scan itself (docs/scan.md); here the only full-size buffers are the
result and the gradients. The state keeps ``Dg`` (channels within a group) minor, so every
step is vectorised over contiguous channels; the sums over N and over channels are
``einsum`` contractions, which XLA lowers to dots (a minor-axis reduction of length 16 was
several times slower). The backward runs in tiles of (batch, group) problems when the
state is large (``BWD_TILE_FLOATS``), so that a tile's working set stays in L2.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from hmt_jax.ops.scan_common import check_shapes, core_reference, selective_scan_reference

__all__ = [
    "selective_scan_fused",
    "selective_scan_reference",
    "core_reference",
    "make_fused",
    "DEFAULT_CHUNK",
]

DEFAULT_CHUNK = 32


@dataclasses.dataclass(frozen=True)
class _Static:
    softplus: bool
    has_z: bool
    chunk: int


def _slice(a, start, size):
    return jax.lax.dynamic_slice_in_dim(a, start, size, axis=-1)


def _put(buf, val, start):
    return jax.lax.dynamic_update_slice_in_dim(buf, val.astype(buf.dtype), start, axis=-1)


def _tm(a, g):
    """(B, D, T) -> time-major (T, B, G, Dg); (B, G, N, T) -> (T, B, G, N) when g is None."""
    if g is None:
        return jnp.moveaxis(a, -1, 0)
    b, d, t = a.shape
    return jnp.moveaxis(a.reshape(b, g, d // g, t), -1, 0)


def _from_tm(a):
    """(T, B, G, Dg) -> (B, D, T)."""
    a = jnp.moveaxis(a, 0, -1)
    return a.reshape(a.shape[0], -1, a.shape[-1])


def _step(At, x, dt, ut, bt):
    """One position. x (B, G, N, Dg); dt, ut (B, G, Dg); bt (B, G, N); At (G, N, Dg)."""
    a = jnp.exp(dt[:, :, None, :] * At)  # (B, G, N, Dg)
    return a * x + (dt * ut)[:, :, None, :] * bt[..., None], a


def _chunk_inputs(p, st, start, size):
    """float32 chunk slices: u, delta' (pre-activation too), z, B, C of positions
    [start, start + size)."""
    u = _slice(p["u"], start, size).astype(jnp.float32)  # (B, D, T)
    pre = _slice(p["delta"], start, size).astype(jnp.float32) + p["bias"][:, None]
    dt = jax.nn.softplus(pre) if st.softplus else pre
    z = _slice(p["z"], start, size).astype(jnp.float32) if st.has_z else None
    bc = _slice(p["B"], start, size).astype(jnp.float32)  # (B, G, N, T)
    cc = _slice(p["C"], start, size).astype(jnp.float32)
    return u, pre, dt, z, bc, cc


def _chunk_forward(p, st, At, x, start, size):
    """Runs ``size`` positions from state x; returns (x, pre-gate y (B, D, T), out)."""
    g = At.shape[0]
    u, _, dt, z, bc, cc = _chunk_inputs(p, st, start, size)

    def step(x, inp):
        ut, dtt, bt, ct = inp
        x, _ = _step(At, x, dtt, ut, bt)
        return x, jnp.einsum("bgnd,bgn->bgd", x, ct)  # y: (B, G, Dg)

    x, y = jax.lax.scan(step, x, (_tm(u, g), _tm(dt, g), _tm(bc, None), _tm(cc, None)))
    y = _from_tm(y) + u * p["D"][:, None]  # (B, D, T) pre-gate output
    out = y * jax.nn.silu(z) if st.has_z else y
    return x, y, out


def _split(length, chunk):
    """(number of full chunks, size of the tail chunk) covering ``length`` positions."""
    return length // chunk, length % chunk


def _forward(p, st, At, out_dtype):
    b, d, length = p["u"].shape
    g, n = At.shape[0], At.shape[1]
    nc, tail = _split(length, st.chunk)
    out = jnp.zeros((b, d, length), out_dtype)
    ypre = jnp.zeros((b, d, length), jnp.float32) if st.has_z else None

    def outer(carry, c):
        x, out, ypre = carry
        start = c * st.chunk
        x_new, y, o = _chunk_forward(p, st, At, x, start, st.chunk)
        out = _put(out, o, start)
        ypre = _put(ypre, y, start) if st.has_z else None
        return (x_new, out, ypre), x  # x: the state entering the chunk

    x0 = jnp.zeros((b, g, n, d // g), jnp.float32)
    (x, out, ypre), starts = jax.lax.scan(outer, (x0, out, ypre), jnp.arange(nc))
    if tail:
        x_tail = x
        _, y, o = _chunk_forward(p, st, At, x, nc * st.chunk, tail)
        out = _put(out, o, nc * st.chunk)
        ypre = _put(ypre, y, nc * st.chunk) if st.has_z else None
    else:
        x_tail = None
    return out, (starts, x_tail, ypre)


def _chunk_backward(p, st, At, carry, x0, start, size, dout, ypre):
    """Gradients of one chunk; carry = (g, dA, dD, dbias, buffers)."""
    g_adj, dA, dD, dbias, bufs = carry
    ng = At.shape[0]
    u, pre, dt, z, bc, cc = _chunk_inputs(p, st, start, size)
    do = _slice(dout, start, size).astype(jnp.float32)  # (B, D, T)
    if st.has_z:
        y = _slice(ypre, start, size)
        sz = jax.nn.sigmoid(z)
        dy = do * z * sz  # d out / d y = silu(z)
        dz = do * y * sz * (1 + z * (1 - sz))  # silu'(z) = s (1 + z (1 - s))
    else:
        dy = do
    dD = dD + jnp.sum(dy * u, axis=(0, 2))
    u_t, dt_t, b_t, c_t, dy_t = _tm(u, ng), _tm(dt, ng), _tm(bc, None), _tm(cc, None), _tm(dy, ng)

    def recompute(x, inp):
        ut, dtt, bt = inp
        x_new, _ = _step(At, x, dtt, ut, bt)
        return x_new, x_new

    _, xs = jax.lax.scan(recompute, x0, (u_t, dt_t, b_t))  # states after each step (T, B, G, N, Dg)

    ones = jnp.ones(c_t.shape[1:], jnp.float32)  # (B, G, N)

    def reverse(carry, inp):
        g_adj, dA = carry  # g = exp(delta[l+1] A) h[l+1]: (B, G, N, Dg)
        xt, dtt, ut, bt, ct, dyt = inp
        a = jnp.exp(dtt[:, :, None, :] * At)
        h = g_adj + ct[..., None] * dyt[:, :, None, :]  # dL/dx[l]
        # d/d(delta A) of this step, per state: h a x[l-1], with a x[l-1] = x[l] - delta u B,
        # so the recomputation stores only the states after each step (which dC needs too)
        s = h * (xt - (dtt * ut)[:, :, None, :] * bt[..., None])
        hb = jnp.einsum("bgnd,bgn->bgd", h, bt)  # (B, G, Dg)
        # sum over N of s A written with the (b, g)-batched form XLA lowers to a dot without
        # transposing the state (the "bgnd,gnd" form made it transpose s every step)
        sa = jnp.einsum("bgnd,bgn->bgd", s * At, ones)
        db = jnp.einsum("bgnd,bgd->bgn", h, dtt * ut)
        return (a * h, dA + s * dtt[:, :, None, :]), (jnp.stack([hb, sa]), db)

    (g_adj, dA), (hs, db) = jax.lax.scan(
        reverse, (g_adj, dA), (xs, dt_t, u_t, b_t, c_t, dy_t), reverse=True
    )
    # dC: one batched contraction per chunk over the recomputed states, not one per step
    dc = jnp.einsum("tbgnd,tbgd->tbgn", xs, dy_t)  # (T, B, G, N)
    hb, sa = hs[:, 0], hs[:, 1]  # (T, B, G, Dg)
    du = _from_tm(dt_t * hb) + dy * p["D"][:, None]  # (B, D, T)
    ddt = _from_tm(sa + u_t * hb)
    if st.softplus:
        ddt = ddt * jax.nn.sigmoid(pre)
    dbias = dbias + jnp.sum(ddt, axis=(0, 2))
    bufs = dict(bufs)
    bufs["u"] = _put(bufs["u"], du, start)
    bufs["delta"] = _put(bufs["delta"], ddt, start)
    bufs["B"] = _put(bufs["B"], jnp.moveaxis(db, 0, -1), start)
    bufs["C"] = _put(bufs["C"], jnp.moveaxis(dc, 0, -1), start)
    if st.has_z:
        bufs["z"] = _put(bufs["z"], dz, start)
    return g_adj, dA, dD, dbias, bufs


def _backward(p, st, At, res, dout):
    starts, x_tail, ypre = res
    length = p["u"].shape[-1]
    nc, tail = _split(length, st.chunk)
    names = ("u", "delta", "B", "C") + (("z",) if st.has_z else ())
    bufs = {k: jnp.zeros(p[k].shape, p[k].dtype) for k in names}
    zero = jnp.zeros(starts.shape[1:], jnp.float32)
    d = p["u"].shape[1]
    carry = (zero, zero, jnp.zeros((d,), jnp.float32), jnp.zeros((d,), jnp.float32), bufs)
    if tail:
        carry = _chunk_backward(p, st, At, carry, x_tail, nc * st.chunk, tail, dout, ypre)

    def outer(carry, inp):
        x0, c = inp
        return _chunk_backward(p, st, At, carry, x0, c * st.chunk, st.chunk, dout, ypre), None

    carry, _ = jax.lax.scan(outer, carry, (starts, jnp.arange(nc)), reverse=True)
    _, dA, dD, dbias, bufs = carry
    return bufs, jnp.sum(dA, axis=0), dD, dbias


def _params(u, delta, At, B, C, D, z, bias):
    return {"u": u, "delta": delta, "B": B, "C": C, "D": D, "z": z, "bias": bias}


@functools.partial(jax.custom_vjp, nondiff_argnums=(8,))
def _fused(u, delta, At, B, C, D, z, bias, st):
    return _forward(_params(u, delta, At, B, C, D, z, bias), st, At, u.dtype)[0]


def _fused_fwd(u, delta, At, B, C, D, z, bias, st):
    out, res = _forward(_params(u, delta, At, B, C, D, z, bias), st, At, u.dtype)
    return out, (u, delta, At, B, C, D, z, bias, res)


# Backward tiles: the (batch, group) pairs are independent problems; the backward handles
# as many at a time as keep one tile's state near this many floats (~100 KiB), because
# each step touches several state-sized temporaries and the recomputed chunk, which then
# stay in L2. The forward touches fewer and runs on the whole state (fewer, larger steps).
BWD_TILE_FLOATS = 1 << 15


def _fused_bwd(st, saved, dout):
    u, delta, At, B, C, D, z, bias, (starts, x_tail, ypre) = saved
    b, d, length = u.shape
    g, n, dg = At.shape
    probs = b * g
    tile = max(1, min(probs, BWD_TILE_FLOATS // (n * dg)))
    if tile >= probs:
        p = _params(u, delta, At, B, C, D, z, bias)
        bufs, dA, dD, dbias = _backward(p, st, At, (starts, x_tail, ypre), dout)
        dz = bufs["z"] if st.has_z else jnp.zeros_like(z)
        return bufs["u"], bufs["delta"], dA, bufs["B"], bufs["C"], dD, dz, dbias

    # one problem = one (batch, group) pair: (1, Dg, L) rows, (1, 1, N, L) B/C, its A
    rows = lambda a: a.reshape(probs, 1, dg, length)  # noqa: E731
    per = lambda a: jnp.broadcast_to(a.reshape(1, g, dg), (b, g, dg)).reshape(probs, dg)  # noqa: E731
    states = lambda a: a.reshape(a.shape[:-4] + (probs, 1, 1, n, dg))  # noqa: E731
    xs = {
        "u": rows(u), "delta": rows(delta), "dout": rows(dout),
        "B": B.reshape(probs, 1, 1, n, length), "C": C.reshape(probs, 1, 1, n, length),
        "At": jnp.broadcast_to(At[None], (b, g, n, dg)).reshape(probs, 1, n, dg),
        "D": per(D), "bias": per(bias),
        "starts": jnp.moveaxis(states(starts), 1, 0),
    }  # fmt: skip
    if x_tail is not None:
        xs["x_tail"] = states(x_tail)
    if st.has_z:
        xs["z"], xs["ypre"] = rows(z), rows(ypre)

    def one(q):
        pq = _params(q["u"], q["delta"], q["At"], q["B"], q["C"], q["D"], q.get("z"), q["bias"])
        res = (q["starts"], q.get("x_tail"), q.get("ypre"))
        return _backward(pq, st, q["At"], res, q["dout"])

    bufs, dA, dD, dbias = jax.lax.map(one, xs, batch_size=tile)  # stacked over problems
    primal = {"u": u, "delta": delta, "B": B, "C": C, "z": z}
    grads = {k: v.reshape(primal[k].shape) for k, v in bufs.items()}
    dz = grads["z"] if st.has_z else jnp.zeros_like(z)
    # A, D and delta_bias are shared by the batch: sum their per-problem gradients over it
    dA = dA.reshape(b, g, n, dg).sum(0)
    dD, dbias = (v.reshape(b, d).sum(0) for v in (dD, dbias))
    return grads["u"], grads["delta"], dA, grads["B"], grads["C"], dD, dz, dbias


_fused.defvjp(_fused_fwd, _fused_bwd)


def _selective_scan_fused(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False, *, chunk
):
    check_shapes(u, delta, A, B, C, D, z, delta_bias)
    b, d, length = u.shape
    n = A.shape[1]
    ungrouped = B.ndim == 3
    Bg = B[:, None] if ungrouped else B  # (B, G, N, L): a free reshape
    Cg = C[:, None] if C.ndim == 3 else C
    g = Bg.shape[1]
    At = jnp.swapaxes(A.astype(jnp.float32).reshape(g, d // g, n), 1, 2)  # (G, N, Dg)
    # absent options become neutral values (their cotangents are dropped by autodiff)
    Df = jnp.zeros((d,), jnp.float32) if D is None else D.astype(jnp.float32)
    bias = jnp.zeros((d,), jnp.float32) if delta_bias is None else delta_bias.astype(jnp.float32)
    zz = jnp.zeros((), u.dtype) if z is None else z
    st = _Static(bool(delta_softplus), z is not None, max(1, min(chunk, length)))
    return _fused(u, delta, At, Bg, Cg, Df, zz, bias, st)


def make_fused(chunk: int = DEFAULT_CHUNK):
    """``fused`` with another chunk length (same signature as the reference)."""

    def selective_scan_fused(
        u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False
    ):
        """Sequential scan with a recomputing ``custom_vjp``.

        u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D,
        delta_bias: (D,). Returns (B, D, L) in u's dtype; float32 state; never
        materialises (B, D, L, N).
        """
        return _selective_scan_fused(
            u, delta, A, B, C, D, z, delta_bias, delta_softplus, chunk=chunk
        )

    return selective_scan_fused


selective_scan_fused = make_fused()
