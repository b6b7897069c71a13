"""Selective scan: every implementation against the mamba fixtures and against ``reference``.

The Pallas kernel is tested separately (tests/ops/test_selective_scan_pallas.py) because its
interpreter is slow; here the XLA implementations and the C++ ``native`` kernel get the full
sweep (``native`` is left out, with the reason, only where no C++ compiler is installed:
test_native_kernel_builds fails if one is and the build does not work).
"""

from __future__ import annotations

import functools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmt_jax.ops import IMPLS, auto_impl, runnable_impls, selective_scan
from hmt_jax.ops.scan_associative import make_chunked
from hmt_jax.ops.scan_fused import make_fused
from hmt_jax.ops.scan_native import (
    KernelBuildError,
    build_kernel,
    native_available,
    selective_scan_native,
)
from hmt_jax.testing import HAVE_CXX, fixture_paths, needs_cxx, two_cpu_devices_env
from hmt_jax.tools.checks_ops import run_impl
from hmt_jax.tools.parity import load_fixture, scale_error

# native is a CPU kernel: on a GPU backend (benchmarks/gpu_check.sh) it is not swept
SWEPT = ["reference", "associative", "chunked", "fused"] + (["native"] if HAVE_CXX else [])
NAMES = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
# float32: every impl sums the same terms in another order; observed <= 5e-7 of scale, and
# the project's float32 parity bound is 1e-5.
TOL_F32 = 1e-5
# bfloat16 inputs: both sides compute in float32 from the same bf16 inputs and round the
# result to bf16 once, so they differ by at most one bf16 ulp (2^-8 = 3.9e-3 of the value)
# where the float32 results straddle a rounding boundary; 1e-2 of scale allows that.
TOL_BF16 = 1e-2


def make_inputs(seed, b, d, n, l, groups, *, with_d, with_z, with_bias, dtype=jnp.float32):
    """Random scan inputs; groups=0 gives ungrouped (B, N, L) B/C."""
    r = np.random.default_rng(seed)
    bc = (b, n, l) if groups == 0 else (b, groups, n, l)
    out = {
        "u": r.standard_normal((b, d, l)),
        "delta": r.standard_normal((b, d, l)) * 0.5,
        # negative, spread like S4D-real: strong and weak decays
        "A": -np.exp(r.uniform(-1, 1.5, (d, n))),
        "B": r.standard_normal(bc),
        "C": r.standard_normal(bc),
        "D": r.standard_normal(d) if with_d else None,
        "z": r.standard_normal((b, d, l)) if with_z else None,
        "delta_bias": r.uniform(-2, 0, d) if with_bias else None,
    }
    return {k: None if v is None else jnp.asarray(v, dtype) for k, v in out.items()}


def value_and_grads(fn, a, softplus, cot):
    """out and the gradients of sum(out * cot) for every input that is not None (jitted:
    one compile instead of eager op-by-op dispatch)."""
    present = {k: v for k, v in a.items() if v is not None}

    @jax.jit
    def run(p, cot):
        def f(p):
            full = {**{k: None for k in NAMES}, **p}
            return fn(*(full[k] for k in NAMES), softplus)

        out, vjp = jax.vjp(f, p)
        return out, vjp(cot.astype(out.dtype))[0]

    return run(present, cot)


# (b, d, n, l, groups, with_d, with_z, with_bias, softplus), chunk used by chunked/fused
SWEEP = [
    pytest.param((1, 4, 3, 1, 0, False, False, False, False), 4, id="L1-ungrouped-plain"),
    pytest.param((2, 8, 4, 13, 4, True, True, True, True), 4, id="L13prime-G4-all-b2"),
    pytest.param((1, 6, 5, 20, 1, True, False, False, True), 8, id="L20-chunk8-G1-D"),
    pytest.param((3, 4, 2, 7, 2, False, True, True, False), 3, id="L7-chunk3-G2-z-bias-b3"),
    # N = 16 and 20 channels a group: native's register path, a full and a partial block
    pytest.param((2, 40, 16, 70, 2, True, True, True, True), 32, id="L70-N16-Dg20-all"),
]


def _impl_fn(name, chunk):
    if name == "chunked":
        return make_chunked(chunk)
    if name == "fused":
        return make_fused(chunk)
    if name == "native":
        return functools.partial(selective_scan_native, chunk=chunk)
    return IMPLS[name]


# bf16 on the case with every option on (and in test_bf16_is_close_to_float32_truth), to
# keep the suite short
DTYPED = [pytest.param(*p.values, jnp.float32, id=f"f32-{p.id}") for p in SWEEP] + [
    pytest.param(*SWEEP[1].values, jnp.bfloat16, id=f"bf16-{SWEEP[1].id}")
]


