"""Input-pipeline throughput (training examples per second at 224 px) against the model's
training-step rate, so that loading never starves training.

    python benchmarks/input_bench.py --workers 2 --presets small --time-build light

Rows:
- built datasets read through TFDS + grain exactly as training does (decode, protocol
  crop/rotate/zoom/resize, normalisation, target maps, batching): ``synthetic_grasp``
  (config ``light``, built if missing), the real Jacquard sample pack (1024x1024, if
  ``--jacquard-samples`` exists), and the Cornell / OCID-Grasp dummy data (tiny images);
- ``cornell@640x480`` / ``ocid_grasp@640x480``: in-memory examples at the real datasets'
  resolution through the same transforms (the dummy data is too small to time the crop);
- the HMT training step (forward, backward, Adam) at batch ``--batch-size`` for the
  ``--presets``, on whatever JAX backend is present.

Every figure is a median over ``--repeats`` timed runs after a warm-up.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from hmt_jax.data import make_task, train_dataset
from hmt_jax.data.transforms import PROTOCOLS
from hmt_jax.grasp.geometry import grasp_to_points
from hmt_jax.tools.bench import time_calls
from hmt_jax.tools.machine import cpu_model

# the checkout: its data/ holds the Cornell and OCID-Grasp dummy data, ../shared the samples
REPO = Path(__file__).resolve().parents[1]


def time_stream(make_iter, batch_size: int, batches: int, repeats: int) -> float:
    """Median examples/s of ``batches`` batches from fresh iterators (after 2 warm-up batches)."""
    rates = []
    for _ in range(repeats):
        it = make_iter()
        for _ in range(2):
            next(it)
        t0 = time.perf_counter()
        for _ in range(batches):
            next(it)
        rates.append(batches * batch_size / (time.perf_counter() - t0))
        if hasattr(it, "close"):
            it.close()
    return statistics.median(rates)


class _Fake:
    """In-memory decoded examples at a real dataset's resolution, for timing the transforms."""

    def __init__(self, shape, n=16, seed=0):
        rng = np.random.default_rng(seed)
        h, w = shape
        self.items = []
        for _ in range(n):
            m = 12
            centre = np.stack(
                [rng.uniform(0.3 * h, 0.7 * h, m), rng.uniform(0.3 * w, 0.7 * w, m)], -1
            )
            pts = grasp_to_points(
                centre, rng.uniform(-1.5, 1.5, m), rng.uniform(30, 70, m), rng.uniform(10, 25, m)
            )
            self.items.append(
                {
                    "rgb": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                    "depth": rng.uniform(0.5, 1.0, (h, w)).astype(np.float32),
                    "grasps": pts.astype(np.float32),
                    "image_id": b"fake",
                }
            )

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def pipeline_rows(args) -> list[tuple[str, str, float, float | None]]:
    rows = []
    specs = [("synthetic_grasp", "light", None, "224x224")]
    if args.jacquard_samples.is_dir():
        specs.append(("jacquard", "perfect", args.jacquard_samples, "1024x1024 (real samples)"))
    for name, size in (("cornell", "80x60 (dummy)"), ("ocid_grasp", "160x120 (dummy)")):
        specs.append((name, None, REPO / "data" / name / "dummy_data", size))
    for name, config, manual, size in specs:
        if name not in args.datasets:
            continue
        task = make_task(
            dataset=name,
            dataset_config=config,
            data_dir=args.data_dir,
            manual_dir=manual,
            batch_size=args.batch_size,
        )
        rate = time_stream(
            lambda t=task: iter(t.train_dataset(seed=0)),
            args.batch_size,
            args.batches,
            args.repeats,
        )
        mp = None
        if args.workers:
            task.num_workers = args.workers
            mp = time_stream(
                lambda t=task: iter(t.train_dataset(seed=0)),
                args.batch_size,
                args.batches,
                args.repeats,
            )
            task.num_workers = 0
        rows.append((name, size, rate, mp))
        print(
            f"  {name:18s} {size:28s} {rate:8.1f} ex/s"
            + (f"  {mp:8.1f} with {args.workers} workers" if mp else ""),
            flush=True,
        )
    for name in ("cornell", "ocid_grasp"):
        if name not in args.datasets:
            continue
        fake = _Fake((480, 640))
        idx = np.arange(len(fake))

        def make(name=name, fake=fake, idx=idx, w=0):
            return iter(
                train_dataset(
                    fake, idx, PROTOCOLS[name], "rgbd", args.batch_size, seed=0, num_workers=w
                )
            )

        rate = time_stream(make, args.batch_size, args.batches, args.repeats)
        rows.append((f"{name}@640x480", "640x480 (in memory)", rate, None))
        print(f"  {name + '@640x480':18s} {'640x480 (in memory)':28s} {rate:8.1f} ex/s", flush=True)
    return rows


