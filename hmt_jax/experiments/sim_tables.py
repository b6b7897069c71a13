"""Policies x scenarios in one table: ``python -m hmt_jax.experiments sim [options]``.

    python -m hmt_jax.experiments sim --policies random,analytic,runs/synthetic_grasp \\
        --scenarios isolated,light,moderate,heavy --objects-dir ../shared/data/ycb_objects
    # three training seeds of one recipe as one row (mean +- spread over the seeds), each
    # network both through the clearance planner and as its top-1:
    python -m hmt_jax.experiments sim --planners clearance,top1 \\
        --policies "analytic,hmt=runs/hmt_s0+runs/hmt_s1+runs/hmt_s2" --scenarios light

Each cell is one ``python -m hmt_jax.sim`` run in ``<workdir>/<policy>[-<planner>]-<scenario>/``
(``results.json`` as the sim writes it; a network's folder names its planner). A cell whose
``results.json`` exists with the same configuration is reused; one with another
configuration stops the command before anything runs (use another ``--workdir``). A policy
``NAME=A+B+C`` is a row of several networks (training seeds of one recipe): each runs as its
own cell and the row shows the mean of their rates +- their standard deviation. The table
(rows policies, columns scenarios: grasp success per attempt, the same counting a failure
repeated on an unchanged scene once, and objects removed for the clutter scenarios; a single
run's cells with their Wilson 95% interval) is written to ``<workdir>/sim.md`` and
``<workdir>/sim.json`` after every cell.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import statistics
import sys
from pathlib import Path

from tqdm.auto import tqdm

from hmt_jax.sim.policies import PLANNERS, policy_name
from hmt_jax.sim.runner import SimConfig, run, sim_config_from_args, wilson_interval
from hmt_jax.sim.scenes import SCENARIOS

BUILT_IN = ("random", "analytic")


def _split(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


@dataclasses.dataclass(frozen=True)
class Row:
    """One table row: a policy (or several training seeds of one), through one planner."""

    name: str
    members: tuple[str, ...]  # --policy values
    planner: str  # a network's; the built-in policies have none ("")

    @property
    def label(self) -> str:
        return self.name if not self.planner else f"{self.name} ({self.planner})"


def parse_rows(policies: str, planners: list[str]) -> list[Row]:
    """``--policies`` (``spec`` or ``NAME=spec+spec+...``) x ``--planners`` -> rows."""
    rows = []
    for item in _split(policies):
        name, _, group = item.rpartition("=")
        members = tuple(m.strip() for m in group.split("+") if m.strip())
        if not members:
            raise ValueError(f"--policies {item!r}: no policy after '='")
        if not name:
            if len(members) > 1:
                raise ValueError(f"--policies {item!r}: name a group of policies, NAME=A+B")
            name = policy_name(members[0])
        if any(m in BUILT_IN for m in members) and len(members) > 1:
            raise ValueError(f"--policies {item!r}: {BUILT_IN} are single policies")
        if members[0] in BUILT_IN:
            rows.append(Row(name, members, ""))
        else:
            rows += [Row(name, members, planner) for planner in planners]
    return rows


def cell_dir(workdir: Path, policy: str, scenario: str, planner: str = "") -> Path:
    return workdir / "-".join(p for p in (policy_name(policy), planner, scenario) if p)


def check_cell(path: Path, config: SimConfig) -> dict | None:
    """-> the finished results of ``path`` if they are of ``config``; None if not run;
    raises RunConflictError if the folder holds a run of another configuration."""
    from hmt_jax.cli import RunConflictError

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
    res = json.loads(done.read_text())
    return None if res.get("partial") else res  # an interrupted cell: run() continues it


def _rates(s: dict) -> dict:
    """A run's summary -> its three rates with their counts."""
    distinct = s["attempts"] - s.get("repeats", 0)
    return {
        "grasp_success": (s["successes"], s["attempts"]),
        "distinct_success": (s["successes"], distinct),
        "removed": (s["removed"], s["objects"]),
    }


def _cell(runs: list[dict | None]) -> dict:
    """The runs of one row's members in one scenario -> the cell (pending until all ran)."""
    if any(r is None for r in runs):
        return {"status": "pending", "runs": sum(r is not None for r in runs)}
    cell = {"status": "done", "runs": len(runs), "causes": {}, "per_object": {}}
    for key in ("grasp_success", "distinct_success", "removed"):
        counts = [_rates(r["summary"])[key] for r in runs]
        rates = [k / n for k, n in counts if n]
        k, n = sum(c[0] for c in counts), sum(c[1] for c in counts)
        cell[key] = {
            "rate": statistics.fmean(rates) if rates else None,  # mean over the runs
            "sd": statistics.stdev(rates) if len(rates) > 1 else None,
            "per_run": rates,
            "successes": k,
            "n": n,
            "ci95": wilson_interval(k, n) if len(runs) == 1 else None,
        }
    for r in runs:
        for cause, c in r.get("causes", {}).items():
            cell["causes"][cause] = cell["causes"].get(cause, 0) + c
        for name, d in r["per_object"].items():
            o = cell["per_object"].setdefault(name, {"attempts": 0, "successes": 0})
            o["attempts"] += d["attempts"]
            o["successes"] += d["successes"]
    return cell


