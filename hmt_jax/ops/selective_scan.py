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

``reference`` is the oracle every faster implementation is tested against. The other
implementations live in ``scan_associative`` (``associative``, ``chunked``), ``scan_fused``,
``scan_native`` (the C++ CPU kernel) and ``scan_pallas``, each next to an import of the
reference twin; docs/scan.md explains them and the ``auto`` table.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hmt_jax.ops.scan_associative import selective_scan_associative, selective_scan_chunked
from hmt_jax.ops.scan_common import check_shapes, selective_scan_reference
from hmt_jax.ops.scan_fused import selective_scan_fused
from hmt_jax.ops.scan_native import native_available, selective_scan_native
from hmt_jax.ops.scan_pallas import PallasConfig, selective_scan_pallas

__all__ = [
    "selective_scan",
    "selective_scan_reference",
    "cross_scan",
    "cross_merge",
    "IMPLS",
    "AUTO",
    "auto_impl",
    "runnable_impls",
    "PallasConfig",
]

# name -> function with the positional signature of selective_scan_reference.
IMPLS = {
    "reference": selective_scan_reference,
    "associative": selective_scan_associative,
    "chunked": selective_scan_chunked,
    "fused": selective_scan_fused,
    "native": selective_scan_native,
    "pallas": selective_scan_pallas,
}

# What "auto" runs, per jax.default_backend(). Measured with benchmarks/scan_bench.py (see
# docs/scan.md and docs/benchmarks.md): on CPU ``native`` (the fused scan as a C++ kernel)
# is the fastest forward and forward+backward at every SS2D stage shape, then ``fused``,
# which is what runs where the kernel cannot be built (no C++ compiler) and what goes into
# a ``jax.export`` artifact (``EXPORTABLE``). Nothing has been measured on a GPU yet
# (docs/roadmap.md), so the GPU and TPU entries are the XLA-native ``associative`` (it runs
# everywhere) until benchmarks/gpu_check.sh has measured ``pallas`` on a GPU.
AUTO = {"cpu": "native", "gpu": "associative", "tpu": "associative"}
# Stand-ins for impls that are not plain XLA, in portable exports (a custom call that
# jax.export refuses without an opt-in; hmt_jax.deploy.export keeps it only on request).
EXPORTABLE = {"native": "fused"}


def auto_impl(backend: str | None = None, *, exportable: bool = False) -> str:
    """The implementation name ``impl="auto"`` resolves to on ``backend`` (default: current).

    ``native`` only where its kernel builds here (else ``fused``); with ``exportable`` the
    choice is one that ``jax.export`` can serialise.
    """
    impl = AUTO.get(backend or jax.default_backend(), "fused")
    if impl == "native" and (exportable or not native_available()):
        impl = EXPORTABLE["native"]
    return impl


def runnable_impls() -> list[str]:
    """The ``IMPLS`` names that can run here: all but ``native`` where its kernel cannot."""
    return [name for name in IMPLS if name != "native" or native_available()]


def selective_scan(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False, *, impl="auto"
):
    """The selective scan, dispatched to one of ``IMPLS`` (``"auto"``: see ``AUTO``).

    u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
    Returns (B, D, L) in u's dtype; differentiable in every array argument.
    """
    if impl == "auto":
        impl = auto_impl()
    try:
        fn = IMPLS[impl]
    except KeyError:
        raise ValueError(
            f"unknown selective_scan impl {impl!r}; choose from {sorted(IMPLS)} or 'auto'"
        ) from None
    check_shapes(u, delta, A, B, C, D, z, delta_bias)
    return fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus)


def cross_scan(x: jax.Array) -> jax.Array:
    """(B, D, H, W) -> (B, 4, D, H*W): VM-UNet's four directional sequences.

    k=0 row-major (l = h*W + w); k=1 column-major (l = w*H + h); k=2, k=3 those reversed.
    """
    if x.ndim != 4:
        raise ValueError(f"x must be (B, D, H, W), got shape {x.shape}")
    b, d, h, w = x.shape
    rows = x.reshape(b, d, h * w)
    cols = jnp.swapaxes(x, 2, 3).reshape(b, d, h * w)
    hw = jnp.stack([rows, cols], axis=1)  # (B, 2, D, L)
    return jnp.concatenate([hw, jnp.flip(hw, axis=-1)], axis=1)


def cross_scan_own(p: jax.Array) -> jax.Array:
    """(B, 4, D, H, W) -> (B, 4, D, H*W): direction k of ``cross_scan`` applied to ``p[:, k]``
    alone, i.e. ``cross_scan(p[:, k])[:, k]`` for each k.

    For per-direction maps computed on the image grid (SS2D's x_proj: four projections of
    one map), so that each is put in its own direction's order once, instead of projecting
    the four directional copies of the unprojected map."""
    if p.ndim != 5 or p.shape[1] != 4:
        raise ValueError(f"p must be (B, 4, D, H, W), got shape {p.shape}")
    b, _, d, h, w = p.shape
    rows = p[:, 0::2].reshape(b, 2, d, h * w)  # k = 0, 2: row-major
    cols = jnp.swapaxes(p[:, 1::2], -1, -2).reshape(b, 2, d, h * w)  # k = 1, 3: column-major
    return jnp.stack(
        [rows[:, 0], cols[:, 0], jnp.flip(rows[:, 1], -1), jnp.flip(cols[:, 1], -1)], 1
    )


def cross_merge(y: jax.Array, height: int, width: int) -> jax.Array:
    """(B, 4, D, H*W) -> (B, D, H, W): undo each direction of ``cross_scan`` and sum them."""
    b, k, d, l = y.shape
    if k != 4 or l != height * width:
        raise ValueError(f"y must be (B, 4, D, {height}*{width}), got {y.shape}")
    fwd = y[:, :2] + jnp.flip(y[:, 2:], axis=-1)  # (B, 2, D, L) in row- and column-major
    rows = fwd[:, 0].reshape(b, d, height, width)
    cols = jnp.swapaxes(fwd[:, 1].reshape(b, d, width, height), 2, 3)
    return rows + cols
