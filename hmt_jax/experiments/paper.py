"""The paper's tables as commands: ``python -m hmt_jax.experiments TABLE [options]``.

Each table is a set of ``train_and_evaluate`` runs, one subfolder of ``--workdir`` each, and
is written in the paper's layout as ``<workdir>/<TABLE>.md`` and ``<workdir>/<TABLE>.json``
from the runs' ``report.json``::

    python -m hmt_jax.experiments components --dataset ocid_grasp --manual-dir ~/data/ocid
    python -m hmt_jax.experiments skips --dataset cornell --manual-dir ~/data/cornell
    python -m hmt_jax.experiments baselines --dataset-config heavy --budget 0.2

Tables (labels of ../shared/paper/hmt_grasp_paper.tex, numbered in source order):

* ``components``: the seven CNN / Transformer / Mamba subsets (Table V, ablation_components).
* ``skips``: with and without skip connections x D / RGB / RGB-D (Table IV, ablation_skip).
* ``modalities``: HMT on D, RGB and RGB-D (the HMT-Grasp rows of Tables I-III).
* ``baselines``: GG-CNN2, GR-ConvNet and HMT on the same data (Tables II-III).
* ``sim``: policies x scenarios of the physics benchmark (``sim_tables``, its own options:
  ``python -m hmt_jax.experiments sim --help``; docs/sim.md).

A run folder is named by what sets it apart (``hmt_small-rgbd``, ``hmt_small-rgb-no_skips``,
``grconvnet_224px-d``), so tables sharing a ``--workdir`` share runs: the full HMT on RGB-D
is trained once for all four. A run whose ``report.json`` exists is reused, an interrupted
one resumes from its checkpoints, and a folder holding a run of a different configuration
stops the command before anything trains (use another ``--workdir``). ``--budget F`` scales
the epochs (at least 1) and ``--max-steps-per-epoch`` truncates them, for a quick pass.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from hmt_jax import cli
from hmt_jax.cli import RunConflictError
from hmt_jax.config import (
    DATASET_DEFAULTS,
    MODALITIES,
    RESUMABLE_FIELDS,
    SSM_FIELDS,
    Config,
    add_config_flags,
)
from hmt_jax.files import atomic_write_text
from hmt_jax.train.workdir import config_differences

# Display order and names of the paper (D, RGB, RGB-D).
MODALITY_ORDER = ("d", "rgb", "rgbd")
MODALITY_NAMES = {"d": "D", "rgb": "RGB", "rgbd": "RGB-D"}
MODEL_NAMES = {"ggcnn2": "GG-CNN2", "grconvnet": "GR-ConvNet", "hmt": "HMT-Grasp"}
# Table V's row order: (use_cnn, use_transformer, use_mamba).
COMPONENTS = {
    "cnn": (True, False, False),
    "transformer": (False, True, False),
    "mamba": (False, False, True),
    "cnn+transformer": (True, True, False),
    "transformer+mamba": (False, True, True),
    "cnn+mamba": (True, False, True),
    "all": (True, True, True),
}
TABLES = {
    "components": "CNN / Transformer / Mamba components (paper Table V, tab:ablation_components)",
    "skips": "Skip connections x modality (paper Table IV, tab:ablation_skip)",
    "modalities": "HMT-Grasp per input modality (paper Tables I-III, HMT-Grasp rows)",
    "baselines": "Baselines and HMT-Grasp on the same data (paper Tables II-III)",
}

# The paper's accuracies (%) for a configuration, keyed (dataset, split) then (model,
# modality, use_cnn, use_transformer, use_mamba, use_skips); shown beside ours where the
# dataset matches. The ablation captions say OCID-Grasp (their values are its RGB row).
_ALL = (True, True, True, True)
PAPER: dict[tuple[str, str], dict[tuple, float]] = {
    ("cornell", "image"): {
        ("hmt", "rgb", *_ALL): 99.21,
        ("hmt", "d", *_ALL): 99.32,
        ("hmt", "rgbd", *_ALL): 99.55,
        ("grconvnet", "rgb", *_ALL): 96.6,
        ("grconvnet", "rgbd", *_ALL): 97.7,
    },
    ("cornell", "object"): {
        ("hmt", "rgb", *_ALL): 99.44,
        ("hmt", "d", *_ALL): 99.55,
        ("hmt", "rgbd", *_ALL): 99.55,
        ("grconvnet", "rgb", *_ALL): 95.5,
        ("grconvnet", "rgbd", *_ALL): 96.6,
    },
    ("jacquard", "image"): {
        ("ggcnn2", "rgbd", *_ALL): 88.3,
        ("grconvnet", "rgbd", *_ALL): 91.0,
        ("hmt", "d", *_ALL): 93.0,
        ("hmt", "rgb", *_ALL): 90.4,
        ("hmt", "rgbd", *_ALL): 93.3,
    },
    ("ocid_grasp", "image"): {
        **{("ggcnn2", m, *_ALL): v for m, v in (("d", 69.3), ("rgb", 65.7), ("rgbd", 67.6))},
        **{("grconvnet", m, *_ALL): v for m, v in (("d", 70.0), ("rgb", 68.5), ("rgbd", 72.3))},
        **{("hmt", m, *_ALL): v for m, v in (("d", 73.5), ("rgb", 76.5), ("rgbd", 74.1))},
        **{
            ("hmt", m, *_ALL[:3], False): v for m, v in (("d", 73.1), ("rgb", 74.2), ("rgbd", 73.4))
        },
        **{
            ("hmt", "rgb", *flags, True): v
            for flags, v in zip(
                COMPONENTS.values(), (73.9, 74.0, 74.1, 72.7, 71.2, 73.9, 76.5), strict=True
            )
        },
    },
}


__all__ = [
    "COMPONENTS",
    "PAPER",
    "TABLES",
    "Plan",
    "Run",
    "RunConflictError",
    "apply_budget",
    "check_conflicts",
    "make_plan",
    "paper_accuracy",
    "render_markdown",
    "run_name",
    "run_plan",
    "summarize",
    "table_json",
    "write_table",
]


@dataclasses.dataclass(frozen=True)
class Run:
    """One cell of a table: ``row`` and ``column`` keys (their meaning is the table's)."""

    row: str
    column: str
    config: Config

    @property
    def name(self) -> str:
        return run_name(self.config)


@dataclasses.dataclass(frozen=True)
class Plan:
    table: str
    runs: tuple[Run, ...]
    budget: float = 1.0


def run_name(config: Config) -> str:
    """The run's folder: model (preset or input size), modality, ablations."""
    if config.model.name == "hmt":
        name = f"hmt_{config.model.preset}-{config.model.modality}"
        off = [f for f in ("cnn", "transformer", "mamba", "skips") if not config.get(f"use_{f}")]
        return name + "".join(f"-no_{f}" for f in off)
    return f"{config.model.name}_{config.model.image_size}px-{config.model.modality}"


def apply_budget(config: Config, budget: float, max_steps_per_epoch: int | None = None) -> Config:
    """Epochs scaled by ``budget`` (at least one); optionally truncated epochs."""
    if not budget > 0:
        raise ValueError(f"--budget {budget}: must be > 0")
    changes = {"epochs": max(1, round(budget * config.optim.epochs))}
    if max_steps_per_epoch is not None:
        changes["max_steps_per_epoch"] = max_steps_per_epoch
    return config.replace(**changes)


def make_plan(
    table: str,
    base: Config,
    *,
    modalities: Sequence[str] | None = None,
    rows: Sequence[str] | None = None,
    budget: float = 1.0,
) -> Plan:
    """The runs of ``table`` on ``base`` (dataset, protocol, preset, optimiser, budget).

    ``modalities`` defaults to D, RGB, RGB-D for ``skips`` and ``modalities`` and to
    ``base.model.modality`` otherwise; ``rows`` keeps only those row keys (``row_keys(table)``).
    """
    if table not in TABLES:
        raise ValueError(f"table {table!r}: choose from {tuple(TABLES)}")
    if modalities is None:
        modalities = MODALITY_ORDER if table in ("skips", "modalities") else (base.model.modality,)
    for m in modalities:
        if m not in MODALITIES:
            raise ValueError(f"--modality {m!r}: choose from {MODALITY_ORDER}")
    modalities = [m for m in MODALITY_ORDER if m in modalities]
    hmt = base.replace(model="hmt")
    runs = []
    if table == "components":
        for key, (c, t, m) in COMPONENTS.items():
            for mod in modalities:
                cfg = hmt.replace(modality=mod, use_cnn=c, use_transformer=t, use_mamba=m)
                runs.append(Run(key, mod, cfg))
    elif table == "skips":
        for mod in modalities:
            for col, skips in (("with", True), ("without", False)):
                runs.append(Run(mod, col, hmt.replace(modality=mod, use_skips=skips)))
    elif table == "modalities":
        runs = [Run(mod, "hmt", hmt.replace(modality=mod)) for mod in modalities]
    else:
        for model in ("ggcnn2", "grconvnet", "hmt"):
            for mod in modalities:
                runs.append(Run(model, mod, base.replace(model=model, modality=mod)))
    if rows is not None:
        unknown = sorted(set(rows) - set(row_keys(table, modalities)))
        if unknown:
            raise ValueError(f"--rows {unknown}: {table} rows are {row_keys(table, modalities)}")
        runs = [r for r in runs if r.row in rows]
    return Plan(table, tuple(runs), budget)


def row_keys(table: str, modalities: Sequence[str] = MODALITY_ORDER) -> list[str]:
    if table == "components":
        return list(COMPONENTS)
    if table == "baselines":
        return ["ggcnn2", "grconvnet", "hmt"]
    return list(modalities)


# --------------------------------------------------------------------------- running


def check_conflicts(plan: Plan, workdir: Path) -> None:
    """Raises before any training if a run folder holds another configuration's run."""
    for run in plan.runs:
        path = workdir / run.name / "config.json"
        if not path.exists():
            if (workdir / run.name / "report.json").exists():
                raise RunConflictError(f"{path.parent}: report.json without config.json")
            continue
        saved = json.loads(path.read_text())
        diff = config_differences(saved, run.config, ignore=RESUMABLE_FIELDS)
        if diff:
            detail = ", ".join(diff)
            raise RunConflictError(
                f"{path} is a run of another configuration ({detail}); choose another "
                "--workdir or delete that folder"
            )


def run_plan(
    plan: Plan,
    workdir: str | Path,
    *,
    runner: Callable[[Config, Path], dict] | None = None,
    on_report: Callable[[dict[str, dict]], None] | None = None,
) -> dict[str, dict]:
    """Runs (or reuses) every run of ``plan``; -> {run name: report}.

    ``runner(config, run_dir)`` defaults to ``train_and_evaluate``. A run that stops on
    non-finite losses is reported as ``{"error": ...}`` and the others still run.
    ``on_report`` gets the reports so far after each run (to write partial tables).
    """
    from hmt_jax.train.trainer import NonFiniteLossError

    if runner is None:
        from hmt_jax.train.trainer import train_and_evaluate as runner
    workdir = Path(workdir)
    check_conflicts(plan, workdir)
    reports: dict[str, dict] = {}
    names = list(dict.fromkeys(r.name for r in plan.runs))
    configs = {r.name: r.config for r in plan.runs}
    bar = tqdm(names, desc=f"table {plan.table}", unit="run", dynamic_ncols=True)
    for name in bar:
        run_dir = workdir / name
        done = run_dir / "report.json"
        if done.exists():
            tqdm.write(f"{name}: reusing {done}", file=sys.stderr)
            reports[name] = json.loads(done.read_text())
        else:
            bar.set_postfix(run=name)
            try:
                reports[name] = runner(configs[name], run_dir)
            except NonFiniteLossError as e:
                tqdm.write(f"{name}: stopped: {e}", file=sys.stderr)
                reports[name] = {"error": str(e)}
        if on_report is not None:
            on_report(reports)
    return reports


# --------------------------------------------------------------------------- tables


def summarize(report: dict | None) -> dict:
    """Accuracy (mean over folds), its spread, counts, latency from one run's report."""
    if report is None:
        return {"status": "pending"}
    if "error" in report:
        return {"status": "failed", "error": report["error"]}
    folds = report.get("per_fold") or [report]

    def mean(key):
        vals = [f[key] for f in folds if f.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    return {
        "status": "done",
        "accuracy": report.get("accuracy_mean", report.get("accuracy")),
        "accuracy_std": report.get("accuracy_std") if len(folds) > 1 else None,
        "best_val_accuracy": mean("best_val_accuracy"),
        "folds": len(folds),
        "correct": report["correct"],
        "count": report["count"],
        "latency_ms_per_image": mean("latency_ms_per_image"),
    }


def paper_accuracy(config: Config) -> float | None:
    key = (
        config.model.name,
        config.model.modality,
        config.model.use_cnn,
        config.model.use_transformer,
    )
    key += (config.model.use_mamba, config.model.use_skips)
    return PAPER.get((config.data.dataset, config.data.split), {}).get(key)


def table_json(plan: Plan, reports: dict[str, dict], command: str = "") -> dict:
    base = plan.runs[0].config if plan.runs else Config.create()
    cells = []
    for run in plan.runs:
        c = run.config
        cells.append(
            {
                "row": run.row,
                "column": run.column,
                "run": run.name,
                "model": c.model.name,
                "modality": c.model.modality,
                **{f: c.get(f) for f in ("use_cnn", "use_transformer", "use_mamba")},
                "use_skips": c.model.use_skips,
                "paper_accuracy_pct": paper_accuracy(c),
                **summarize(reports.get(run.name)),
            }
        )
    settings = {
        k: base.get(k)
        for k in ("dataset", "dataset_config", "split", "folds", "val_fraction", "preset")
        + ("image_size", "epochs", "max_steps_per_epoch", "batch_size", "lr", "lr_schedule", "seed")
    }
    # the HMT rows' SSM sizes (None: the preset's), whichever network the first row is
    hmt = next((r.config for r in plan.runs if r.config.model.name == "hmt"), base)
    settings.update({f: hmt.get(f) for f in SSM_FIELDS})
    return {
        "table": plan.table,
        "title": TABLES[plan.table],
        "command": command,
        "settings": {**settings, "budget": plan.budget},
        "cells": cells,
    }


def _pct(cell: dict) -> str:
    if cell["status"] != "done":
        return cell["status"]
    text = f"{100 * cell['accuracy']:.2f}"
    if cell["accuracy_std"] is not None:
        text += f" ± {100 * cell['accuracy_std']:.2f}"
    return text


def _row(values) -> str:
    return "| " + " | ".join(values) + " |"


def _grid(cells, row_keys, col_keys, head, row_label, col_label) -> list[str]:
    """Rows x columns of accuracies, a paper column after each column that has one."""
    at = {(c["row"], c["column"]): c for c in cells}
    paper_cols = {
        k for k in col_keys if any(at.get((r, k), {}).get("paper_accuracy_pct") for r in row_keys)
    }
    header = list(head)
    for k in col_keys:
        header.append(col_label(k))
        if k in paper_cols:
            header.append(f"{col_label(k)}, paper")
    lines = [_row(header), _row(["---"] * len(header))]
    for r in row_keys:
        vals = list(row_label(r))
        for k in col_keys:
            cell = at.get((r, k))
            vals.append(_pct(cell) if cell else "")
            if k in paper_cols:
                p = cell and cell["paper_accuracy_pct"]
                vals.append(f"{p:.1f}" if p else "-")
        lines.append(_row(vals))
    return lines


def render_markdown(table: dict) -> str:
    """The table of ``table_json`` in the paper's layout, with its command and settings."""
    s, cells, name = table["settings"], table["cells"], table["table"]
    rows = list(dict.fromkeys(c["row"] for c in cells))
    cols = list(dict.fromkeys(c["column"] for c in cells))
    data = s["dataset"] + (f" ({s['dataset_config']})" if s["dataset_config"] else "")
    steps = f", at most {s['max_steps_per_epoch']} steps each" if s["max_steps_per_epoch"] else ""
    protocol = f"{s['folds']}-fold" if s["folds"] > 1 else f"val fraction {s['val_fraction']}"
    out = [f"#### `{name}`: {table['title']}", ""]
    if table["command"]:
        out += ["```", table["command"], "```", ""]
    ssm = [f"{k} {s[k]}" for k in SSM_FIELDS if s.get(k) is not None]
    out += [
        f"{data}, {s['split']}-wise split, {protocol}; HMT preset {s['preset']}"
        + (f" ({', '.join(ssm)})" if ssm else "")
        + f", {s['image_size']} px; {s['epochs']} epoch(s){steps} (budget {s['budget']}), batch "
        f"{s['batch_size']}, lr {s['lr']} ({s.get('lr_schedule', 'constant')}), seed "
        f"{s['seed']}. Accuracy: top-1 grasp accuracy "
        "(%) after the last epoch on the held-out images"
        + (" (mean ± std over folds)." if s["folds"] > 1 else "."),
        "",
    ]
    mod = MODALITY_NAMES.get
    if name == "components":
        tick = {True: "✓", False: ""}
        out += _grid(
            cells,
            rows,
            cols,
            ("CNN", "Transformer", "Mamba"),
            lambda r: [tick[f] for f in COMPONENTS[r]],
            lambda k: f"Accuracy (%) {mod(k)}" if len(cols) > 1 else "Accuracy (%)",
        )
    elif name == "skips":
        out += _grid(
            cells,
            rows,
            cols,
            ("Modality \\ Connections",),
            lambda r: [f"{mod(r)} (%)"],
            lambda k: f"{k.capitalize()} skip-connections",
        )
    else:
        with_paper = any(c["paper_accuracy_pct"] for c in cells)
        header = ["Method", "Input", "Accuracy (%)"] + ["Paper (%)"] * with_paper + ["Time (ms)"]
        lines = [_row(header), _row(["---"] * len(header))]
        for c in cells:
            method = MODEL_NAMES[c["model"]] + (f" ({s['preset']})" if c["model"] == "hmt" else "")
            lat, p = c.get("latency_ms_per_image"), c["paper_accuracy_pct"]
            vals = [method, mod(c["modality"]), _pct(c)]
            vals += [f"{p:.1f}" if p else "-"] * with_paper
            vals.append(f"{lat:.1f}" if lat is not None else "-")
            lines.append(_row(vals))
        out += lines
        out += ["", "Time: median forward time per image of the evaluation batches, this machine."]
    return "\n".join(out) + "\n"


def write_table(plan: Plan, reports: dict, workdir: Path, command: str = "") -> dict:
    table = table_json(plan, reports, command)
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(workdir / f"{plan.table}.json", json.dumps(table, indent=2))
    atomic_write_text(workdir / f"{plan.table}.md", render_markdown(table))
    return table


# --------------------------------------------------------------------------- CLI


# The Config fields the experiment runner's flags set for every run of a table (the table's
# rows set the ablation switches and modalities themselves).
EXPERIMENT_FLAGS = (
    "dataset_config", "manual_dir", "data_dir", "split", "folds", "fold", "val_fraction",
    "preset", "image_size", "scan_impl", "d_state", "ssm_expand", "epochs",
    "max_steps_per_epoch", "batch_size", "eval_batch_size", "lr", "lr_schedule", "loss",
    "width_weight", "quality_target", "rank", "zoom", "seed", "num_workers", "iou_mode",
    "width_scale",
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hmt_jax.experiments",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("table", choices=tuple(TABLES))
    p.add_argument("--dataset", default="synthetic_grasp", choices=tuple(DATASET_DEFAULTS))
    p.add_argument("--modality", help="comma list of d,rgb,rgbd (default: the table's)")
    p.add_argument("--rows", help="comma list of row keys to run (default: all)")
    p.add_argument("--budget", type=float, default=1.0, help="scale the epochs (quick pass)")
    add_config_flags(
        p,
        EXPERIMENT_FLAGS,
        help={
            "dataset_config": "TFDS builder config (synthetic: light|heavy|...)",
            "data_dir": "built TFDS datasets (default: WORKDIR/tfds)",
            "epochs": "before --budget (default: the dataset's)",
        },
    )
    p.add_argument("--workdir", help="default: runs/experiments/DATASET[-CONFIG]")
    p.add_argument("--dry-run", action="store_true", help="print the runs, train nothing")
    cli.add_debug_flag(p)
    return p


def parse_args(argv=None):
    p = build_parser()
    args = vars(p.parse_args(argv))
    args.pop("debug")
    table, dataset, budget = args.pop("table"), args.pop("dataset"), args.pop("budget")
    max_steps = args.pop("max_steps_per_epoch")
    workdir = args.pop("workdir") or "runs/experiments/" + dataset + (
        f"-{args['dataset_config']}" if args["dataset_config"] else ""
    )
    dry_run = args.pop("dry_run")
    split_list = lambda v: [x.strip() for x in v.split(",") if x.strip()] if v else None  # noqa: E731
    modalities, rows = split_list(args.pop("modality")), split_list(args.pop("rows"))
    try:
        base = Config.for_dataset(dataset, **args)
        base = apply_budget(base, budget, max_steps)
        plan = make_plan(table, base, modalities=modalities, rows=rows, budget=budget)
    except ValueError as e:
        p.error(str(e))
    return plan, Path(workdir), dry_run


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["sim"]:  # simulation runs, not training runs: their own table
        from hmt_jax.experiments.sim_tables import main as sim_main

        return sim_main(argv[1:])
    plan, workdir, dry_run = parse_args(argv)
    command = "python -m hmt_jax.experiments " + shlex.join(argv)
    if dry_run:
        c = plan.runs[0].config
        steps = c.optim.max_steps_per_epoch or "all"
        print(f"{plan.table}: {len(plan.runs)} runs, {c.optim.epochs} epoch(s) x {steps} steps")
        for run in plan.runs:
            print(f"{run.row:>18} | {run.column:<8} -> {workdir / run.name}")
        return 0
    reports = run_plan(
        plan, workdir, on_report=lambda reps: write_table(plan, reps, workdir, command)
    )
    table = write_table(plan, reports, workdir, command)
    print(render_markdown(table))
    print(f"tables: {workdir / plan.table}.md, {workdir / plan.table}.json")
    return 0 if all(c["status"] == "done" for c in table["cells"]) else 1
