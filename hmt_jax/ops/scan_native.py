"""``native``: the ``fused`` algorithm as a C++ CPU kernel called through XLA's FFI.

Same recurrence, same chunk-checkpointed backward as ``scan_fused`` (a sequential scan that
discretises inside the step, never materialising ``(B, D, L, N)``; the backward recomputes
each chunk's states from the state saved at its start), written as a C++ loop
(``csrc/selective_scan_cpu.cc``) because on XLA:CPU every ``lax.scan`` step pays a loop
overhead as large as the step's arithmetic at SS2D sizes. The kernel keeps as many channels
per vector as the CPU's registers hold (16 with AVX-512, 8 with AVX2) and the state in
registers, computes ``exp`` with its own vector polynomial (about one float32 ulp of relative
error), and spreads the (batch, group, channel-block) problems over XLA's intra-op thread
pool. docs/scan.md has the design, docs/benchmarks.md the
figures.

The kernel is compiled on first use with the system C++ compiler (``$CXX``, default
``c++``; ``-O3 -march=native``) into ``$HMT_JAX_KERNEL_CACHE`` (default
``~/.cache/hmt_jax/kernels``), keyed by the source, compiler, flags, jax version and CPU, so
it is built once per machine. ``native_available()`` says whether that works here; ``auto``
uses ``native`` on CPU only then, and ``fused`` otherwise. CPU only. A default
``hmt_jax.deploy.export`` traces ``fused`` in its place (``jax.export`` gives a custom call no
compatibility promise); ``--scan-impl native`` keeps it in a CPU-only artifact that records
``KERNEL_ABI`` (docs/deploy.md).

Like mamba's CUDA kernel, the kernel applies ``delta_bias``, softplus, the skip term ``D u``
and the gate ``silu(z)`` itself, forward and backward: as separate XLA passes over the
``(B, D, L)`` arrays they cost as much as the scan (they are memory-bound).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmt_jax.ops.scan_common import check_shapes, core_reference, selective_scan_reference

__all__ = [
    "selective_scan_native",
    "selective_scan_reference",
    "core_reference",
    "native_available",
    "build_kernel",
    "KernelBuildError",
    "register_kernel",
    "CHUNK",
    "KERNEL_ABI",
]

SOURCE = Path(__file__).with_name("csrc") / "selective_scan_cpu.cc"
# Channels per block of the checkpoint layout (the kernel's CW, fixed by the interface; its
# vectors hold 16, 8 or 4 of them by target, a block's lanes in 16 / W parts).
LANES = 16
# Positions per checkpoint. The backward's tiles per group of 8 states are 2 x (chunk + 1) x 8
# vectors (66 KiB at 64, about L1), its checkpoints L/64 states; 16, 32, 128 and 256 were
# no faster (docs/scan.md).
CHUNK = 64
# $HMT_JAX_KERNEL_FLAGS adds flags (the tests build the portable path with -mno-avx512f).
FLAGS = ("-O3", "-std=c++17", "-march=native", "-shared", "-fPIC") + tuple(
    os.environ.get("HMT_JAX_KERNEL_FLAGS", "").split()
)
TARGETS = {
    "hmt_selective_scan_fwd": "HmtSelectiveScanForward",
    "hmt_selective_scan_bwd": "HmtSelectiveScanBackward",
}
# The targets' interface (operands, outputs, attributes). A .hmt export that holds the kernel
# records it, and loading one made for another interface is refused: bump it on any change.
KERNEL_ABI = 1


class KernelBuildError(RuntimeError):
    """The C++ kernel could not be compiled or loaded (the message says why and how)."""


def _cpu_id() -> str:
    """What -march=native depends on: the CPU model and its feature flags."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags", "Features"))]
    return "\n".join(sorted(set(lines)))


def _cache_dir() -> Path:
    env = os.environ.get("HMT_JAX_KERNEL_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "hmt_jax" / "kernels"


def build_kernel(cxx: str | None = None, cache_dir: Path | None = None) -> Path:
    """Compiles the kernel (or finds it in the cache) and returns the shared library's path.

    Raises KernelBuildError naming the compiler and its output when it fails.
    """
    cxx = cxx or os.environ.get("CXX", "c++")
    exe = shutil.which(cxx)
    if exe is None:
        raise KernelBuildError(
            f"the 'native' selective scan needs a C++17 compiler: {cxx!r} is not on PATH "
            "(set $CXX, or use impl='fused', which needs none)"
        )
    include = jax.ffi.include_dir()
    try:
        version = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout
    except OSError as e:
        raise KernelBuildError(f"cannot run the C++ compiler {exe}: {e}") from None
    try:
        source = SOURCE.read_text()
    except OSError as e:
        raise KernelBuildError(f"the kernel source is missing ({e}); reinstall hmt_jax") from None
    key = hashlib.sha256(
        "\0".join([source, version, " ".join(FLAGS), jax.__version__, _cpu_id()]).encode()
    ).hexdigest()[:16]
    cache = cache_dir or _cache_dir()
    lib = cache / f"selective_scan_cpu_{key}.so"
    if lib.exists():
        return lib
    # a one-time pause of several seconds inside the first jit trace: say what it is
    print(
        f"hmt_jax: compiling the native selective-scan kernel into {lib} (once per machine)",
        file=sys.stderr,
    )
    try:  # compile to a private name and rename: parallel test workers may build at once
        cache.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=lib.stem, suffix=".so.tmp", dir=cache)
        os.close(fd)
    except OSError as e:
        raise KernelBuildError(
            f"cannot write the kernel cache {cache} ({e}); set $HMT_JAX_KERNEL_CACHE to a "
            "writable folder"
        ) from None
    cmd = [exe, *FLAGS, f"-I{include}", str(SOURCE), "-o", tmp]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode:
        os.unlink(tmp)
        raise KernelBuildError(
            f"compiling {SOURCE} failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}\n"
            "use impl='fused' (same algorithm in XLA) where no working compiler is installed"
        )
    os.replace(tmp, lib)
    return lib


