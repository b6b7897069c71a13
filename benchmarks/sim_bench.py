"""Speed of the physics benchmark: time per attempt split into physics, rendering and
inference, and attempts per minute with 1 and 2 worker processes.

    python benchmarks/sim_bench.py                                  # analytic, light, 4 scenes
    python benchmarks/sim_bench.py --policy runs/synthetic_grasp --scenario isolated \\
        --objects-dir ../shared/data/ycb_objects --trials 1 --workers 1

Each worker count runs the same scenes (``hmt_jax.sim.runner.run``, identical attempts
whatever the count, which the script checks); per-attempt times are medians over attempts,
wall clock and CPU (process, all threads). Attempts per minute are wall clock over the
whole run, worker start-up and scene building included; on a shared machine the CPU column
is what a quiet one would take. Writes ``benchmarks/results/sim_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from pathlib import Path

from hmt_jax.sim.runner import run, sim_config_from_args
from hmt_jax.tools.machine import cpu_model

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", default="light")
    p.add_argument("--policy", default="analytic")
    p.add_argument("--objects", default="pybullet")
    p.add_argument("--objects-dir")
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--trials", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", default="1,2", help="comma list of worker counts")
    p.add_argument("--out", default=str(HERE / "results" / "sim_bench.json"))
    args = p.parse_args(argv)
    config = sim_config_from_args(args)
    rows, reference = [], None
    for w in (int(v) for v in args.workers.split(",")):
        load = os.getloadavg()[0]
        res = run(config, workers=w, progress=False)
        outcome = [{k: v for k, v in a.items() if k != "timing"} for a in res["attempts"]]
        if reference is None:
            reference = outcome
        elif outcome != reference:
            raise SystemExit(f"{w} workers gave other attempts than the first run")
        t = res["timing"]
        per = {
            k: 1e3 * statistics.median(a["timing"][k] for a in res["attempts"])
            for k in res["attempts"][0]["timing"]
        }
        rows.append(
            {
                "workers": w,
                "attempts": res["summary"]["attempts"],
                "successes": res["summary"]["successes"],
                "wall_s": t["wall_s"],
                "cpu_s": t["cpu_s"],
                "attempts_per_minute": t["attempts_per_minute"],
                "median_ms": per,
                "sim_s_per_attempt": t["sim_s_per_attempt"],
                "load_average_1min_before": load,
            }
        )
    print(f"{cpu_model()}, {os.cpu_count()} CPUs; {args.policy} on {args.scenario}")
    print(
        "| workers | attempts | attempts / min | wall s | CPU s | render ms (CPU) "
        "| inference ms (CPU) | physics ms (CPU) | simulated s / attempt | load before |"
    )
    print("| --- " * 10 + "|")
    for r in rows:
        m = r["median_ms"]
        print(
            f"| {r['workers']} | {r['attempts']} | {r['attempts_per_minute']:.1f} "
            f"| {r['wall_s']:.1f} | {r['cpu_s']:.1f} "
            f"| {m['render_s']:.0f} ({m['render_cpu_s']:.0f}) "
            f"| {m['policy_s']:.0f} ({m['policy_cpu_s']:.0f}) "
            f"| {m['physics_s']:.0f} ({m['physics_cpu_s']:.0f}) "
            f"| {r['sim_s_per_attempt']:.2f} | {r['load_average_1min_before']:.1f} |"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps({"machine": cpu_model(), "config": config.to_dict(), "rows": rows}, indent=1)
    )
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
