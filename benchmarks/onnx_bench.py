"""ONNX (onnxruntime) against jax.export: batch-1 latency of the same inference function.

    python benchmarks/onnx_bench.py --preset tiny small --scan-impl reference fused

Each run exports a randomly initialised model of the preset both ways (``hmt_jax.deploy.export`` and
``hmt_jax.deploy.export_onnx``), checks the maps agree, and prints one JSON line: median latency of
``--repeats`` calls after warm-up for each runtime, their ratio, the conversion time, the maps'
largest relative difference and whether the grasps are equal. Figures: docs/deploy.md.
Needs the onnx extra and jax2onnx (``pip install --no-deps jax2onnx==0.17.1``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hmt_jax.deploy.export_onnx import DEFAULT_SCAN_IMPL, ONNX_SCAN_IMPLS, export_onnx, load_onnx


def benchmark(
    preset: str = "tiny",
    repeats: int = 20,
    warmup: int = 3,
    num_grasps: int = 1,
    scan_impl: str = DEFAULT_SCAN_IMPL,
):
    """Batch-1 latency of the ONNX export under onnxruntime vs the ``.hmt`` export under
    jax, on a randomly initialised model of ``preset``, and the maps' largest difference
    (relative to each map's largest magnitude). The ``.hmt`` export keeps the model's own
    scan ("auto"); ``scan_impl`` is the ONNX one. -> dict."""
    import tempfile
    import time

    import jax
    from flax import nnx

    from hmt_jax.config import Config
    from hmt_jax.deploy.export import export_model, load_exported
    from hmt_jax.tools.bench import time_calls
    from hmt_jax.tools.machine import cpu_model
    from hmt_jax.train.trainer import build_model

    config = Config.create(preset=preset)
    model = build_model(config, rngs=nnx.Rngs(0))
    model.eval()
    x = np.asarray(jax.random.normal(jax.random.key(0), (1, *model.config.input_shape)))
    report = {"preset": preset, "onnx_scan_impl": scan_impl, "cpu": cpu_model()}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        onnx_path = export_onnx(
            model, config, Path(tmp) / "m.onnx", num_grasps, scan_impl=scan_impl
        )
        report["onnx_convert_s"] = time.perf_counter() - t0
        hmt_path = export_model(model, config, Path(tmp) / "m.hmt", num_grasps, ("cpu",))
        runners = {"onnxruntime": load_onnx(onnx_path)[0], "jax_export": load_exported(hmt_path)[0]}
        outs = {}
        for name, run in runners.items():
            # numpy out: both runners block until done; the first call is one of the warm-ups
            t = time_calls(lambda r=run: r(x), repeats=repeats, warmup=warmup - 1, block=False)
            outs[name] = t.result
            report[f"{name}_ms"] = 1e3 * t.median
    a, b = outs["onnxruntime"], outs["jax_export"]
    report["max_rel_diff"] = {
        k: float(np.abs(a[k] - b[k]).max() / np.abs(b[k]).max()) for k in ("q", "angle", "width")
    }
    report["grasps_equal"] = bool(np.array_equal(a["grasps"], b["grasps"], equal_nan=True))
    report["ratio_onnx_over_jax"] = report["onnxruntime_ms"] / report["jax_export_ms"]
    return report


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description="ONNX vs jax.export batch-1 latency (docs/deploy.md)")
    p.add_argument("--preset", nargs="+", default=["tiny"])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--scan-impl", nargs="+", default=[DEFAULT_SCAN_IMPL], choices=ONNX_SCAN_IMPLS)
    args = p.parse_args(argv)
    for preset in args.preset:
        for impl in args.scan_impl:
            print(json.dumps(benchmark(preset, repeats=args.repeats, scan_impl=impl)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
