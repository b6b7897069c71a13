"""Parity checker for the ``selective_scan`` fixtures (mamba's ``selective_scan_ref``).

Every implementation in ``hmt_jax.ops.IMPLS`` runs on the fixture's inputs; its output and
the gradient of ``sum(out * cotangent)`` with respect to every input the fixture recorded
are compared with the reference's, as ``"<impl>/out"`` and ``"<impl>/grad/<input>"``.
``pallas`` runs in the Pallas interpreter where there is no GPU.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from hmt_jax.tools.parity import Comparison, Fixture, close

# float32 scan: every implementation sums the same terms in a different order, ~1e-7 of
# scale in practice; 1e-5 is the project's float32 parity bound.
TOL = 1e-5
INPUTS = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")


def _scan_inputs(fx: Fixture) -> tuple[dict[str, jnp.ndarray], bool]:
    arrays = {k: jnp.asarray(fx[f"input/{k}"]) for k in INPUTS if f"input/{k}" in fx}
    for k in ("u", "delta", "A", "B", "C"):
        if k not in arrays:
            fx[f"input/{k}"]  # raises FixtureError naming the file and the missing entry
    softplus = bool(
        fx.config.get("delta_softplus", "delta_softplus=True" in fx.meta.get("layout", ""))
    )
    return arrays, softplus


def run_impl(impl: str, arrays: dict, softplus: bool, cotangent):
    """(out, grads) of one implementation; grads of sum(out * cotangent) per input."""
    from hmt_jax.ops import selective_scan

    def f(a):
        return selective_scan(
            a["u"], a["delta"], a["A"], a["B"], a["C"], a.get("D"), a.get("z"),
            a.get("delta_bias"), softplus, impl=impl,
        )  # fmt: skip

    @jax.jit  # one compile for forward and backward instead of op-by-op dispatch
    def run(a, cot):
        out, vjp = jax.vjp(f, a)
        return out, vjp(cot.astype(out.dtype))[0]

    out, grads = run(arrays, jnp.asarray(cotangent))
    return np.asarray(out), {k: np.asarray(v) for k, v in grads.items()}


def check_selective_scan(fx: Fixture) -> list[Comparison]:
    from hmt_jax.ops import IMPLS, runnable_impls

    arrays, softplus = _scan_inputs(fx)
    want_out = fx["output/out"]
    cot = fx["cotangent"]
    want_grads = {k: fx[f"grad/{k}"] for k in arrays}
    comps: list[Comparison] = []
    runnable = runnable_impls()
    for impl in IMPLS:
        if impl not in runnable:
            print(
                f"selective_scan: {impl!r} not checked: it cannot run here "
                "(for 'native': hmt_jax.ops.scan_native.build_kernel() says why)",
                file=sys.stderr,
            )
            continue
        out, grads = run_impl(impl, arrays, softplus, cot)
        comps.append(close(f"{impl}/out", out, want_out, TOL))
        comps.extend(close(f"{impl}/grad/{k}", grads[k], want_grads[k], TOL) for k in arrays)
    return comps
