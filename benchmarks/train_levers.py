"""What each training lever does to the embedded default run, on the same budget and seeds.

    python benchmarks/train_levers.py --levers reference positive_nozoom --seeds 0 1 \
        --workdir runs/levers
    python benchmarks/train_levers.py --table --workdir runs/levers   # table of finished runs

Every lever is a named preset of the config (``hmt_jax.levers``: flat settings on ``BASE``,
the embedded default before these measurements); a lever's name says what it changes. Runs
are ``train_and_evaluate`` in ``<workdir>/<lever>-s<seed>``; a run whose ``report.json``
exists is reused, an interrupted one resumes. The table (``<workdir>/levers.md`` and
``.json``) gives, per lever and seed, the last and best validation accuracy, the train
accuracy of the last checkpoint on 200 training scenes where measured (``python -m
hmt_jax.evaluate.diagnose``), and the wall time of the run (this process's, dataset build
excluded; compare times within one quiet machine only).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from hmt_jax.config import Config
from hmt_jax.levers import BASE, LEVERS, lever_config
from hmt_jax.tools.machine import cpu_model


def check_reusable(run_dir: Path, config: Config) -> None:
    """ValueError unless the finished run in ``run_dir`` trained ``config`` (its stored
    config.json): after a lever is edited, its old run is not reported as the new one."""
    saved = json.loads((run_dir / "config.json").read_text())
    want = json.loads(json.dumps(config.to_dict()))  # tuples as the JSON's lists
    diff = sorted(k for k in want if saved.get(k) != want[k])
    if diff:
        detail = ", ".join(f"{k}: {saved.get(k)!r} there, {want[k]!r} now" for k in diff)
        raise ValueError(
            f"{run_dir} is a run of another configuration ({detail}): delete it or choose "
            "another --workdir"
        )


def run(name: str, seed: int, workdir: Path) -> dict:
    from hmt_jax.train.trainer import train_and_evaluate

    run_dir = workdir / f"{name}-s{seed}"
    done = run_dir / "report.json"
    if done.exists():
        check_reusable(run_dir, lever_config(name, seed))
        print(f"{run_dir.name}: reusing {done}", file=sys.stderr)
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    report = train_and_evaluate(lever_config(name, seed), run_dir)
    (run_dir / "wall_time.json").write_text(
        json.dumps({"seconds": time.perf_counter() - t0, "machine": cpu_model()})
    )
    return report


def _row(run_dir: Path) -> dict | None:
    report = run_dir / "report.json"
    if not report.exists():
        return None
    r = json.loads(report.read_text())
    metrics = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]
    out = {
        "last": r["accuracy"],
        "best": r["best_val_accuracy"],
        "count": r["count"],
        "curve": [m["val_accuracy"] for m in metrics],
        "train_loss": [m["train_loss"] for m in metrics],
    }
    wall = run_dir / "wall_time.json"
    if wall.exists():
        out["seconds"] = json.loads(wall.read_text())["seconds"]
    diag = run_dir / "diagnosis" / "diagnosis.json"
    if diag.exists():
        d = json.loads(diag.read_text())
        out["train_accuracy"] = d.get("train", {}).get("accuracy")
    return out


def table(workdir: Path) -> dict:
    rows = {}
    for name in LEVERS:
        seeds = {}
        for run_dir in sorted(workdir.glob(f"{name}-s*")):
            seed = run_dir.name.rsplit("-s", 1)[1]
            if not seed.isdigit():
                continue
            row = _row(run_dir)
            if row is not None:
                seeds[int(seed)] = row
        if seeds:
            lasts = [s["last"] for s in seeds.values()]
            rows[name] = {
                "overrides": {k: v for k, v in LEVERS[name].items()},
                "seeds": seeds,
                "mean_last": statistics.fmean(lasts),
            }
    result = {"base": BASE, "machine": cpu_model(), "levers": rows}
    lines = [
        "| lever | changes (on BASE) | seed | val last | val best | train | per-round val | wall |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, row in rows.items():
        changes = ", ".join(f"{k}={v}" for k, v in row["overrides"].items()) or "-"
        for seed, s in sorted(row["seeds"].items()):
            curve = " ".join(f"{100 * a:.0f}" for a in s["curve"])
            train = f"{100 * s['train_accuracy']:.1f}%" if s.get("train_accuracy") else ""
            wall = f"{s['seconds'] / 60:.1f} min" if "seconds" in s else ""
            lines.append(
                f"| {name} | {changes} | {seed} | {100 * s['last']:.1f}% | {100 * s['best']:.1f}% "
                f"| {train} | {curve} | {wall} |"
            )
    (workdir / "levers.json").write_text(json.dumps(result, indent=2))
    (workdir / "levers.md").write_text("\n".join(lines) + "\n")
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--levers", nargs="*", default=[], help=f"of {sorted(LEVERS)}")
    p.add_argument("--seeds", nargs="*", type=int, default=[0])
    p.add_argument("--workdir", default="runs/levers")
    p.add_argument("--table", action="store_true", help="only write the table of finished runs")
    args = p.parse_args(argv)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    for name in args.levers:
        lever_config(name, 0)  # every name checked before anything trains
    if not args.table:
        for name in args.levers:
            for seed in args.seeds:
                run(name, seed, workdir)
    print((workdir / "levers.md").read_text() if table(workdir)["levers"] else "no finished runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