def _pct(v: dict) -> str:
    if v["rate"] is None:
        return "-"
    if v["ci95"] is not None:
        lo, hi = v["ci95"]
        return f"{100 * v['rate']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}] ({v['n']})"
    sd = 100 * (v["sd"] or 0.0)
    return f"{100 * v['rate']:.1f} ± {sd:.1f} ({len(v['per_run'])} runs, {v['n']})"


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
        f"a row; seed {s['seed']}. Cells: rate (%) [Wilson 95% interval] (attempts) for one "
        "run; for a row of several runs (training seeds) the mean of their rates ± their "
        "standard deviation (runs, attempts in all).",
        "",
    ]

    def grid(title, key, columns):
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
                    vals.append(_pct(c[key]))
            lines.append(f"| {r} | " + " | ".join(vals) + " |")
        return lines

    out += grid("grasp success", "grasp_success", cols)
    clutter = [k for k in cols if k != "isolated"]
    if clutter:
        out += ["", *grid("success, repeats once", "distinct_success", clutter)]
        out += ["", *grid("objects removed", "removed", clutter)]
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
    from hmt_jax.files import atomic_write_text

    table = {"table": "sim", "command": command, "settings": settings, "cells": cells}
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(workdir / "sim.json", json.dumps(table, indent=2))
    atomic_write_text(workdir / "sim.md", render_markdown(table))
    return table


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m hmt_jax.experiments sim",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--policies",
        default="random,analytic",
        help="comma list of --policy values; NAME=A+B+C makes one row of several (seeds)",
    )
    p.add_argument(
        "--planners",
        default=SimConfig.planner,
        help=f"comma list of planners each network runs through ({', '.join(PLANNERS)})",
    )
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
    p.add_argument("--camera-crop", type=float, default=SimConfig.camera.crop_m)
    p.add_argument("--camera-height", type=float, default=SimConfig.camera.height_m)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--workdir", help="default: runs/experiments/sim-<objects>")
    p.add_argument("--dry-run", action="store_true", help="print the cells, run nothing")
    return p.parse_args(argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    planners = _split(args.planners)
    bad = [p for p in planners if p not in PLANNERS]
    if bad or not planners:
        raise ValueError(f"--planners {args.planners!r}: choose from {PLANNERS}")
    rows = parse_rows(args.policies, planners)
    if not rows:
        raise ValueError("--policies: give at least one")
    scenarios = _split(args.scenarios)
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown or not scenarios:
        raise ValueError(f"--scenarios {args.scenarios!r}: choose from {tuple(SCENARIOS)}")
    objects_name = Path(args.objects_dir).name if args.objects_dir else args.objects
    workdir = Path(args.workdir or f"runs/experiments/sim-{objects_name}")
    runs = {}  # (member, planner, scenario) -> (folder, SimConfig)
    for row in rows:
        for m in row.members:
            for sc in scenarios:
                cfg = sim_config_from_args(
                    args, scenario=sc, policy=m, planner=row.planner or SimConfig.planner
                )
                runs[m, row.planner, sc] = (cell_dir(workdir, m, sc, row.planner), cfg)
    if args.dry_run:
        for (m, planner, sc), (path, _) in runs.items():
            print(f"{m:>30} {planner:>9} | {sc:<9} -> {path}")
        return 0
    results = {key: check_cell(path, cfg) for key, (path, cfg) in runs.items()}
    command = "python -m hmt_jax.experiments sim " + shlex.join(argv)
    settings = {
        k: getattr(args, k)
        for k in ("objects", "objects_dir", "trials", "scenes", "seed", "max_failures")
    }

    def cells():
        return [
            {
                "policy": row.label,
                "scenario": sc,
                "sources": list(row.members),
                "planner": row.planner or None,
                **_cell([results[m, row.planner, sc] for m in row.members]),
            }
            for row in rows
            for sc in scenarios
        ]

    for key in tqdm(list(runs), desc="table sim", unit="cell"):
        path, cfg = runs[key]
        if results[key] is not None:
            tqdm.write(f"{path.name}: reusing {path / 'results.json'}", file=sys.stderr)
            continue
        results[key] = run(cfg, workers=args.workers, out=path)
        write_table(cells(), settings, workdir, command)
    table = write_table(cells(), settings, workdir, command)
    print(render_markdown(table))
    print(f"tables: {workdir / 'sim.md'}, {workdir / 'sim.json'}")
    return 0
