"""Policies x scenarios in one table: ``python -m hmt_jax.experiments sim [options]``.

    python -m hmt_jax.experiments sim --policies random,analytic,runs/synthetic_grasp \\
        --scenarios isolated,light,moderate,heavy --objects-dir ../shared/data/ycb_objects

Each cell is one ``python -m hmt_jax.sim`` run in ``<workdir>/<policy>-<scenario>/``
(``results.json`` as the sim writes it). A cell whose ``results.json`` exists with the same
configuration is reused; one with another configuration stops the command before anything
runs (use another ``--workdir``). The table (rows policies, columns scenarios: grasp success
and, for the clutter scenarios, objects removed, each with its binomial standard error) is
written to ``<workdir>/sim.md`` and ``<workdir>/sim.json`` after every cell.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from tqdm.auto import tqdm

from hmt_jax.sim.runner import SimConfig, binomial_se, run, sim_config_from_args
from hmt_jax.sim.scenes import SCENARIOS


def _split(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def cell_dir(workdir: Path, policy: str, scenario: str) -> Path:
    from hmt_jax.sim.policies import policy_name

    return workdir / f"{policy_name(policy)}-{scenario}"


def check_cell(path: Path, config: SimConfig) -> dict | None:
    """-> the finished results of ``path`` if they are of ``config``; None if not run;
    raises RunConflictError if the folder holds a run of another configuration."""
    from hmt_jax.experiments import RunConflictError

    done = path / "results.json"
    if not done.exists():
        return None
    saved = json.loads(done.read_text())["config"]
    want = config.to_dict()
    diff = sorted(k for k in want if saved.get(k) != want[k])  # workers etc. are not in it
    if diff:
        detail = ", ".join(f"{k}: {saved.get(k)!r} there, {want[k]!r} here" for k in diff)
        raise RunConflictError(
            f"{done} is a run of another configuration ({detail}); choose another --workdir "
            "or delete that folder"
        )
    return json.loads(done.read_text())


def _cell(res: dict | None) -> dict:
    if res is None:
        return {"status": "pending"}
    s = res["summary"]
    return {
        "status": "done",
        **s,
        "grasp_success_se": binomial_se(s["successes"], s["attempts"]),
        "removed_se": binomial_se(s["removed"], s["objects"]),
        "causes": res.get("causes", {}),
        "per_object": res["per_object"],
    }


def _pct(rate, se, n) -> str:
    if rate is None:
        return "-"
    return f"{100 * rate:.1f} ± {100 * se:.1f} ({n})"


def render_markdown(table: dict) -> str:
    rows = list(dict.fromkeys(c["policy"] for c in table["cells"]))
    cols = list(dict.fromkeys(c["scenario"] for c in table["cells"]))
    at = {(c["policy"], c["scenario"]): c for c in table["cells"]}
    s = table["settings"]
    out = ["#### `sim`: grasp success in physics (policies x scenarios)", ""]
    if table["command"]:
        out += ["```", table["command"], "```", ""]
    out += [
        f"Objects {s['objects_dir'] or s['objects']}; isolated: {s['trials']} trials per object, "
        f"clutter: {s['scenes']} scenes cleared until empty or {s['max_failures']} failures in "
        f"a row; seed {s['seed']}. Cells: rate (%) ± binomial standard error (trials).",
        "",
    ]

    def grid(title, rate_key, se_key, n_key, columns):
        lines = [
            f"| {title} | " + " | ".join(columns) + " |",
            "| --- | " + " | ".join("---" for _ in columns) + " |",
        ]
        for r in rows:
            vals = []
            for k in columns:
                c = at.get((r, k))
                if c is None or c["status"] != "done":
                    vals.append(c["status"] if c else "")
                else:
                    vals.append(_pct(c[rate_key], c[se_key], c[n_key]))
            lines.append(f"| {r} | " + " | ".join(vals) + " |")
        return lines

    out += grid("grasp success", "grasp_success_rate", "grasp_success_se", "attempts", cols)
    clutter = [k for k in cols if k != "isolated"]
    if clutter:
        out += ["", *grid("objects removed", "removed_rate", "removed_se", "objects", clutter)]
    done = [at[r, "isolated"] for r in rows if at.get((r, "isolated"), {}).get("status") == "done"]
    if done:
        # The paper's isolated table: one row per object, one column per policy.
        names = sorted({name for c in done for name in c["per_object"]})
        out += [
            "",
            "| isolated: object | " + " | ".join(c["policy"] for c in done) + " |",
            "| --- | " + " | ".join("---" for _ in done) + " |",
        ]
        for name in names:
            vals = []
            for c in done:
                d = c["per_object"].get(name)
                vals.append(f"{d['successes']}/{d['attempts']}" if d else "-")
            out.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(out) + "\n"


def write_table(cells: list[dict], settings: dict, workdir: Path, command: str) -> dict:
    table = {"table": "sim", "command": command, "settings": settings, "cells": cells}
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "sim.json").write_text(json.dumps(table, indent=2))
    (workdir / "sim.md").write_text(render_markdown(table))
    return table


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m hmt_jax.experiments sim",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--policies", default="random,analytic", help="comma list of --policy values")
    p.add_argument(
        "--scenarios", default="isolated,light,moderate,heavy", help="comma list of scenarios"
    )
    p.add_argument("--objects", default="pybullet")
    p.add_argument("--objects-dir")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-failures", type=int, default=4)
    p.add_argument("--depth-noise", action="store_true")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--workdir", help="default: runs/experiments/sim-<objects>")
    p.add_argument("--dry-run", action="store_true", help="print the cells, run nothing")
    return p.parse_args(argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    policies, scenarios = _split(args.policies), _split(args.scenarios)
    if not policies:
        raise ValueError("--policies: give at least one")
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown or not scenarios:
        raise ValueError(f"--scenarios {args.scenarios!r}: choose from {tuple(SCENARIOS)}")
    objects_name = Path(args.objects_dir).name if args.objects_dir else args.objects
    workdir = Path(args.workdir or f"runs/experiments/sim-{objects_name}")
    configs = {
        (pol, sc): sim_config_from_args(args, scenario=sc, policy=pol)
        for pol in policies
        for sc in scenarios
    }
    if args.dry_run:
        for (pol, sc), _ in configs.items():
            print(f"{pol:>30} | {sc:<9} -> {cell_dir(workdir, pol, sc)}")
        return 0
    from hmt_jax.sim.policies import policy_name

    results = {key: check_cell(cell_dir(workdir, *key), cfg) for key, cfg in configs.items()}
    command = "python -m hmt_jax.experiments sim " + shlex.join(argv)
    settings = {
        k: getattr(args, k)
        for k in ("objects", "objects_dir", "trials", "scenes", "seed", "max_failures")
    }

    def cells():
        return [
            {"policy": policy_name(pol), "scenario": sc, "source": pol, **_cell(results[pol, sc])}
            for pol, sc in configs
        ]

    for key in tqdm(list(configs), desc="table sim", unit="cell"):
        path = cell_dir(workdir, *key)
        if results[key] is not None:
            tqdm.write(f"{path.name}: reusing {path / 'results.json'}", file=sys.stderr)
            continue
        results[key] = run(configs[key], workers=args.workers, out=path)
        write_table(cells(), settings, workdir, command)
    table = write_table(cells(), settings, workdir, command)
    print(render_markdown(table))
    print(f"tables: {workdir / 'sim.md'}, {workdir / 'sim.json'}")
    return 0
