"""HMT forward latency (batch 1) and train-step throughput (batch 8) per preset and scan impl.

Usage::

    python benchmarks/model_bench.py              # small; reference fused associative native
    python benchmarks/model_bench.py --quick      # small, the auto scan, fewer repeats
    python benchmarks/model_bench.py --presets paper --impls fused native --skip-train
    python benchmarks/model_bench.py --json benchmarks/results/model_bench_small.json
    python benchmarks/model_bench.py --side-by-side [compare_bench.py options]   # all models
    python benchmarks/model_bench.py --breakdown  # small, auto scan: the step without each branch

Every figure is the median of ``--repeats`` timed calls after one warm-up call (which also
compiles; its time is reported separately as "compile"), each ended by block_until_ready.
Forward: ``model.eval()``, one (1, 224, 224, C_in) image. Train step: ``model.train()``,
Adam (lr 1e-3), grasp_loss, a batch of 8, parameters and optimiser state updated in place
(donated), so it is the step a training loop runs. Inputs are random: the cost does not depend
on the values. Compare figures as ratios within one run; the machine (CPU model from
/proc/cpuinfo, JAX backend and device) is printed and stored with the results.

``--breakdown`` times the same forward and train step for the preset as it is and with one
part changed at a time (no Mamba fusion, no Swin branch, no CNN branch, no skips, d_state 4):
the difference from the full model is what that part costs in a step, the question behind
the default training's budget (docs/benchmarks.md, "Where a train step goes"). Removing a
branch also narrows the fusion blocks' input, so the differences overlap and do not add up to
the step exactly.

``--side-by-side`` runs benchmarks/compare_bench.py's table instead (HMT presets, GR-ConvNet
and GG-CNN2 in JAX, GR-ConvNet in PyTorch when installed, batch 1 and 8); every argument after
it goes to that script (``--side-by-side --help`` lists them).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from tqdm import tqdm

from hmt_jax.models import HMT, HMTConfig, grasp_loss
from hmt_jax.models.summary import count_params
from hmt_jax.ops import IMPLS, auto_impl
from hmt_jax.ops.scan_native import native_available
from hmt_jax.tools.bench import load_script, time_calls
from hmt_jax.tools.machine import cpu_model


def bench_one(
    preset: str,
    impl: str,
    *,
    in_channels: int,
    repeats: int,
    train_batch: int,
    train_repeats: int,
    train: bool = True,
    overrides: dict | None = None,
) -> dict:
    """Forward latency at batch 1 and (``train``) the train step at ``train_batch``.

    ``overrides``: HMTConfig fields set over the preset's (``--breakdown``'s variants)."""
    config = HMTConfig.preset(preset, in_channels=in_channels, scan_impl=impl, **(overrides or {}))
    model = HMT(config, rngs=nnx.Rngs(0))
    result = {
        "preset": preset,
        "impl": impl,
        "params": count_params(model),
        "image_size": config.image_size,
        "in_channels": in_channels,
        "overrides": dict(overrides or {}),
    }

    key = jax.random.key(0)
    x1 = jax.random.normal(key, (1, *config.input_shape), jnp.float32)
    model.eval()
    forward = nnx.jit(lambda m, x: m(x))
    t = time_calls(lambda: forward(model, x1), repeats=repeats)
    result.update(forward_compile_s=t.first - t.median, forward_ms=1e3 * t.median)
    if not train:
        return result

    model.train()
    optimizer = nnx.Optimizer(model, optax.adam(1e-3), wrt=nnx.Param)
    xb = jax.random.normal(key, (train_batch, *config.input_shape), jnp.float32)
    s = config.image_size
    target = jax.random.uniform(key, (train_batch, s, s, 4), jnp.float32, -1.0, 1.0)

    @nnx.jit(donate_argnums=(0, 1))
    def train_step(model, optimizer, x, target):
        loss, grads = nnx.value_and_grad(lambda m: grasp_loss(m(x), target))(model)
        optimizer.update(model, grads)
        return loss

    t = time_calls(lambda: train_step(model, optimizer, xb, target), repeats=train_repeats)
    result.update(
        train_compile_s=t.first - t.median,
        train_step_ms=1e3 * t.median,
        train_images_per_s=train_batch / t.median,
        train_batch=train_batch,
    )
    return result


# --breakdown's variants: a name and the HMTConfig fields it changes.
BREAKDOWN = {
    "full": {},
    "no Mamba": dict(use_mamba=False),
    "no Swin": dict(use_transformer=False),
    "no CNN": dict(use_cnn=False),
    "no skips": dict(use_skips=False),
    "d_state 4": dict(d_state=4),
    # the embedded default's network (hmt_jax.config.EMBEDDED_HMT)
    "d_state 4, expand 1": dict(d_state=4, ssm_expand=1),
}


def _breakdown_table(results: list[dict], batch: int) -> list[str]:
    """Markdown rows: each variant's step and forward, and their saving against the full model."""
    full = results[0]
    lines = [
        f"| variant | params | forward b1 (ms) | train step b{batch} (ms) | step saved (ms) "
        "| share of the full step |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in zip(BREAKDOWN, results, strict=True):
        saved = full["train_step_ms"] - r["train_step_ms"]
        share = "-" if name == "full" else f"{saved / full['train_step_ms']:.0%}"
        lines.append(
            f"| {name} | {r['params'] / 1e6:.2f} M | {r['forward_ms']:.1f} | "
            f"{r['train_step_ms']:.0f} | {'-' if name == 'full' else f'{saved:.0f}'} | {share} |"
        )
    return lines


def _row(r: dict, batch: int) -> str:
    train = (
        f"{r['train_step_ms']:.0f} | {r['train_images_per_s']:.2f} | "
        f"{r['forward_compile_s']:.0f} / {r['train_compile_s']:.0f}"
        if "train_step_ms" in r
        else f"- | - | {r['forward_compile_s']:.0f} / -"
    )
    return (
        f"| {r['preset']} | {r['impl']} | {r['params'] / 1e6:.2f} M | {r['forward_ms']:.1f} | "
        f"{train} |"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=None, help="presets (default: small)")
    parser.add_argument(
        "--impls",
        nargs="+",
        default=None,
        help="scan impls (default: reference fused associative, and native where it builds; "
        "--quick: auto, the one the library picks here)",
    )
    parser.add_argument("--in-channels", type=int, default=4)
    parser.add_argument(
        "--repeats", type=int, default=None, help="timed forward calls (default 5, --quick 3)"
    )
    parser.add_argument(
        "--train-repeats", type=int, default=None, help="timed train steps (default 3, --quick 2)"
    )
    parser.add_argument("--train-batch", type=int, default=8)
    parser.add_argument(
        "--skip-train",
        action="store_true",
        help="forward only (e.g. associative at the paper preset, whose train step needs many "
        "GB for its (B, K*E, L, N) scan arrays)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="small preset, the auto scan, fewer repeats"
    )
    parser.add_argument(
        "--breakdown",
        action="store_true",
        help="one preset and scan impl (default small, auto): the full model and one part "
        "removed or changed at a time",
    )
    parser.add_argument("--json", type=Path, default=None, help="write results here")
    parser.add_argument(
        "--side-by-side",
        nargs=argparse.REMAINDER,
        default=None,
        metavar="ARGS",
        help="run benchmarks/compare_bench.py with ARGS (all that follow) instead",
    )
    args = parser.parse_args(argv)
    if args.side_by_side is not None:
        compare_bench = load_script(Path(__file__).with_name("compare_bench.py"))
        return compare_bench.main(args.side_by_side)

    presets = args.presets or ["small"]
    default = ["reference", "fused", "associative"] + (["native"] if native_available() else [])
    impls = args.impls or ([auto_impl()] if args.quick or args.breakdown else default)
    if args.breakdown and (len(presets) > 1 or len(impls) > 1 or args.skip_train):
        parser.error("--breakdown times one preset and one scan impl, with the train step")
    unknown = [i for i in impls if i not in IMPLS and i != "auto"]
    if unknown:
        parser.error(f"unknown --impls {unknown}; available: {sorted(IMPLS)} or auto")
    repeats = args.repeats or (3 if args.quick else 5)
    train_repeats = args.train_repeats or (2 if args.quick else 3)

    machine = {
        "cpu": cpu_model(),
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "auto_impl": auto_impl(),
    }
    print(f"machine: {machine}")
    results = []
    variants = BREAKDOWN.items() if args.breakdown else [(None, {})]
    runs = [(p, i, name, o) for p in presets for i in impls for name, o in variants]
    for preset, impl, name, overrides in tqdm(runs, desc="model_bench", unit="config"):
        r = bench_one(
            preset,
            impl,
            in_channels=args.in_channels,
            repeats=repeats,
            train_batch=args.train_batch,
            train_repeats=train_repeats,
            train=not args.skip_train,
            overrides=overrides,
        )
        if name is not None:
            r["variant"] = name
        results.append(r)
        tqdm.write((f"{name}: " if name else "") + _row(r, args.train_batch))

    print()
    if args.breakdown:
        print(f"{presets[0]} preset, {impls[0]} scan")
        print("\n".join(_breakdown_table(results, args.train_batch)))
    else:
        _print_table(results, args.train_batch)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"machine": machine, "command": sys.argv, "results": results}, indent=1)
        )
        print(f"wrote {args.json}")
    return 0


def _print_table(results: list[dict], batch: int) -> None:
    print(
        f"| preset | scan impl | params | forward b1 (ms) | train step b{batch} (ms) "
        f"| train img/s | compile fwd / train (s) |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for r in results:
        print(_row(r, batch))


if __name__ == "__main__":
    sys.exit(main())
