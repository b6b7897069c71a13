"""The Pallas kernels: interpreted on CPU against the reference, and lowered to Triton IR.

``interpret=True`` runs the kernels through Pallas's HLO interpreter (the grid becomes a
loop, ref reads and writes become slices), which checks the kernels' arithmetic, indexing,
padding and the custom VJP without a GPU; it is slow, hence the tiny shapes and block
sizes (several L blocks and channel blocks per case all the same). The export test checks
that both kernels lower through Pallas's Triton backend for the ``cuda`` platform; Triton's
own compilation and the run on a GPU are left to benchmarks/gpu_check.sh, which sets
HMT_PALLAS_INTERPRET=0 to run these same tests compiled.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_selective_scan import NAMES, TOL_BF16, TOL_F32, make_inputs, value_and_grads

from hmt_jax.ops import IMPLS
from hmt_jax.ops.scan_pallas import PallasConfig, _segments, make_pallas
from hmt_jax.testing import fixture_paths
from hmt_jax.tools.parity import load_fixture, scale_error

INTERPRET = os.environ.get("HMT_PALLAS_INTERPRET", "1") != "0"
# small blocks so that tiny inputs still span several L blocks and channel blocks
SMALL = PallasConfig(block_d=4, block_d_bwd=2, block_l=4, interpret=INTERPRET)


@pytest.mark.parametrize("path", fixture_paths("selective_scan"), ids=lambda p: p.stem)
def test_fixture_interpret(path):
    fx = load_fixture(path)
    a = {k: jnp.asarray(fx[f"input/{k}"]) if f"input/{k}" in fx else None for k in NAMES}
    out, grads = value_and_grads(make_pallas(SMALL), a, True, jnp.asarray(fx["cotangent"]))
    assert scale_error(out, fx["output/out"]) <= TOL_F32
    for k, g in grads.items():
        assert scale_error(g, fx[f"grad/{k}"]) <= TOL_F32, k


# (b, d, n, l, groups, with_d, with_z, with_bias, softplus, dtype): L = 1; prime L = 7 with
# N = 3 (padded to 4) and ungrouped B/C; bf16 with an L that is not a multiple of block_l.
CASES = [
    pytest.param((1, 4, 2, 1, 1, False, False, False, False, jnp.float32), id="L1"),
    pytest.param((2, 8, 3, 7, 0, True, True, True, True, jnp.float32), id="L7-N3-ungrouped-b2"),
    pytest.param((1, 8, 4, 6, 4, True, True, False, True, jnp.bfloat16), id="bf16-L6-G4"),
]


@pytest.mark.parametrize("case", CASES)
def test_against_reference_interpret(case):
    b, d, n, l, groups, with_d, with_z, with_bias, softplus, dtype = case
    a = make_inputs(
        0, b, d, n, l, groups, with_d=with_d, with_z=with_z, with_bias=with_bias, dtype=dtype
    )
    cot = jnp.asarray(np.random.default_rng(1).standard_normal((b, d, l)), jnp.float32)
    want, want_g = value_and_grads(IMPLS["reference"], a, softplus, cot)
    got, got_g = value_and_grads(make_pallas(SMALL), a, softplus, cot)
    tol = TOL_F32 if dtype == jnp.float32 else TOL_BF16
    assert got.dtype == dtype
    assert scale_error(np.asarray(got, np.float32), np.asarray(want, np.float32)) <= tol
    for k in want_g:
        err = scale_error(np.asarray(got_g[k], np.float32), np.asarray(want_g[k], np.float32))
        assert err <= tol, k


@pytest.mark.parametrize("segments", [1, 3, 6])
def test_segments_against_reference(segments):
    """L split over segments (first pass from zero, carries combined, second pass): the
    result and gradients must not depend on the split. L = 22 -> 6 blocks of 4."""
    cfg = dataclasses.replace(SMALL, segments=segments)
    a = make_inputs(2, 2, 8, 4, 22, 2, with_d=True, with_z=True, with_bias=True)
    cot = jnp.asarray(np.random.default_rng(3).standard_normal((2, 8, 22)), jnp.float32)
    want, want_g = value_and_grads(IMPLS["reference"], a, True, cot)
    got, got_g = value_and_grads(make_pallas(cfg), a, True, cot)
    assert scale_error(got, want) <= TOL_F32
    for k in want_g:
        assert scale_error(got_g[k], want_g[k]) <= TOL_F32, k


def test_auto_segments():
    cfg = PallasConfig()
    # 1 x 768 channels / 32 per program = 24 programs at 56x56: split L into 28 segments
    # (a divisor of the 196 blocks) to approach 512 programs
    assert _segments(cfg, 196, 24) == 28
    assert _segments(cfg, 196, 1024) == 1  # enough programs already
    assert _segments(cfg, 3, 1) == 1  # too short to split (>= 4 blocks per segment)
    assert _segments(dataclasses.replace(cfg, segments=7), 196, 24) == 7


def test_config_validation():
    with pytest.raises(ValueError, match="block_l must be a power of two"):
        PallasConfig(block_l=12)
    assert PallasConfig().interpret is None  # interpret decided by the backend at call time


def test_lowers_to_triton_for_cuda():
    """Forward and backward kernels lower through Pallas's Triton backend (no GPU needed)."""
    from jax import export

    fn = make_pallas(PallasConfig(interpret=False))  # the default, GPU block sizes
    # 16 L blocks and only 2 channel programs: L is split into 4 segments, so all four
    # kernels (segment end states, forward, segment adjoint carries, backward) appear
    b, d, n, l, g = 1, 64, 16, 256, 4
    S = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    args = (S(b, d, l), S(b, d, l), S(d, n), S(b, g, n, l), S(b, g, n, l), S(d))

    def loss(*x):
        return jnp.sum(fn(*x, None, None, True))

    check = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    for f, kernels in ((lambda *x: fn(*x, None, None, True), 2), (jax.grad(loss, range(6)), 4)):
        exp = export.export(jax.jit(f), platforms=["cuda"], disabled_checks=check)(*args)
        text = exp.mlir_module()
        assert text.count("__gpu$xla.gpu.triton") == kernels
        assert "selective_scan_fwd_end" in text and "selective_scan_fwd" in text