@pytest.mark.parametrize("case,chunk,dtype", DTYPED)
def test_sweep_against_reference(case, chunk, dtype):
    b, d, n, l, groups, with_d, with_z, with_bias, softplus = case
    a = make_inputs(
        0, b, d, n, l, groups, with_d=with_d, with_z=with_z, with_bias=with_bias, dtype=dtype
    )
    cot = jnp.asarray(np.random.default_rng(1).standard_normal((b, d, l)), jnp.float32)
    want, want_g = value_and_grads(IMPLS["reference"], a, softplus, cot)
    tol = TOL_F32 if dtype == jnp.float32 else TOL_BF16
    assert want.dtype == dtype and want.shape == (b, d, l)
    for name in SWEPT[1:]:
        got, got_g = value_and_grads(_impl_fn(name, chunk), a, softplus, cot)
        assert got.dtype == dtype, name
        err = scale_error(np.asarray(got, np.float32), np.asarray(want, np.float32))
        assert err <= tol, f"{name} out {err:.2e}"
        assert set(got_g) == set(want_g)
        for k in want_g:
            assert got_g[k].dtype == a[k].dtype, (name, k)
            err = scale_error(np.asarray(got_g[k], np.float32), np.asarray(want_g[k], np.float32))
            assert err <= tol, f"{name} grad/{k} {err:.2e}"


@pytest.mark.parametrize("path", fixture_paths("selective_scan"), ids=lambda p: p.stem)
@pytest.mark.parametrize("impl", SWEPT)
def test_fixture(path, impl):
    fx = load_fixture(path)
    arrays = {k: jnp.asarray(fx[f"input/{k}"]) for k in NAMES if f"input/{k}" in fx}
    out, grads = run_impl(impl, arrays, True, fx["cotangent"])
    assert scale_error(out, fx["output/out"]) <= TOL_F32
    assert set(grads) == set(arrays)
    for k in arrays:
        assert scale_error(grads[k], fx[f"grad/{k}"]) <= TOL_F32, k


def test_bf16_is_close_to_float32_truth():
    """bf16 inputs are computed in float32: the output is the f32 result rounded to bf16."""
    a = make_inputs(3, 2, 8, 4, 16, 4, with_d=True, with_z=True, with_bias=True)
    a16 = {k: None if v is None else v.astype(jnp.bfloat16) for k, v in a.items()}
    a32 = {k: None if v is None else v.astype(jnp.float32) for k, v in a16.items()}
    for impl in SWEPT[1:]:
        f = jax.jit(lambda *x, impl=impl: selective_scan(*x, True, impl=impl))
        y16 = f(*(a16[k] for k in NAMES))
        y32 = f(*(a32[k] for k in NAMES))
        # exactly one rounding of the float32 result: within half a bf16 ulp (2^-9)
        rel = np.abs(np.asarray(y16, np.float32) - np.asarray(y32)) / np.maximum(
            np.abs(np.asarray(y32)), 1e-30
        )
        assert float(rel.max()) <= 2.0**-8, impl


def test_long_sequence_default_chunks():
    """L = 300: the default chunk lengths, several chunks and a padded tail."""
    a = make_inputs(5, 1, 8, 4, 300, 2, with_d=True, with_z=False, with_bias=True)
    cot = jnp.asarray(np.random.default_rng(2).standard_normal((1, 8, 300)), jnp.float32)
    want, want_g = value_and_grads(IMPLS["reference"], a, True, cot)
    for name in ["chunked", "fused"] + SWEPT[4:]:
        got, got_g = value_and_grads(IMPLS[name], a, True, cot)
        assert scale_error(got, want) <= TOL_F32, name
        for k in want_g:
            assert scale_error(got_g[k], want_g[k]) <= TOL_F32, (name, k)


@pytest.mark.parametrize("z", [True, False], ids=["z", "no-z"])
def test_fused_backward_tiles(monkeypatch, z):
    """The fused backward split into tiles of (batch, group) problems (as it does for big
    states) gives the same gradients; tiny tiles forced here: 8 problems, 3 per tile."""
    import hmt_jax.ops.scan_fused as sf

    monkeypatch.setattr(sf, "BWD_TILE_FLOATS", 3 * 4 * 2)  # 3 problems of N * Dg = 8
    a = make_inputs(4, 2, 8, 4, 11, 4, with_d=True, with_z=z, with_bias=True)
    cot = jnp.asarray(np.random.default_rng(2).standard_normal((2, 8, 11)), jnp.float32)
    want, want_g = value_and_grads(IMPLS["reference"], a, True, cot)
    got, got_g = value_and_grads(sf.make_fused(4), a, True, cot)
    assert scale_error(got, want) <= TOL_F32
    for k in want_g:
        assert scale_error(got_g[k], want_g[k]) <= TOL_F32, k


