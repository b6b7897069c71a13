"""SS2D's depthwise 3x3 convolution: XLA's grouped convolution against shift-and-add.

    python benchmarks/depthwise_bench.py                 # small and paper presets, B = 1, 8
    python benchmarks/depthwise_bench.py --presets small --batches 8

The two sides are ``hmt_jax.models.vmamba.depthwise_conv_reference`` (``lax`` convolution
with ``feature_group_count`` = channels, what ``nnx.Conv`` runs) and ``depthwise_conv`` (k*k
shifted multiply-adds, what SS2D runs), at the SS2D input of every encoder stage at 224 px:
(B, 56 / 2^i, 56 / 2^i, E_i) with E_i = expand * 2 * C * 2^i (the VSS blocks see the
concatenated CNN and Swin features). Forward and forward+backward (gradients of input,
kernel and bias of sum(out * cotangent)), medians of ``--repeats`` runs after a warm-up, in
one process. The outputs are checked equal (1e-5 of scale) before anything is timed.
Writes benchmarks/results/depthwise_bench.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmt_jax.models.hmt import HMTConfig
from hmt_jax.models.vmamba import depthwise_conv, depthwise_conv_reference
from hmt_jax.tools.bench import time_calls
from hmt_jax.tools.machine import cpu_model

IMPLS = {"grouped_conv": depthwise_conv_reference, "shift_add": depthwise_conv}


def _median_ms(fn, repeats: int) -> float:
    """Median ms of ``repeats`` calls after a first (compiling) one."""
    return 1e3 * time_calls(fn, repeats=repeats).median


def stage_shapes(preset: str, batch: int) -> list[tuple[int, int, int, int]]:
    cfg = HMTConfig.preset(preset)
    side = cfg.image_size // 4
    return [
        (batch, side >> i, side >> i, cfg.ssm_expand * 2 * cfg.base_width * 2**i) for i in range(4)
    ]


def bench(shape, repeats: int) -> dict:
    kx, kk, kb, kc = jax.random.split(jax.random.key(0), 4)
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (3, 3, 1, shape[-1]))
    bias = jax.random.normal(kb, (shape[-1],))
    cot = jax.random.normal(kc, shape)
    row = {"shape": list(shape)}
    outs = {}
    for name, fn in IMPLS.items():
        fwd = jax.jit(fn)
        grad = jax.jit(jax.grad(lambda x, w, b, fn=fn: jnp.sum(fn(x, w, b) * cot), (0, 1, 2)))
        outs[name] = np.asarray(fwd(x, kernel, bias))
        row[f"{name}_fwd_ms"] = _median_ms(lambda f=fwd: f(x, kernel, bias), repeats)
        row[f"{name}_fwd_bwd_ms"] = _median_ms(lambda g=grad: g(x, kernel, bias), repeats)
    ref = outs["grouped_conv"]
    err = float(np.abs(outs["shift_add"] - ref).max() / np.abs(ref).max())
    if err > 1e-5:
        raise SystemExit(f"shift_add differs from grouped_conv by {err:.2e} of scale at {shape}")
    row["max_rel_err"] = err
    for kind in ("fwd", "fwd_bwd"):
        row[f"speedup_{kind}"] = row[f"grouped_conv_{kind}_ms"] / row[f"shift_add_{kind}_ms"]
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="+", default=["small", "paper"])
    p.add_argument("--batches", nargs="+", type=int, default=[1, 8])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default="benchmarks/results/depthwise_bench.json")
    args = p.parse_args(argv)
    rows = []
    print(f"{cpu_model()}, jax {jax.__version__}, backend {jax.default_backend()}")
    print("| preset | input (B, H, W, E) | grouped fwd ms | shift fwd ms | x | grouped f+b ms "
          "| shift f+b ms | x |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for preset in args.presets:
        for batch in args.batches:
            for shape in stage_shapes(preset, batch):
                r = {"preset": preset, **bench(shape, args.repeats)}
                rows.append(r)
                print(
                    f"| {preset} | {tuple(shape)} | {r['grouped_conv_fwd_ms']:.2f} | "
                    f"{r['shift_add_fwd_ms']:.2f} | {r['speedup_fwd']:.1f} | "
                    f"{r['grouped_conv_fwd_bwd_ms']:.2f} | {r['shift_add_fwd_bwd_ms']:.2f} | "
                    f"{r['speedup_fwd_bwd']:.1f} |",
                    flush=True,
                )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"machine": cpu_model(), "jax": jax.__version__, "backend": jax.default_backend()}
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
