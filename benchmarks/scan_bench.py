"""Selective-scan microbenchmark: every implementation at the SS2D shapes of the HMT stages.

Shapes (224 px input, paper preset): stage s has H = W = 56 / 2^(s-1) tokens per side, the
VSS blocks run at d_inner = 2 * (2 D_s) with D_s = 48, 96, 192, 384, i.e. d_inner = 192,
384, 768, 1536 channels per direction; K = 4 directions go through one scan as
u (B, 4 d_inner, L) with grouped B, C (B, 4, N, L); N = 16; delta softplus with mamba's dt
bias init, D skip, no z (as SS2D calls it).

Per case and implementation: forward and forward+backward (gradients of sum(out * w) in
all of u, delta, A, B, C, D, delta_bias), median of --repeats runs after warm-up with
block_until_ready; ns per state update (B K d_inner N L); XLA's buffer assignment
(arguments + outputs + temporaries of the compiled program) as peak memory; and ratios to

* the machine's exp throughput measured in this run (each state update needs one exp):
  ``exp_all`` is one big fused exp-and-sum over B K d N L elements (XLA spreads it over
  all cores), ``exp_loop`` the same count of exps issued as a sequential scan issues them
  (one (B, K d, N) slab per loop step, one thread): the bound for any scan on XLA:CPU;
* a naive PyTorch loop equal to mamba's ``selective_scan_ref`` (if torch is installed),
  timed at L = --torch-length (196), or less to stay under --torch-updates state updates,
  when that is smaller than the case's L and scaled linearly in L (the table says when it
  was scaled). The forward is O(L) Python steps;
  its autograd backward grows faster than L (every ``deltaA[:, :, i]`` backward writes a
  full-size gradient), so the linear scaling flatters torch;
* on a GPU, a copy kernel's bandwidth, against the scan's minimal bytes (read u, delta,
  B, C; write y).

Usage::

    python benchmarks/scan_bench.py --quick            # stage 1, batch 1: every impl
    python benchmarks/scan_bench.py --stages 1 2 3 4 --batches 1 8 --json scan_bench.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from hmt_jax.tools.bench import time_calls

K, N = 4, 16
STAGES = {1: (56, 192), 2: (28, 384), 3: (14, 768), 4: (7, 1536)}  # side, d_inner


def make_inputs_np(b: int, d: int, length: int, seed: int = 0):
    """SS2D-like scan inputs: (u, delta, A, B, C, D, delta_bias) and a cotangent w."""
    r = np.random.default_rng(seed)
    kd = K * d
    dt = np.exp(r.uniform(np.log(1e-3), np.log(1e-1), kd))  # mamba's dt init range
    bias = dt + np.log(-np.expm1(-dt))  # inverse softplus
    args = (
        r.standard_normal((b, kd, length)),
        r.standard_normal((b, kd, length)) * 0.1,
        -np.tile(np.arange(1, N + 1), (kd, 1)),  # S4D-real A
        r.standard_normal((b, K, N, length)),
        r.standard_normal((b, K, N, length)),
        np.ones(kd),
        bias,
    )
    w = r.standard_normal((b, kd, length))
    return tuple(a.astype(np.float32) for a in args), w.astype(np.float32)


def _torch_worker(b: int, d: int, length: int, repeats: int):
    """Prints [fwd, fwd+bwd] seconds of a plain PyTorch loop equal to selective_scan_ref.

    Runs in its own process without JAX: torch's and XLA's thread pools spin after work
    and slow each other down when they share a process (and these 2 cores).
    """
    import torch

    def ref(u, delta, A, B, C, D, bias):
        delta = torch.nn.functional.softplus(delta + bias[:, None])
        Bx = B.repeat_interleave(u.shape[1] // B.shape[1], dim=1)  # (B, Kd, N, L)
        Cx = C.repeat_interleave(u.shape[1] // C.shape[1], dim=1)
        dA = torch.exp(torch.einsum("bdl,dn->bdln", delta, A))
        dBu = torch.einsum("bdl,bdnl->bdln", delta * u, Bx)
        x = u.new_zeros(u.shape[0], u.shape[1], A.shape[1])
        ys = []
        for i in range(u.shape[2]):
            x = dA[:, :, i] * x + dBu[:, :, i]
            ys.append(torch.einsum("bdn,bdn->bd", x, Cx[:, :, :, i]))
        return torch.stack(ys, dim=2) + u * D[:, None]

    args, w = make_inputs_np(b, d, length)
    targs = [torch.tensor(a, requires_grad=True) for a in args]
    tw = torch.tensor(w)

    def fwd():
        with torch.no_grad():
            return ref(*targs)

    def fwd_bwd():
        for a in targs:
            a.grad = None
        (ref(*targs) * tw).sum().backward()

    # the faster of 1 and 2 threads: on a loaded machine a 2-thread OpenMP loop can be
    # several times slower than one thread, and the baseline should not be handicapped
    out = [math.inf, math.inf]
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for i, fn in enumerate((fwd, fwd_bwd)):
            # torch runs synchronously on the CPU; block=False keeps jax out of this process
            out[i] = min(out[i], time_calls(fn, repeats=repeats, block=False).median)
    print(json.dumps(out))


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--torch-worker":
    _torch_worker(*map(int, sys.argv[2].split(",")))
    sys.exit(0)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from hmt_jax.ops import IMPLS, auto_impl, runnable_impls, selective_scan  # noqa: E402
from hmt_jax.tools.machine import cpu_model  # noqa: E402


def timeit(fn, *args, repeats: int, warmup: int = 1):
    """``Timing`` of fn(*args) after a compiling call and ``warmup`` runs: ``.median`` wall
    seconds and ``.cpu_median`` process CPU seconds (on a shared machine the wall time
    includes waiting for a core, the CPU time does not; XLA's threads all count). At most 3
    timed runs when a warm-up run takes over a second (the slow implementations)."""
    return time_calls(lambda: fn(*args), repeats=repeats, warmup=warmup, slow=(1.0, 3))


def make_inputs(b: int, d: int, length: int, seed: int = 0):
    args, w = make_inputs_np(b, d, length, seed)
    return tuple(jnp.asarray(a) for a in args), jnp.asarray(w)


def scan_fns(impl: str):
    def fwd(u, delta, A, B, C, D, bias):
        return selective_scan(u, delta, A, B, C, D, None, bias, True, impl=impl)

    def loss(args, w):
        return jnp.sum(fwd(*args) * w)

    return jax.jit(fwd), jax.jit(lambda args, w: jax.grad(loss)(args, w))


def memory_bytes(jitted, *args) -> int | None:
    """Arguments + outputs + temporaries of the compiled program (XLA buffer assignment)."""
    try:
        m = jitted.lower(*args).compile().memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def exp_rates(b: int, d: int, length: int, repeats: int) -> dict[str, float]:
    """Seconds for B K d N L exps, as one fused reduction and as a per-step loop."""
    r = np.random.default_rng(1)
    delta = jnp.asarray(r.uniform(0.001, 0.1, (length, b * K * d)), jnp.float32)
    A = -jnp.asarray(np.tile(np.arange(1, N + 1, dtype=np.float32)[:, None], (1, b * K * d)))

    @jax.jit
    def exp_all(delta, A):  # (L, BKd) x (N, BKd): the exps, fused into the sum, no stores
        return jnp.sum(jnp.exp(delta[:, None, :] * A[None]))

    @jax.jit
    def exp_loop(delta, A):
        def step(acc, d):
            return acc + jnp.exp(d[None, :] * A), None

        return jnp.sum(jax.lax.scan(step, jnp.zeros_like(A), delta)[0])

    t_all = timeit(exp_all, delta, A, repeats=repeats)
    t_loop = timeit(exp_loop, delta, A, repeats=repeats)
    return {
        "exp_all": t_all.median,
        "exp_loop": t_loop.median,
        "exp_all_cpu": t_all.cpu_median,
        "exp_loop_cpu": t_loop.cpu_median,
    }


def copy_bandwidth(nbytes: int, repeats: int) -> float:
    """Bytes per second of x -> x + 1 (read + write) on ``nbytes``-sized float32 arrays."""
    x = jnp.zeros((max(nbytes // 4, 1),), jnp.float32)
    t = timeit(jax.jit(lambda x: x + 1.0), x, repeats=repeats).median
    return 2 * x.size * 4 / t


def torch_loop_times(b: int, d: int, length: int, repeats: int):
    """(fwd, fwd+bwd) seconds of the torch loop, measured in a fresh subprocess."""
    cmd = [sys.executable, __file__, "--torch-worker", f"{b},{d},{length},{repeats}"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--stages", type=int, nargs="+", default=[1, 2, 3, 4], choices=[1, 2, 3, 4])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    p.add_argument(
        "--impls", nargs="+", choices=list(IMPLS),
        help="default: all (native only on CPU, where its kernel builds)",
    )  # fmt: skip
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="stage 1, batch 1, 3 repeats")
    p.add_argument("--torch-length", type=int, default=196, help="L of the torch loop")
    p.add_argument(
        "--torch-updates", type=int, default=1 << 23,
        help="cap the torch loop's L at this many state updates (its backward grows ~L^2)",
    )  # fmt: skip
    p.add_argument("--no-torch", action="store_true")
    p.add_argument(
        "--shard-batch", action="store_true",
        help="shard the inputs' batch over all devices (data parallelism; e.g. with "
        "XLA_FLAGS=--xla_force_host_platform_device_count=2 on a CPU)",
    )  # fmt: skip
    p.add_argument(
        "--max-gb", type=float, default=6.0,
        help="skip a case whose compiled program needs more memory than this",
    )  # fmt: skip
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument(
        "--markdown", type=Path, default=None,
        help="print the tables of a --json file as markdown (no benchmarking)",
    )  # fmt: skip
    args = p.parse_args(argv)
    if args.markdown:
        print_markdown(json.loads(args.markdown.read_text()))
        return 0
    if args.impls is None:
        args.impls = runnable_impls()
    if args.quick:
        args.stages, args.batches, args.repeats = [1], [1], 3
    if args.shard_batch and any(b % jax.device_count() for b in args.batches):
        p.error(
            f"--shard-batch: every --batches value must divide over {jax.device_count()} devices"
        )

    from tqdm import tqdm

    backend = jax.default_backend()
    device = jax.devices()[0]
    info = {
        "backend": backend,
        "device": getattr(device, "device_kind", str(device)),
        "cpu": cpu_model(),
        "cores": jax.local_device_count() if backend != "cpu" else os.cpu_count(),
        "jax": jax.__version__,
        "auto": auto_impl(),
        "devices": jax.device_count(),
        "shard_batch": args.shard_batch,
        "command": " ".join(["python", "benchmarks/scan_bench.py", *(argv or sys.argv[1:])]),
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        args.no_torch = True
    results = []
    cases = [(s, b) for s in args.stages for b in args.batches]
    bar = tqdm(total=len(cases) * len(args.impls), desc="scan_bench", file=sys.stderr)
    for stage, b in cases:
        side, d = STAGES[stage]
        length = side * side
        updates = b * K * d * N * length
        exp = exp_rates(b, d, length, args.repeats)
        case = {"stage": stage, "batch": b, "L": length, "d_inner": d, "K": K, "N": N}
        case["updates"] = updates
        case["exp_all_ms"] = exp["exp_all"] * 1e3
        case["exp_loop_ms"] = exp["exp_loop"] * 1e3
        case["exp_all_cpu_ms"] = exp["exp_all_cpu"] * 1e3
        case["exp_loop_cpu_ms"] = exp["exp_loop_cpu"] * 1e3
        if not args.no_torch:
            tl = min(args.torch_length, length)
            tl = max(8, min(tl, args.torch_updates // (b * K * d * N)))
            tf, tb = torch_loop_times(b, d, tl, max(1, args.repeats // 2))
            case["torch_L"] = tl
            case["torch_fwd_ms"] = tf * length / tl * 1e3
            case["torch_fwd_bwd_ms"] = tb * length / tl * 1e3
        # x -> x + 1 on 256 MiB: on a GPU the bandwidth to compare the kernels with; on a
        # CPU it includes the page faults of a fresh output buffer, the price every
        # materialised (B, D, L, N) array pays (docs/scan.md)
        case["copy_GBps"] = copy_bandwidth(256 << 20, args.repeats) / 1e9
        inp, w = make_inputs(b, d, length)
        if args.shard_batch:  # u, delta, B, C and the cotangent weights carry the batch
            from hmt_jax import parallel

            sh = parallel.batch_sharding(parallel.make_mesh())
            inp = tuple(
                jax.device_put(x, sh) if i in (0, 1, 3, 4) else x for i, x in enumerate(inp)
            )
            w = jax.device_put(w, sh)
        min_bytes = 4 * (2 * b * K * d * length + 2 * b * K * N * length + b * K * d * length)
        for impl in args.impls:
            bar.set_postfix_str(f"stage {stage} B={b} {impl}")
            fwd, fwd_bwd = scan_fns(impl)
            row = {**case, "impl": impl}
            mem_f = memory_bytes(fwd, *inp)
            mem_b = memory_bytes(fwd_bwd, inp, w)
            row["mem_fwd_MB"] = None if mem_f is None else mem_f / 2**20
            row["mem_fwd_bwd_MB"] = None if mem_b is None else mem_b / 2**20
            if max(mem_f or 0, mem_b or 0) > args.max_gb * 2**30:
                row["skipped"] = f"needs {max(mem_f, mem_b) / 2**30:.1f} GB > --max-gb"
                results.append(row)
                bar.update()
                continue
            reps = args.repeats if not (impl == "pallas" and backend != "gpu") else 1
            try:
                timing_f = timeit(fwd, *inp, repeats=reps)
                timing_b = timeit(fwd_bwd, inp, w, repeats=reps)
            except Exception as e:  # noqa: BLE001 - e.g. a kernel that fails to compile
                row["skipped"] = f"error: {type(e).__name__}: {str(e)[:200]}"
                results.append(row)
                bar.update()
                continue
            tf, tb = timing_f.median, timing_b.median
            row["fwd_ms"], row["fwd_bwd_ms"] = tf * 1e3, tb * 1e3
            row["fwd_cpu_ms"] = timing_f.cpu_median * 1e3
            row["fwd_bwd_cpu_ms"] = timing_b.cpu_median * 1e3
            row["fwd_ns_per_update"] = tf * 1e9 / updates
            row["fwd_bwd_ns_per_update"] = tb * 1e9 / updates
            row["fwd_over_exp_all"] = tf / exp["exp_all"]
            row["fwd_over_exp_loop"] = tf / exp["exp_loop"]
            row["bwd_ratio"] = tb / tf
            if "torch_fwd_ms" in case:
                row["torch_fwd_speedup"] = case["torch_fwd_ms"] / row["fwd_ms"]
                row["torch_fwd_bwd_speedup"] = case["torch_fwd_bwd_ms"] / row["fwd_bwd_ms"]
            if backend == "gpu":
                row["fwd_GBps"] = min_bytes / tf / 1e9
                row["fwd_over_copy_bw"] = row["fwd_GBps"] / case["copy_GBps"]
            if impl == "pallas" and backend != "gpu":
                row["note"] = "Pallas interpreter on CPU: correctness mode, not a speed figure"
            results.append(row)
            bar.update()
    bar.close()
    print_table(info, results)
    if args.json:
        args.json.write_text(json.dumps({"info": info, "results": results}, indent=1))
        print(f"wrote {args.json}")
    return 0


def _f(v, fmt):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-".rjust(int(fmt.split(".")[0]))
    return format(v, fmt)


def print_table(info, results):
    print(
        f"\nbackend {info['backend']} ({info['device']}); CPU {info['cpu']}, "
        f"{info['cores']} cores; jax {info['jax']}; auto = {info['auto']}"
        + (f"; batch sharded over {info['devices']} devices" if info.get("shard_batch") else "")
    )
    last = None
    for r in results:
        key = (r["stage"], r["batch"])
        if key != last:
            last = key
            line = (
                f"\nstage {r['stage']}: B={r['batch']} L={r['L']} K={r['K']} d={r['d_inner']} "
                f"N={r['N']} ({r['updates'] / 1e6:.1f} M state updates); exp limit "
                f"{r['exp_all_ms']:.1f} ms all cores, {r['exp_loop_ms']:.1f} ms per-step loop "
                f"(cpu {r['exp_all_cpu_ms']:.1f} / {r['exp_loop_cpu_ms']:.1f} ms)"
            )
            if "torch_fwd_ms" in r:
                scaled = f" (scaled from L={r['torch_L']})" if r["torch_L"] < r["L"] else ""
                line += (
                    f"; torch loop {r['torch_fwd_ms']:.0f} / {r['torch_fwd_bwd_ms']:.0f} ms{scaled}"
                )
            if "copy_GBps" in r:
                line += f"; copy {r['copy_GBps']:.1f} GB/s"
            print(line)
            print(
                f"  {'impl':<12}{'fwd ms':>9}{'cpu ms':>8}{'ns/upd':>8}{'x exp':>7}{'x loop':>7}"
                f"{'f+b ms':>9}{'cpu ms':>8}{'ns/upd':>8}{'f+b/f':>7}{'torch f':>8}"
                f"{'torch fb':>9}{'mem f MB':>9}{'mem fb MB':>10}{'%copy':>7}"
            )
        if "skipped" in r:
            print(f"  {r['impl']:<12}skipped: {r['skipped']}")
            continue
        print(
            f"  {r['impl']:<12}{r['fwd_ms']:9.1f}{r['fwd_cpu_ms']:8.1f}"
            f"{r['fwd_ns_per_update']:8.3f}"
            f"{r['fwd_over_exp_all']:7.2f}{r['fwd_over_exp_loop']:7.2f}"
            f"{r['fwd_bwd_ms']:9.1f}{r['fwd_bwd_cpu_ms']:8.1f}{r['fwd_bwd_ns_per_update']:8.3f}"
            f"{r['bwd_ratio']:7.2f}"
            f"{_f(r.get('torch_fwd_speedup'), '8.0f')}{_f(r.get('torch_fwd_bwd_speedup'), '9.0f')}"
            f"{_f(r.get('mem_fwd_MB'), '9.0f')}{_f(r.get('mem_fwd_bwd_MB'), '10.0f')}"
            f"{_f(100 * r['fwd_over_copy_bw'] if 'fwd_over_copy_bw' in r else None, '7.0f')}"
            + ("  (interpreted)" if "note" in r else "")
        )


def print_markdown(data):
    """The results of a --json file as one markdown table per (stage, batch)."""
    info, results = data["info"], data["results"]
    print(f"`{info['command']}` — {info['cpu']}, {info['cores']} cores, jax {info['jax']}\n")
    last = None
    for r in results:
        if (r["stage"], r["batch"]) != last:
            last = (r["stage"], r["batch"])
            torch = ""
            if "torch_fwd_ms" in r:
                scaled = f", scaled from L={r['torch_L']}" if r["torch_L"] < r["L"] else ""
                torch = (
                    f"; torch loop {r['torch_fwd_ms']:.0f} ms fwd, "
                    f"{r['torch_fwd_bwd_ms']:.0f} ms fwd+bwd{scaled}"
                )
            copy = f"; copy {r['copy_GBps']:.1f} GB/s" if "copy_GBps" in r else ""
            print(
                f"\n**Stage {r['stage']}, B={r['batch']}** (L={r['L']}, K={r['K']}, "
                f"d={r['d_inner']}, N={r['N']}: {r['updates'] / 1e6:.1f} M state updates; "
                f"exp limit {r['exp_all_ms']:.1f} ms all cores / {r['exp_loop_ms']:.1f} ms "
                f"per-step loop{copy}{torch})\n"
            )
            print(
                "| impl | fwd ms | ns/upd | fwd / exp | fwd+bwd ms | ns/upd | fwd+bwd / fwd "
                "| vs torch fwd | vs torch fwd+bwd | MB fwd | MB fwd+bwd |"
            )
            print("| --- |" + " ---: |" * 10)
        if "skipped" in r:
            print(f"| {r['impl']} | skipped: {r['skipped']} |" + " |" * 9)
            continue
        name = r["impl"] + (" (interpreted)" if "note" in r else "")
        cells = [
            f"{r['fwd_ms']:.1f}", f"{r['fwd_ns_per_update']:.2f}",
            f"{r['fwd_over_exp_all']:.2f}", f"{r['fwd_bwd_ms']:.1f}",
            f"{r['fwd_bwd_ns_per_update']:.2f}", f"{r['bwd_ratio']:.2f}",
            _f(r.get("torch_fwd_speedup"), ".0f").strip() + "x",
            _f(r.get("torch_fwd_bwd_speedup"), ".0f").strip() + "x",
            _f(r.get("mem_fwd_MB"), ".0f").strip(), _f(r.get("mem_fwd_bwd_MB"), ".0f").strip(),
        ]  # fmt: skip
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
