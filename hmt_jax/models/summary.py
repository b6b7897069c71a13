"""Parameters and FLOPs per stage of the HMT presets, FLOPs from XLA's cost analysis.

Usage::

    python -m hmt_jax.models.summary --preset paper      # one preset
    python -m hmt_jax.models.summary                     # every preset

Each part (stem, stage i with its PatchMerging, decoder level j, heads) is lowered on its own
at batch 1 in eval mode and asked for ``cost_analysis()["flops"]`` (an XLA FLOP is one multiply
or one add). XLA counts the body of a ``while`` loop once, whatever its trip count; the
reference selective scan is such a loop over the L = H*W positions, doing 4 FLOPs per state
per step (x = dA*x + dBu, y += C*x). The ``scan+`` column adds those uncounted
(L - 1) * 4 * B*K*E*N FLOPs, so that ``total`` is the FLOP count of the network as computed
(the scan is forced to ``impl="reference"`` here so that this correction is exact).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys

import jax
import jax.numpy as jnp
from flax import nnx

from hmt_jax.models.hmt import HMT, NUM_STAGES, PRESETS, HMTConfig
from hmt_jax.models.vmamba import SS2D, K


@dataclasses.dataclass
class Part:
    name: str
    out_shape: tuple[int, ...]
    params: int
    xla_flops: float
    scan_flops: float  # loop iterations XLA does not count (see module docstring)

    @property
    def flops(self) -> float:
        return self.xla_flops + self.scan_flops


def count_params(module) -> int:
    return sum(int(v.size) for v in jax.tree.leaves(nnx.state(module, nnx.Param)))


def _uncounted_scan_flops(module, spatial: tuple[int, int], batch: int) -> float:
    """(L - 1) * 4 * B*K*E*N over every SS2D inside ``module`` run at ``spatial`` = (H, W)."""
    length = spatial[0] * spatial[1]
    total = 0.0
    for _, node in nnx.iter_graph(module):
        if isinstance(node, SS2D):
            total += (length - 1) * 4.0 * batch * K * node.d_inner * node.d_state
    return total


def _xla_flops(fn, module, *args) -> tuple[float, tuple[int, ...]]:
    """XLA FLOPs of ``fn(module, *args)`` and its first output's shape, without compiling."""
    graphdef, state = nnx.split(module)

    def run(state, *args):
        return fn(nnx.merge(graphdef, state), *args)

    lowered = jax.jit(run).lower(state, *args)
    cost = lowered.cost_analysis()
    if isinstance(cost, list | tuple):  # older JAX returned one dict per device
        cost = cost[0]
    out = jax.eval_shape(run, state, *args)
    first = out[0] if isinstance(out, tuple) else out
    return float(cost.get("flops", 0.0)), tuple(first.shape)


def summarize(config: HMTConfig, batch: int = 1) -> tuple[list[Part], float]:
    """Per-part parameters/FLOPs, and the whole network's XLA FLOPs (a check on the sum)."""
    config = config.replace(scan_impl="reference")
    model = HMT(config, rngs=nnx.Rngs(0))
    model.eval()
    enc, dec = model.encoder, model.decoder
    x = jax.ShapeDtypeStruct((batch, *config.input_shape), jnp.float32)
    parts = []

    flops, shape = _xla_flops(lambda m, x: m.stem(x), enc, x)
    s0, h = jax.eval_shape(lambda x: enc.stem(x), x)
    parts.append(
        Part("stem", tuple(h.shape), count_params(enc.stem1) + count_params(enc.stem2), flops, 0.0)
    )
    feats = []
    for i in range(NUM_STAGES):
        flops, shape = _xla_flops(lambda m, h, i=i: m.stage(i, h), enc, h)
        r = config.stage_sizes[i]
        params = count_params(enc.stages[i])
        name = f"stage{i} {r}x{r}"
        if i < NUM_STAGES - 1:
            params += count_params(enc.merges[i])
            name += " +merge"
        parts.append(
            Part(name, shape, params, flops, _uncounted_scan_flops(enc.stages[i], (r, r), batch))
        )
        f, h = jax.eval_shape(lambda h, i=i: enc.stage(i, h), h)
        feats.append(f)
    skips = [*reversed(feats[:-1]), s0]
    h = feats[-1]
    for j, skip in enumerate(skips):
        flops, shape = _xla_flops(lambda m, h, s, j=j: m.level(j, h, s), dec, h, skip)
        parts.append(
            Part(
                f"decoder{j} {shape[1]}x{shape[2]}", shape, count_params(dec.levels[j]), flops, 0.0
            )
        )
        h = jax.eval_shape(lambda h, s, j=j: dec.level(j, h, s), h, skip)
    flops, shape = _xla_flops(lambda m, h: m.head(h), dec, h)
    parts.append(Part("heads + up x2", shape, count_params(dec.heads), flops, 0.0))
    whole, _ = _xla_flops(lambda m, x: m(x), model, x)
    return parts, whole


def _fmt_params(n: int) -> str:
    return f"{n / 1e6:.3f} M" if n >= 1e5 else f"{n / 1e3:.1f} k"


def format_table(name: str, config: HMTConfig, parts: list[Part], whole: float) -> str:
    lines = [
        f"preset {name}: image {config.image_size}, C_in {config.in_channels}, "
        f"C {config.base_width}, swin {config.swin_depths}, vss {config.vss_depths}, batch 1",
        "| part | output | params | XLA GFLOP | scan+ GFLOP | total GFLOP |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for p in parts:
        lines.append(
            f"| {p.name} | {'x'.join(map(str, p.out_shape[1:]))} | {_fmt_params(p.params)} | "
            f"{p.xla_flops / 1e9:.3f} | {p.scan_flops / 1e9:.3f} | {p.flops / 1e9:.3f} |"
        )
    tp = sum(p.params for p in parts)
    tx = sum(p.xla_flops for p in parts)
    ts = sum(p.scan_flops for p in parts)
    lines.append(
        f"| **total** | | {_fmt_params(tp)} | {tx / 1e9:.3f} | {ts / 1e9:.3f} | "
        f"{(tx + ts) / 1e9:.3f} |"
    )
    lines.append(f"(whole network lowered at once: {whole / 1e9:.3f} XLA GFLOP)")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hmt_jax.models.summary", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "--preset",
        action="append",
        choices=PRESETS,
        help="preset to summarise (repeatable; default: every preset)",
    )
    parser.add_argument(
        "--in-channels",
        type=int,
        default=None,
        help="override the presets' in_channels (1, 3 or 4)",
    )
    args = parser.parse_args(argv)
    for name in args.preset or PRESETS:
        over = {} if args.in_channels is None else {"in_channels": args.in_channels}
        config = HMTConfig.preset(name, **over)
        parts, whole = summarize(config)
        print(format_table(name, config, parts, whole))
        total = sum(p.xla_flops for p in parts)
        if not math.isclose(total, whole, rel_tol=0.01):
            print(f"warning: parts sum to {total:.4g} XLA FLOPs, the whole to {whole:.4g}")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