def build_time(config: str) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process and its workers) to build
    synthetic_grasp/<config> into a fresh temporary data dir. On a busy shared machine the
    CPU time over the core count estimates the quiet-machine wall time."""
    import resource
    import tempfile

    from hmt_jax.data import prepare

    def cpu():
        s, c = (
            resource.getrusage(resource.RUSAGE_SELF),
            resource.getrusage(resource.RUSAGE_CHILDREN),
        )
        return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime

    with tempfile.TemporaryDirectory() as d:
        t0, c0 = time.perf_counter(), cpu()
        prepare("synthetic_grasp", d, config=config)
        return time.perf_counter() - t0, cpu() - c0


def model_rows(args) -> list[tuple[str, float]]:
    """(preset, training images/s) of the HMT train step (grasp loss, Adam) per preset."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from hmt_jax.models.hmt import HMT, HMTConfig
    from hmt_jax.models.loss import grasp_loss

    out = []
    for preset in args.presets:
        cfg = HMTConfig.preset(preset, in_channels=4, image_size=224)
        model = HMT(cfg, rngs=nnx.Rngs(0))
        opt = nnx.Optimizer(model, optax.adam(1e-3), wrt=nnx.Param)

        @nnx.jit
        def step(model, opt, x, y):
            def f(m):
                return grasp_loss(m(x), y)

            loss, grads = nnx.value_and_grad(f)(model)
            opt.update(model, grads)
            return loss

        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.standard_normal((args.batch_size, 224, 224, 4), np.float32))
        y = jnp.asarray(rng.uniform(0, 1, (args.batch_size, 224, 224, 4)).astype(np.float32))
        model.train()
        t = time_calls(lambda m=model, o=opt, x=x, y=y: step(m, o, x, y), repeats=args.model_steps)
        rate = args.batch_size / t.median
        out.append((preset, rate))
        print(
            f"  HMT {preset:6s} train step: {t.median * 1e3:8.1f} ms "
            f"({rate:.2f} img/s, first call incl. compile {t.first:.0f} s, "
            f"{jax.default_backend()})",
            flush=True,
        )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path("runs/bench_tfds"),
        help="where the built datasets live (synthetic_grasp is built there if missing)",
    )
    p.add_argument(
        "--jacquard-samples",
        type=Path,
        default=Path(os.environ.get("HMT_SHARED", REPO.parent / "shared"))
        / "data"
        / "jacquard_samples",
    )
    p.add_argument("--datasets", default="synthetic_grasp,jacquard,cornell,ocid_grasp")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--batches", type=int, default=12)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--workers", type=int, default=0, help="also time with this many processes")
    p.add_argument(
        "--presets", default="small", help="HMT presets to time, comma separated ('' none)"
    )
    p.add_argument("--model-steps", type=int, default=3)
    p.add_argument("--time-build", default="", help="also time building this synthetic config")
    args = p.parse_args(argv)
    args.datasets = args.datasets.split(",")
    args.presets = [s for s in args.presets.split(",") if s]
    print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs")
    print(
        f"batch {args.batch_size}, {args.batches} batches x {args.repeats} repeats, in-process "
        "grain pipeline (4 reader threads)"
    )
    built = None
    if args.time_build:
        built = build_time(args.time_build)
        print(
            f"  build synthetic_grasp/{args.time_build}: {built[0]:.1f} s wall, "
            f"{built[1]:.1f} s CPU",
            flush=True,
        )
    rows = pipeline_rows(args)
    models = model_rows(args) if args.presets else []
    print(
        "\n| dataset | source size | train examples/s |"
        + (" with workers |" if args.workers else "")
    )
    print("| --- | --- | --- |" + (" --- |" if args.workers else ""))
    for name, size, rate, mp in rows:
        extra = (f" {mp:.0f} |" if mp is not None else " - |") if args.workers else ""
        print(f"| {name} | {size} | {rate:.0f} |" + extra)
    if built is not None:
        from hmt_jax.data.synthetic import CONFIGS

        n = CONFIGS[args.time_build].num_images
        print(
            f"\nbuild synthetic_grasp/{args.time_build} ({n} scenes): {built[0]:.1f} s wall, "
            f"{built[1]:.1f} s CPU ({built[1] / (os.cpu_count() or 1):.1f} s per core)"
        )
    for preset, rate in models:
        slowest = min(r for _, _, r, _ in rows) if rows else float("nan")
        print(
            f"\nHMT {preset} training step: {rate:.2f} img/s; slowest input row is "
            f"{slowest / rate:.0f}x faster"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