def test_jit_vmap_grad():
    """jit(vmap(value_and_grad)) over a leading axis of two problems matches the reference
    run on each problem alone (custom_vjp rules and scans under vmap)."""
    a = make_inputs(7, 2, 4, 3, 9, 2, with_d=True, with_z=True, with_bias=True)
    stack = {k: jnp.stack([v, 2 * v]) for k, v in a.items()}

    def loss(fn, *args):
        return jnp.sum(fn(*args, True) ** 2)

    want = []
    for scale in (1, 2):
        args = [scale * a[k] for k in NAMES]
        want.append(jax.value_and_grad(functools.partial(loss, IMPLS["reference"]), (0, 2))(*args))
    for impl in SWEPT[1:]:
        f = jax.jit(jax.vmap(jax.value_and_grad(functools.partial(loss, IMPLS[impl]), (0, 2))))
        vals, (du, dA) = f(*(stack[k] for k in NAMES))
        for i, (v, (wu, wA)) in enumerate(want):
            assert scale_error(vals[i], v) <= TOL_F32, impl
            assert scale_error(du[i], wu) <= TOL_F32, impl
            assert scale_error(dA[i], wA) <= TOL_F32, impl


def _max_intermediate(jaxpr) -> int:
    """Largest array (element count) any equation of a jaxpr or its sub-jaxprs produces."""
    best = 0
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            best = max(best, int(np.prod(getattr(v.aval, "shape", ()))))
        for p in eqn.params.values():
            for sub in p if isinstance(p, (list, tuple)) else (p,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    best = max(best, _max_intermediate(inner))
    return best


@pytest.mark.parametrize("impl", ["fused", "chunked"] + SWEPT[4:])
def test_never_materialises_full_state_sequence(impl):
    """Forward and backward of fused/chunked/native hold no (B, D, L, N)-sized array, the
    associative and reference implementations do (so the probe sees such arrays)."""
    b, d, n, l = 1, 16, 4, 256
    a = make_inputs(0, b, d, n, l, 2, with_d=True, with_z=True, with_bias=True)

    def fwd_bwd(fn):
        return lambda *x: jax.grad(lambda *y: jnp.sum(fn(*y, True)), argnums=range(8))(*x)

    full = b * d * n * l
    args = [a[k] for k in NAMES]
    size = _max_intermediate(jax.make_jaxpr(fwd_bwd(_impl_fn(impl, 32)))(*args).jaxpr)
    # the largest arrays left are the inputs (B, D, L) = full / N, and chunk states
    assert size <= full // n, f"{impl} holds an array of {size} elements (full {full})"
    size_ref = _max_intermediate(jax.make_jaxpr(fwd_bwd(IMPLS["associative"]))(*args).jaxpr)
    assert size_ref >= full


def test_dispatch_errors_and_auto():
    a = make_inputs(0, 1, 4, 2, 5, 0, with_d=False, with_z=False, with_bias=False)
    args = [a[k] for k in ("u", "delta", "A", "B", "C")]
    with pytest.raises(ValueError, match="unknown selective_scan impl 'nope'"):
        selective_scan(*args, impl="nope")
    with pytest.raises(ValueError, match="delta must be"):
        selective_scan(args[0], args[1][..., :4], *args[2:])
    with pytest.raises(ValueError, match="B must be"):
        selective_scan(*args[:3], args[3][:, :1], args[4])
    with pytest.raises(ValueError, match="G dividing D=4"):
        bad = jnp.zeros((1, 3, 2, 5))  # 3 groups do not divide D = 4
        selective_scan(*args[:3], bad, bad)
    # on CPU auto is the C++ kernel wherever a compiler exists, judged by the compiler on the
    # PATH rather than by native_available() itself (the build without one:
    # test_auto_without_a_compiler_warns_and_runs_fused)
    assert auto_impl("cpu") == ("native" if HAVE_CXX else "fused")
    assert auto_impl("cpu", exportable=True) == "fused"
    assert auto_impl("gpu") == "associative"
    y_ref = selective_scan(*args, impl="reference")
    assert scale_error(selective_scan(*args), y_ref) <= TOL_F32  # auto runs here
    # runnable_impls: all but native where it cannot be built, and each one it lists runs
    # here and agrees with the reference
    runnable = runnable_impls()
    assert set(IMPLS) - set(runnable) == (set() if HAVE_CXX else {"native"})
    for impl in runnable:
        assert scale_error(selective_scan(*args, impl=impl), y_ref) <= TOL_F32, impl


@needs_cxx
def test_native_kernel_builds():
    """Where a compiler exists the kernel must build, load and be what auto picks on CPU."""
    try:
        build_kernel()
    except KernelBuildError as e:
        pytest.fail(str(e))
    assert native_available()


def test_native_build_error_names_the_compiler(tmp_path):
    with pytest.raises(KernelBuildError, match="no-such-compiler-xyz.*impl='fused'"):
        build_kernel(cxx="no-such-compiler-xyz", cache_dir=tmp_path)


@needs_cxx
def test_native_unwritable_cache_is_a_build_error(tmp_path):
    """A cache that cannot be written is a KernelBuildError (auto then falls back to fused),
    not an OSError escaping from the first trace."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(KernelBuildError, match="HMT_JAX_KERNEL_CACHE"):
        build_kernel(cache_dir=blocker / "kernels")


@needs_cxx
@pytest.mark.parametrize(
    "flags",
    [
        # x86 without AVX-512 (AMD before Zen 4): comparisons and clamps by 256-bit halves
        "-mno-avx512f",
        # no AVX at all, the generic vector operators any GCC/Clang target has (ARM's path)
        pytest.param(
            "-mno-avx512f -mno-avx",
            marks=pytest.mark.skipif(
                platform.machine() not in ("x86_64", "AMD64"), reason="x86 flags"
            ),
        ),
    ],
)
def test_native_portable_path(tmp_path, flags):
    """The kernel without AVX-512 (its portable vector code: other exp, loads and stores)
    against the reference, in a subprocess (the FFI targets are registered once a process)."""
    code = """
import jax, jax.numpy as jnp, numpy as np
from hmt_jax.ops.scan_native import selective_scan_native, build_kernel, FLAGS
from hmt_jax.ops.scan_common import selective_scan_reference
from hmt_jax.tools.parity import scale_error
assert '-mno-avx512f' in FLAGS, FLAGS
r = np.random.default_rng(0)
b, d, n, l = 2, 24, 16, 77
args = [r.standard_normal((b, d, l)), r.standard_normal((b, d, l)) * 0.5,
        -np.exp(r.uniform(-1, 1.5, (d, n))), r.standard_normal((b, 2, n, l)),
        r.standard_normal((b, 2, n, l)), r.standard_normal(d), r.standard_normal((b, d, l)),
        r.uniform(-2, 0, d)]
args = [jnp.asarray(a, jnp.float32) for a in args]
cot = jnp.asarray(r.standard_normal((b, d, l)), jnp.float32)
def vg(fn):
    f = lambda *a: jnp.sum(fn(*a, True) * cot)
    return jax.jit(jax.value_and_grad(f, argnums=tuple(range(8))))(*args)
(v0, g0), (v1, g1) = vg(selective_scan_reference), vg(selective_scan_native)
errs = [scale_error(v1, v0)] + [scale_error(a, b) for a, b in zip(g1, g0)]
print(max(errs))
assert max(errs) <= 1e-5, errs
"""
    env = {**os.environ, "HMT_JAX_KERNEL_FLAGS": flags,
           "HMT_JAX_KERNEL_CACHE": str(tmp_path), "JAX_PLATFORMS": "cpu"}  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]


@needs_cxx
@pytest.mark.parametrize("parts", [2, 3])
def test_native_backward_split_over_blocks(monkeypatch, parts):
    """The backward with each problem's channel blocks split over several work items (what
    a host with more cores than problems runs) gives the reference gradients."""
    import hmt_jax.ops.scan_native as sn

    monkeypatch.setattr(sn, "backward_parts", lambda problems, blocks: min(parts, blocks))
    a = make_inputs(6, 2, 80, 16, 40, 2, with_d=True, with_z=True, with_bias=True)  # 3 blocks
    cot = jnp.asarray(np.random.default_rng(3).standard_normal((2, 80, 40)), jnp.float32)
    want, want_g = value_and_grads(IMPLS["reference"], a, True, cot)
    got, got_g = value_and_grads(functools.partial(selective_scan_native, chunk=16), a, True, cot)
    assert scale_error(got, want) <= TOL_F32
    for k in want_g:
        assert scale_error(got_g[k], want_g[k]) <= TOL_F32, k


@needs_cxx
def test_native_ab_benchmark_runs(tmp_path):
    """benchmarks/native_ab.py (kernel-version A/B) on two copies of the package's kernel:
    same gradients exactly, a row per version, JSON written. Runs in a subprocess, since it
    registers its own FFI targets."""
    from hmt_jax.ops.scan_native import SOURCE

    copy = tmp_path / "copy.cc"
    copy.write_text(SOURCE.read_text())
    out = tmp_path / "ab.json"
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "native_ab.py"
    cmd = [sys.executable, str(script), str(SOURCE), str(copy), "--stage", "4", "--repeats", "2"]
    proc = subprocess.run(cmd + ["--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert [r["source"] for r in rows] == [str(SOURCE), str(copy)]
    assert all(r["max_rel_grad_diff"] == 0.0 for r in rows)
    assert all(r["fwd_ms"] > 0 and r["bwd_ms"] > 0 and r["ratio"] > 1 for r in rows)


TWO_DEVICE_NATIVE = r"""
import jax, jax.numpy as jnp, numpy as np
from hmt_jax import parallel
from hmt_jax.ops import selective_scan
assert jax.device_count() == 2, jax.devices()
r = np.random.default_rng(0)
b, d, l, n, g = 4, 40, 70, 16, 4
shapes = [(b, d, l), (b, d, l), (d, n), (b, g, n, l), (b, g, n, l), (d,), (b, d, l), (d,)]
args = [jnp.asarray(r.standard_normal(s) * 0.3, jnp.float32) for s in shapes]
args[2] = -jnp.exp(args[2])
batched = (0, 1, 3, 4, 6)  # u, delta, B, C, z
sh = parallel.batch_sharding(parallel.make_mesh())
sharded = [jax.device_put(a, sh) if i in batched else a for i, a in enumerate(args)]

