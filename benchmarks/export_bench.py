"""Batch-1 latency of ``.hmt`` exports that differ only in their selective scan.

    python benchmarks/export_bench.py --preset paper --scan-impl fused native

Exports a randomly initialised model of ``--preset`` once per ``--scan-impl``
(``hmt_jax.deploy.export.export_model``, platforms cpu), loads each artifact as a robot would
(``load_exported``), checks the maps agree with the first one's, and times batch-1 calls,
alternating the artifacts call by call (median of ``--repeats`` after ``--warmup``), so a
shared machine's drift falls on all of them alike. Prints a table and, with ``--json``,
writes it. Figures: docs/deploy.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from hmt_jax.config import Config
from hmt_jax.deploy.export import export_model, load_exported
from hmt_jax.tools.bench import time_interleaved
from hmt_jax.tools.machine import cpu_model
from hmt_jax.train.trainer import build_model


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--preset", default="small")
    p.add_argument("--scan-impl", nargs="+", default=["fused", "native"])
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    config = Config.create(preset=args.preset)
    model = build_model(config, rngs=nnx.Rngs(0))
    model.eval()
    x = np.asarray(jax.random.normal(jax.random.key(0), (1, *model.config.input_shape)))
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for impl in args.scan_impl:
            t0 = time.perf_counter()
            path = export_model(model, config, Path(tmp) / f"{impl}.hmt", 1, ("cpu",), impl)
            call = load_exported(path)[0]
            for _ in range(args.warmup):
                out = call(x)
            runs[impl] = {"call": call, "export_s": time.perf_counter() - t0, "out": out}
    # numpy out: every call has finished when it returns
    timings = time_interleaved(
        [lambda c=r["call"]: c(x) for r in runs.values()], repeats=args.repeats, block=False
    )
    for r, t in zip(runs.values(), timings, strict=True):
        r["t"] = t

    first = next(iter(runs.values()))["out"]
    print(f"machine: {cpu_model()}; preset {args.preset}, batch 1, {args.repeats} alternating runs")
    print("| scan in the export | latency ms (median / min) | vs first | max map diff / scale |")
    print("| --- | ---: | ---: | ---: |")
    rows = []
    for impl, r in runs.items():
        diff = max(
            float(np.max(np.abs(r["out"][k] - first[k])) / max(np.max(np.abs(first[k])), 1e-30))
            for k in ("q", "angle", "width")
        )
        row = {
            "scan_impl": impl,
            "median_ms": r["t"].median * 1e3,
            "min_ms": r["t"].min * 1e3,
            "export_and_load_s": r["export_s"],
            "max_map_diff": diff,
        }
        row["vs_first"] = row["median_ms"] / (rows[0]["median_ms"] if rows else row["median_ms"])
        rows.append(row)
        print(
            f"| {impl} | {row['median_ms']:.1f} / {row['min_ms']:.1f} | {row['vs_first']:.2f} "
            f"| {diff:.1e} |"
        )
    if args.json:
        meta = {"machine": cpu_model(), "preset": args.preset, "repeats": args.repeats}
        args.json.write_text(json.dumps({**meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