@functools.cache
def _register() -> None:
    """Builds, loads and registers the FFI targets once per process (raises on failure)."""
    path = build_kernel()
    try:
        lib = ctypes.cdll.LoadLibrary(str(path))
    except OSError as e:
        raise KernelBuildError(f"cannot load {path}: {e} (delete it to rebuild)") from None
    for name, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")


def register_kernel() -> None:
    """Builds (once per machine), loads and registers the kernel's FFI targets in this
    process; raises KernelBuildError where that cannot be done. Tracing ``native`` does it
    by itself; a deserialized ``jax.export`` that holds the kernel needs it first."""
    _register()


@functools.cache
def native_available() -> bool:
    """Whether ``native`` can run here: the default backend is CPU and the kernel builds and
    loads (False otherwise; never raises). A CPU where it does not build warns once, since
    ``auto`` then runs ``fused``, several times slower there."""
    if jax.default_backend() != "cpu":
        return False
    try:
        _register()
    except KernelBuildError as e:
        reason = str(e).strip().splitlines()[0][:300]
        warnings.warn(
            f"hmt_jax: the native CPU selective-scan kernel is unavailable, so impl='auto' "
            f"runs 'fused' (several times slower on CPU, docs/benchmarks.md): {reason}",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    return True


def _ckpt_shape(b, g, dg, n, length, chunk):
    nblk = -(-dg // LANES)
    return (b, g, nblk, -(-length // chunk), n, LANES)


def _attrs(st):
    chunk, softplus, has_z = st
    return {"chunk": np.int64(chunk), "softplus": softplus, "has_z": has_z}


def _f32(shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def _batch_split(call, arg_bdims, out_bdims):
    """``call`` (arrays -> tuple of arrays, independent along the batch dimension given per
    array, None for arrays without one) made shardable over the batch.

    XLA cannot look into a custom call, so by default the SPMD partitioner gathers every
    operand of one onto every device and runs the whole global batch there (three
    all-gathers for a batch-sharded scan on two CPU devices). custom_partitioning tells it
    that the kernel runs per batch shard: operands keep their batch sharding, every other
    dimension is replicated. On one device, ``call`` itself. (``jax.export`` lowers the
    wrapper to the plain custom call: tests/deploy/test_export_hmt.py checks it on two devices.)
    """
    if jax.device_count() == 1:
        return call
    from jax.experimental.custom_partitioning import custom_partitioning
    from jax.sharding import NamedSharding, PartitionSpec

    def shardings(mesh, shapes, bdims, axis):
        return tuple(
            NamedSharding(mesh, PartitionSpec(*[axis if i == bd else None for i in range(x.ndim)]))
            for x, bd in zip(shapes, bdims, strict=True)
        )

    def batch_axis(arg_shapes):  # how the caller sharded u's batch dimension, if at all
        spec = arg_shapes[0].sharding.spec
        return spec[0] if len(spec) else None

    def partition(mesh, arg_shapes, result_shape):
        axis = batch_axis(arg_shapes)
        outs = shardings(mesh, result_shape, out_bdims, axis)
        return mesh, call, outs, shardings(mesh, arg_shapes, arg_bdims, axis)

    def infer(mesh, arg_shapes, result_shape):
        return shardings(mesh, result_shape, out_bdims, batch_axis(arg_shapes))

    def rule(mesh, arg_shapes, result_shape):  # "b" is the batch factor; the rest stay apart
        def dims(side, shapes, bdims):
            return ", ".join(
                " ".join("b" if i == bd else f"{side}{k}_{i}" for i in range(len(x.shape)))
                for k, (x, bd) in enumerate(zip(shapes, bdims, strict=True))
            )

        return dims("i", arg_shapes, arg_bdims) + " -> " + dims("o", result_shape, out_bdims)

    split = custom_partitioning(call)
    split.def_partition(partition, infer_sharding_from_operands=infer, sharding_rule=rule)
    # custom_partitioning has no batching rule; vmap runs it once per element instead
    return jax.custom_batching.sequential_vmap(split)


def _forward(u, delta, A, B, C, D, z, bias, st):
    _register()

    def call(u, delta, A, B, C, D, bias, z):  # shapes are per shard when partitioned
        b, d, length = u.shape
        g, n = B.shape[1], A.shape[1]
        out = (_f32((b, d, length)), _f32(_ckpt_shape(b, g, d // g, n, length, st[0])))
        ffi = jax.ffi.ffi_call("hmt_selective_scan_fwd", out, vmap_method="sequential")
        return ffi(u, delta, A, B, C, D, bias, z, **_attrs(st))

    zb = 0 if st[2] else None  # z is a (1,) placeholder without a gate
    split = _batch_split(call, (0, 0, None, 0, 0, None, None, zb), (0, 0))
    return split(u, delta, A, B, C, D, bias, z)


@functools.partial(jax.custom_vjp, nondiff_argnums=(8,))
def _scan(u, delta, A, B, C, D, z, bias, st):
    return _forward(u, delta, A, B, C, D, z, bias, st)[0]


def _scan_fwd(u, delta, A, B, C, D, z, bias, st):
    out, ckpt = _forward(u, delta, A, B, C, D, z, bias, st)
    return out, (u, delta, A, B, C, D, z, bias, ckpt)


def _scan_bwd(st, res, dout):
    u, delta, A, B, C, D, z, bias, ckpt = res
    # fixed from the global shapes: the kernel reads it from dB's leading dimension
    parts = backward_parts(u.shape[0] * B.shape[1], ckpt.shape[2])

    def call(u, delta, A, B, C, D, bias, z, dout, ckpt):  # per shard when partitioned
        b, d, _ = u.shape
        # dA, dD, dbias come per batch element (no cross-thread sums in the kernel)
        out = (_f32(u.shape), _f32(u.shape), _f32((b,) + A.shape), _f32((parts,) + B.shape),
               _f32((parts,) + C.shape), _f32((b, d)), _f32((b, d)), _f32(z.shape))  # fmt: skip
        ffi = jax.ffi.ffi_call("hmt_selective_scan_bwd", out, vmap_method="sequential")
        return ffi(u, delta, A, B, C, D, bias, z, dout, ckpt, **_attrs(st))

    zb = 0 if st[2] else None
    split = _batch_split(call, (0, 0, None, 0, 0, None, None, zb, 0, 0), (0, 0, 0, 1, 1, 0, 0, zb))
    du, ddelta, dA, dB, dC, dD, dbias, dz = split(
        u, delta, A, B, C, D, bias, z, dout.astype(jnp.float32), ckpt
    )
    return du, ddelta, dA.sum(0), dB.sum(0), dC.sum(0), dD.sum(0), dz, dbias.sum(0)


def backward_parts(problems: int, blocks: int) -> int:
    """How many ranges of 16-channel blocks the backward splits each (batch, group) problem
    into: enough for one work item per core (a 16-core host at B=1 with 4 scan directions
    would otherwise run 4 threads), and 1 where the problems already cover the cores. Each
    part adds a (B, G, N, L) partial of dB and dC (summed here), and a split that is not
    needed costs more in page faults of those buffers than it gains (docs/scan.md)."""
    cores = os.cpu_count() or 1
    return max(1, min(blocks, -(-cores // problems)))


_scan.defvjp(_scan_fwd, _scan_bwd)


def selective_scan_native(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False, *, chunk=CHUNK
):
    """The fused selective scan as a C++ CPU kernel (XLA FFI); bias, softplus, skip and gate
    are computed inside it, forward and backward, like mamba's CUDA kernel.

    u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L); D, delta_bias: (D,).
    Returns (B, D, L) in u's dtype; float32 state; never materialises (B, D, L, N).
    Differentiable in every array argument (custom_vjp over the C++ backward). CPU only.
    """
    check_shapes(u, delta, A, B, C, D, z, delta_bias)
    if jax.default_backend() != "cpu":
        raise ValueError(
            "the 'native' selective scan is a CPU kernel; this backend is "
            f"{jax.default_backend()!r} (use impl='auto')"
        )
    f32 = lambda a: a.astype(jnp.float32)  # noqa: E731
    d = u.shape[1]
    Bg, Cg = (f32(M[:, None] if M.ndim == 3 else M) for M in (B, C))  # (B, G, N, L)
    # absent options become neutral values (their cotangents are dropped by autodiff)
    Df = jnp.zeros((d,), jnp.float32) if D is None else f32(D)
    bias = jnp.zeros((d,), jnp.float32) if delta_bias is None else f32(delta_bias)
    zz = jnp.zeros((1,), jnp.float32) if z is None else f32(z)
    st = (int(max(1, chunk)), bool(delta_softplus), z is not None)
    out = _scan(f32(u), f32(delta), f32(A), Bg, Cg, Df, zz, bias, st)
    return out.astype(u.dtype)