def loss(*a):
    y = selective_scan(*a[:5], D=a[5], z=a[6], delta_bias=a[7], delta_softplus=True, impl="native")
    return jnp.sum(y * jnp.cos(y)), y

vg = jax.jit(jax.value_and_grad(loss, argnums=tuple(range(8)), has_aux=True))
(_, y1), g1 = vg(*args)
(_, y2), g2 = vg(*sharded)
# the kernel runs per batch shard: nothing gathered, the output stays batch-sharded
assert vg.lower(*sharded).compile().as_text().count("all-gather(") == 0
assert y2.sharding.spec == jax.sharding.PartitionSpec("data"), y2.sharding
np.testing.assert_array_equal(np.asarray(y1), np.asarray(y2))
# dA, dD, dbias (and dB, dC over channels) are sums across the shards: summation order only
for x, z in zip(g1, g2):
    scale = float(jnp.max(jnp.abs(x)))
    assert float(jnp.max(jnp.abs(x - z))) <= 1e-6 * scale, (float(jnp.max(jnp.abs(x - z))), scale)
# vmap still works where the wrapper is in place (it loops over the mapped axis)
f = lambda *a: jnp.sum(selective_scan(*a[:5], D=a[5], z=a[6], delta_bias=a[7], impl="native"))
axes = tuple(0 if i in batched else None for i in range(8))
stacked = [jnp.stack([a, 2 * a]) if i in batched else a for i, a in enumerate(args)]
got = jax.jit(jax.vmap(jax.grad(f), in_axes=axes))(*stacked)
want = jax.grad(f)(*[2 * a if i in batched else a for i, a in enumerate(args)])
np.testing.assert_allclose(np.asarray(got[1]), np.asarray(want), rtol=1e-5, atol=1e-6)
print("OK")
"""


@needs_cxx
def test_native_on_two_devices_runs_per_batch_shard():
    """On a batch-sharded mesh the C++ kernel runs per shard (custom_partitioning): no
    all-gather, the output keeps the batch sharding, values and gradients equal one device's.
    Two CPU devices in a subprocess (the device count is fixed when jax starts)."""
    proc = subprocess.run(
        [sys.executable, "-c", TWO_DEVICE_NATIVE],
        env=two_cpu_devices_env(),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-3000:]


def test_auto_without_a_compiler_warns_and_runs_fused(tmp_path):
    """Where the kernel cannot be built, auto still works (fused) and says why, once."""
    code = """
import warnings
warnings.simplefilter("always")
from hmt_jax.ops import auto_impl, runnable_impls
print(auto_impl(), auto_impl(), "native" in runnable_impls())
"""
    env = {**os.environ, "CXX": "no-such-compiler-xyz", "HMT_JAX_KERNEL_CACHE": str(tmp_path)}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["fused", "fused", "False"]
    assert proc.stderr.count("native CPU selective-scan kernel is unavailable") == 1
    assert "no-such-compiler-xyz" in proc.stderr
