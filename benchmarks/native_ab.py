"""A/B timing of versions of the native scan kernel (hmt_jax/ops/csrc/selective_scan_cpu.cc).

Builds each given kernel source into its own library, registers its forward and backward
under their own FFI names, and times them in one process, alternating the versions call by
call, so that the slow drift of a shared machine's speed falls on all of them alike: run to
run, times on a shared machine move by far more than the differences an A/B looks for, and
within one alternating run they hold. It times the two kernel calls on their own, so the
backward's cost is seen apart from the forward's, and checks that every version's
gradients match the first's. Figures: docs/benchmarks.md.

Usage::

    git show HEAD~1:hmt_jax/ops/csrc/selective_scan_cpu.cc > before.cc
    python benchmarks/native_ab.py before.cc hmt_jax/ops/csrc/selective_scan_cpu.cc
    taskset -c 0 python benchmarks/native_ab.py A.cc B.cc --stage 2 --batch 8 --repeats 60

Inputs are scan_bench.py's SS2D case (K = 4 directions, N = 16, softplus, D skip, no z).
Per version: median and minimum ms of the forward (it also writes the checkpoints) and the
backward, and (forward + backward) / forward, the kernels' own backward-to-forward ratio.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmt_jax.ops import scan_native
from hmt_jax.tools.bench import load_script, time_interleaved
from hmt_jax.tools.machine import cpu_model

# the SS2D case of the scan benchmark: shapes per stage and its inputs
_scan_bench = load_script(Path(__file__).with_name("scan_bench.py"))
STAGES, K, N, make_inputs_np = (
    _scan_bench.STAGES,
    _scan_bench.K,
    _scan_bench.N,
    _scan_bench.make_inputs_np,
)


def load_version(source: Path, tag: str) -> None:
    """Builds ``source`` (cached by its text) and registers it as ``{tag}_fwd``/``_bwd``."""
    if not source.is_file():
        raise SystemExit(f"native_ab: no kernel source at {source}")
    saved = scan_native.SOURCE
    scan_native.SOURCE = source
    try:
        lib = ctypes.cdll.LoadLibrary(str(scan_native.build_kernel()))
    finally:
        scan_native.SOURCE = saved
    for kind, symbol in scan_native.TARGETS.items():
        name = f"{tag}_{kind.rsplit('_', 1)[1]}"
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("sources", type=Path, nargs="+", help="kernel .cc files (first: baseline)")
    p.add_argument("--stage", type=int, default=1, choices=sorted(STAGES))
    p.add_argument(
        "--d-inner", type=int, default=None,
        help="channels per direction instead of the paper preset's for --stage (small: a third)",
    )  # fmt: skip
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--chunk", type=int, default=scan_native.CHUNK)
    p.add_argument("--repeats", type=int, default=40, help="timed calls per version and kernel")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if jax.default_backend() != "cpu":
        raise SystemExit("native_ab: the native kernel is CPU only")

    side, d = STAGES[args.stage]
    d = args.d_inner or d
    length = side * side
    inputs, w = make_inputs_np(args.batch, d, length)
    u, delta, A, B, C, D, bias = (jnp.asarray(a) for a in inputs)
    w = jnp.asarray(w)
    z = jnp.zeros((1,), jnp.float32)
    f32 = lambda shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    b, kd = args.batch, K * d
    ckpt = f32(scan_native._ckpt_shape(b, K, d, N, length, args.chunk))
    grads = (f32(u.shape), f32(u.shape), f32((b,) + A.shape), f32((1,) + B.shape),
             f32((1,) + C.shape), f32((b, kd)), f32((b, kd)), f32(z.shape))  # fmt: skip
    attrs = {"chunk": np.int64(args.chunk), "softplus": True, "has_z": False}

    versions = []
    for i, src in enumerate(args.sources):
        tag = f"hmt_ab{i}"
        load_version(src, tag)
        fwd_call = jax.ffi.ffi_call(f"{tag}_fwd", (f32(u.shape), ckpt))
        bwd_call = jax.ffi.ffi_call(f"{tag}_bwd", grads)
        fwd = jax.jit(lambda *a, c=fwd_call: c(*a, **attrs))
        bwd = jax.jit(lambda *a, c=bwd_call: c(*a, **attrs))
        _, ck = fwd(u, delta, A, B, C, D, bias, z)
        # the last output (dz) is not written without a gate
        g = [np.asarray(x) for x in bwd(u, delta, A, B, C, D, bias, z, w, ck)[:-1]]
        versions.append({"source": str(src), "fwd": fwd, "bwd": bwd, "ckpt": ck, "grads": g})

    base = versions[0]["grads"]
    for v in versions:  # relative to each gradient's scale: summation orders may differ
        v["max_rel_grad_diff"] = max(
            float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-30))
            for x, y in zip(v.pop("grads"), base, strict=True)
        )

    # per round: each version's forward, then its backward
    calls = []
    for v in versions:
        calls.append(lambda v=v: v["fwd"](u, delta, A, B, C, D, bias, z))
        calls.append(lambda v=v: v["bwd"](u, delta, A, B, C, D, bias, z, w, v["ckpt"]))
    timed = time_interleaved(calls, repeats=args.repeats)
    pairs = list(zip(timed[0::2], timed[1::2], strict=True))  # (fwd, bwd) per version

    print(
        f"machine: {cpu_model()}, {jax.device_count()} device(s); stage {args.stage}, B={b}, "
        f"K*d={kd}, L={length}, N={N}, chunk {args.chunk}, {args.repeats} alternating calls"
    )
    print(
        "| version | fwd ms (median / min) | bwd ms (median / min) | (f+b)/f median "
        "| bwd vs first | max rel grad diff |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    rows = []
    for v, (tf, tb) in zip(versions, pairs, strict=True):
        mf, mb = tf.median * 1e3, tb.median * 1e3
        row = {
            "source": v["source"],
            "fwd_ms": mf,
            "fwd_min_ms": tf.min * 1e3,
            "bwd_ms": mb,
            "bwd_min_ms": tb.min * 1e3,
            "ratio": (mf + mb) / mf,
            "max_rel_grad_diff": v["max_rel_grad_diff"],
        }
        row["bwd_vs_first"] = mb / (rows[0]["bwd_ms"] if rows else mb)
        rows.append(row)
        print(f"| {v['source']} | {mf:.2f} / {row['fwd_min_ms']:.2f} | {mb:.2f} / "
              f"{row['bwd_min_ms']:.2f} | {row['ratio']:.2f} | {row['bwd_vs_first']:.2f} | "
              f"{row['max_rel_grad_diff']:.1e} |")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"machine": cpu_model(), "args": {
            k: (str(x) if isinstance(x, Path) else [str(s) for s in x] if k == "sources" else x)
            for k, x in vars(args).items()}, "rows": rows}, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
