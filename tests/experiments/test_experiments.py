"""hmt_jax.experiments: table plans, rendering, reuse of finished runs, one tiny real table."""

from __future__ import annotations

import json

import pytest
from flax import nnx

from hmt_jax.config import Config
from hmt_jax.experiments import paper as ex
from hmt_jax.models.grconvnet import num_params
from hmt_jax.train.trainer import build_model


def _base(**kw):
    return Config.for_dataset("synthetic_grasp", preset="tiny", **kw)


def _report(acc, count=20, latency=2.0):
    return {
        "accuracy": acc,
        "correct": round(acc * count),
        "count": count,
        "latency_ms_per_image": latency,
        "best_val_accuracy": acc,
    }


# --------------------------------------------------------------------------- plans


def test_components_plan_is_the_papers_seven_subsets():
    plan = ex.make_plan("components", _base())
    assert [r.row for r in plan.runs] == [
        "cnn",
        "transformer",
        "mamba",
        "cnn+transformer",
        "transformer+mamba",
        "cnn+mamba",
        "all",
    ]
    flags = [
        (r.config.model.use_cnn, r.config.model.use_transformer, r.config.model.use_mamba)
        for r in plan.runs
    ]
    assert len(set(flags)) == 7 and (False, False, False) not in flags
    assert all(r.config.model.name == "hmt" and r.config.model.use_skips for r in plan.runs)
    assert all(r.config.model.modality == "rgbd" for r in plan.runs)  # the base's modality
    assert plan.runs[0].name == "hmt_tiny-rgbd-no_transformer-no_mamba"
    assert plan.runs[-1].name == "hmt_tiny-rgbd"


def test_skips_modalities_baselines_plans():
    skips = ex.make_plan("skips", _base())
    assert [(r.row, r.column, r.config.model.use_skips) for r in skips.runs] == [
        (m, col, col == "with") for m in ("d", "rgb", "rgbd") for col in ("with", "without")
    ]
    assert [r.config.model.in_channels for r in skips.runs] == [1, 1, 3, 3, 4, 4]
    assert skips.runs[1].name == "hmt_tiny-d-no_skips"

    mods = ex.make_plan("modalities", _base(), modalities=["rgbd", "d"])
    assert [r.config.model.modality for r in mods.runs] == ["d", "rgbd"]  # the paper's order

    base = ex.make_plan("baselines", _base(modality="rgb"))
    assert [(r.config.model.name, r.config.model.modality) for r in base.runs] == [
        ("ggcnn2", "rgb"),
        ("grconvnet", "rgb"),
        ("hmt", "rgb"),
    ]
    assert base.runs[1].name == "grconvnet_64px-rgb"  # tiny preset: 64 px inputs for all
    # The full HMT on RGB-D is the same run (same folder) in every table that has it.
    names = {
        t: {r.name for r in ex.make_plan(t, _base(), modalities=["rgbd"]).runs} for t in ex.TABLES
    }
    assert all("hmt_tiny-rgbd" in n for n in names.values())


def test_plan_options_and_errors():
    plan = ex.make_plan("components", _base(), rows=["all", "cnn"])
    assert [r.row for r in plan.runs] == ["cnn", "all"]
    cfg = ex.apply_budget(_base(epochs=10), 0.25, max_steps_per_epoch=7)
    assert (cfg.optim.epochs, cfg.optim.max_steps_per_epoch) == (2, 7)  # round(2.5) is 2 (banker's)
    assert ex.apply_budget(_base(epochs=10), 0.01).optim.epochs == 1  # never zero epochs
    with pytest.raises(ValueError, match="--rows"):
        ex.make_plan("components", _base(), rows=["cnn+skips"])
    with pytest.raises(ValueError, match="--modality 'depth'"):
        ex.make_plan("skips", _base(), modalities=["depth"])
    with pytest.raises(ValueError, match="--budget"):
        ex.apply_budget(_base(), 0.0)
    with pytest.raises(SystemExit):
        ex.parse_args(["nonsense"])


def test_ablation_switches_reach_the_model():
    # Config -> build_model -> HMTConfig: each switch removes parameters.
    full = build_model(_base(), rngs=nnx.Rngs(0))
    assert full.config.use_skips and full.config.use_cnn
    n_full = num_params(full)
    for flag in ("use_cnn", "use_transformer", "use_mamba", "use_skips"):
        model = build_model(_base(**{flag: False}), rngs=nnx.Rngs(0))
        assert getattr(model.config, flag) is False
        assert num_params(model) < n_full, flag
    with pytest.raises(ValueError, match="--no-skips: ablations apply to --model hmt only"):
        _base(model="grconvnet", use_skips=False)
    with pytest.raises(ValueError, match="keep at least one"):
        _base(use_cnn=False, use_transformer=False, use_mamba=False)


def test_ssm_sizes_reach_the_model_and_the_checkpoint_restore():
    from hmt_jax.train.checkpoints import NETWORK_FIELDS

    full = build_model(_base(), rngs=nnx.Rngs(0))
    model = build_model(_base(d_state=2, ssm_expand=1), rngs=nnx.Rngs(0))
    assert (model.config.d_state, model.config.ssm_expand) == (2, 1)
    assert (full.config.d_state, full.config.ssm_expand) == (4, 2)  # the tiny preset's
    assert num_params(model) < num_params(full)
    # a checkpoint is rebuilt with its own sizes, not the evaluating config's
    assert {"d_state", "ssm_expand"} <= set(NETWORK_FIELDS)
    for f in ("d_state", "ssm_expand"):
        flag = "--" + f.replace("_", "-")
        with pytest.raises(ValueError, match=f"{flag}: applies to --model hmt only"):
            _base(model="ggcnn2", **{f: 2})  # a flag given with another network
        # a config that carries them becomes a baseline's without them
        hmt = Config.for_dataset("synthetic_grasp")
        assert hmt.get(f) is not None and hmt.replace(model="ggcnn2").get(f) is None
        with pytest.raises(ValueError, match=f"{flag} 0: must be >= 1"):
            _base(**{f: 0})


def test_train_cli_ablation_flags():
    import train

    cfg, _ = train.parse_args(["--no-transformer", "--no-skips"])
    assert (
        cfg.model.use_cnn,
        cfg.model.use_transformer,
        cfg.model.use_mamba,
        cfg.model.use_skips,
    ) == (
        True,
        False,
        True,
        False,
    )
    cfg, _ = train.parse_args([])
    assert cfg.model.use_cnn and cfg.model.use_skips
    assert (cfg.model.d_state, cfg.model.ssm_expand) == (4, 1)  # the embedded default's small HMT
    cfg, _ = train.parse_args(["--d-state", "16", "--ssm-expand", "2"])
    assert (cfg.model.d_state, cfg.model.ssm_expand) == (16, 2)


# --------------------------------------------------------------------------- rendering


def test_components_markdown_and_json_with_paper_column():
    plan = ex.make_plan(
        "components", Config.for_dataset("ocid_grasp", preset="tiny", modality="rgb")
    )
    accs = [0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.755]
    reports = {r.name: _report(a) for r, a in zip(plan.runs, accs, strict=True)}
    del reports[plan.runs[2].name]  # a run not finished yet
    table = ex.table_json(plan, reports, command="python -m hmt_jax.experiments components")
    json.dumps(table)  # serialisable
    assert [c["status"] for c in table["cells"]].count("pending") == 1
    assert table["cells"][0]["accuracy"] == 0.10 and table["cells"][0]["count"] == 20
    assert table["cells"][-1]["paper_accuracy_pct"] == 76.5
    md = ex.render_markdown(table)
    lines = md.splitlines()
    assert "| CNN | Transformer | Mamba | Accuracy (%) | Accuracy (%), paper |" in lines
    assert "| ✓ |  |  | 10.00 | 73.9 |" in lines
    assert "|  |  | ✓ | pending | 74.1 |" in lines
    assert "| ✓ | ✓ | ✓ | 75.50 | 76.5 |" in lines
    assert "python -m hmt_jax.experiments components" in lines
    assert "ocid_grasp, image-wise split" in md


def test_skips_markdown_folds_and_failures():
    plan = ex.make_plan("skips", _base(folds=2))
    fold = [_report(0.5, 10, 1.0), _report(0.7, 10, 3.0)]
    reports = {}
    for i, r in enumerate(plan.runs):
        reports[r.name] = {
            "per_fold": fold,
            "folds": 2,
            "accuracy_mean": 0.6 + i / 100,
            "accuracy_std": 0.1414,
            "correct": 12,
            "count": 20,
        }
    reports[plan.runs[-1].name] = {"error": "20 consecutive non-finite losses"}
    table = ex.table_json(plan, reports)
    cell = table["cells"][0]
    assert (cell["folds"], cell["latency_ms_per_image"], cell["best_val_accuracy"]) == (2, 2.0, 0.6)
    lines = ex.render_markdown(table).splitlines()
    assert "| Modality \\ Connections | With skip-connections | Without skip-connections |" in lines
    assert "| D (%) | 60.00 ± 14.14 | 61.00 ± 14.14 |" in lines
    assert "| RGB-D (%) | 64.00 ± 14.14 | failed |" in lines
    assert "2-fold" in lines[2] and "(mean ± std over folds)" in lines[2]


def test_baselines_markdown_long_layout():
    plan = ex.make_plan(
        "baselines", Config.for_dataset("jacquard", preset="small"), modalities=["rgbd", "d"]
    )
    reports = {
        r.name: _report(0.25 * (i + 1) / 2, latency=i + 0.5) for i, r in enumerate(plan.runs)
    }
    lines = ex.render_markdown(ex.table_json(plan, reports)).splitlines()
    assert "| Method | Input | Accuracy (%) | Paper (%) | Time (ms) |" in lines
    rows = [line for line in lines if line.startswith("| GG") or line.startswith("| GR")]
    assert rows == [
        "| GG-CNN2 | D | 12.50 | - | 0.5 |",
        "| GG-CNN2 | RGB-D | 25.00 | 88.3 | 1.5 |",
        "| GR-ConvNet | D | 37.50 | - | 2.5 |",
        "| GR-ConvNet | RGB-D | 50.00 | 91.0 | 3.5 |",
    ]
    assert "| HMT-Grasp (small) | RGB-D | 75.00 | 93.3 | 5.5 |" in lines
    # No paper numbers for the synthetic data: no paper column.
    plan = ex.make_plan("baselines", _base())
    md = ex.render_markdown(ex.table_json(plan, {r.name: _report(0.5) for r in plan.runs}))
    assert "| Method | Input | Accuracy (%) | Time (ms) |" in md.splitlines()
    assert "| GR-ConvNet | RGB-D | 50.00 | 2.0 |" in md.splitlines()
    assert "HMT preset tiny, 64 px" in md  # the preset's own SSM: nothing to say
    # the embedded default's small HMT: its SSM sizes are in the settings line
    plan = ex.make_plan("baselines", Config.for_dataset("synthetic_grasp"))
    md = ex.render_markdown(ex.table_json(plan, {r.name: _report(0.5) for r in plan.runs}))
    assert "HMT preset small (d_state 4, ssm_expand 1), 224 px" in md


# --------------------------------------------------------------------------- running


def test_finished_runs_are_reused_and_conflicts_stop_early(tmp_path):
    plan = ex.make_plan("modalities", _base(epochs=1))
    calls = []

    def fake_runner(config, run_dir):
        calls.append(run_dir.name)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(config.to_dict()))
        if config.model.modality == "rgb" and len(calls) == 2:
            raise KeyboardInterrupt  # interrupted mid-table: rgb has no report.json
        report = _report(0.5)
        (run_dir / "report.json").write_text(json.dumps(report))
        return report

    partial = []
    with pytest.raises(KeyboardInterrupt):
        ex.run_plan(plan, tmp_path, runner=fake_runner, on_report=lambda r: partial.append(r))
    assert calls == ["hmt_tiny-d", "hmt_tiny-rgb"] and list(partial[-1]) == ["hmt_tiny-d"]
    reports = ex.run_plan(plan, tmp_path, runner=fake_runner)
    # d reused; rgb (interrupted) and rgbd run.
    assert calls == ["hmt_tiny-d", "hmt_tiny-rgb", "hmt_tiny-rgb", "hmt_tiny-rgbd"]
    assert sorted(reports) == ["hmt_tiny-d", "hmt_tiny-rgb", "hmt_tiny-rgbd"]
    ex.run_plan(plan, tmp_path, runner=fake_runner)
    assert len(calls) == 4  # all reused
    # Another budget in the same folder: refused before anything runs.
    other = ex.make_plan("modalities", _base(epochs=3))
    with pytest.raises(ex.RunConflictError, match="epochs: 1 there, 3 here"):
        ex.run_plan(other, tmp_path, runner=fake_runner)
    assert len(calls) == 4


def test_nonfinite_run_is_reported_and_others_continue(tmp_path):
    from hmt_jax.train.trainer import NonFiniteLossError

    plan = ex.make_plan("baselines", _base())

    def runner(config, run_dir):
        if config.model.name == "grconvnet":
            raise NonFiniteLossError("20 consecutive non-finite losses")
        return _report(0.5)

    reports = ex.run_plan(plan, tmp_path, runner=runner)
    table = ex.table_json(plan, reports)
    assert [c["status"] for c in table["cells"]] == ["done", "failed", "done"]


def test_two_row_table_end_to_end(tmp_path, capsys):
    # Real training + evaluation of a 2-row table through the CLI: CNN only (an ablation that
    # compiles in seconds) and the full tiny HMT with test_train's shapes (batch 4, eval batch
    # 8, RGB-D, fused scan), so the persistent compile cache serves both files one compile.
    from hmt_jax.data import prepare

    data_dir = tmp_path / "tfds"
    prepare("synthetic_grasp", data_dir, None, "smoke")
    workdir = tmp_path / "exp"
    argv = ["components", "--rows", "cnn,all", "--dataset-config", "smoke", "--preset", "tiny"]
    argv += ["--epochs", "1", "--max-steps-per-epoch", "2", "--batch-size", "4"]
    argv += ["--val-fraction", "0.25", "--scan-impl", "fused", "--data-dir", str(data_dir)]
    argv += ["--workdir", str(workdir)]
    assert ex.main(argv) == 0
    table = json.loads((workdir / "components.json").read_text())
    assert [(c["row"], c["status"]) for c in table["cells"]] == [("cnn", "done"), ("all", "done")]
    assert all(c["count"] == 12 for c in table["cells"])  # 25% of the 48 smoke scenes
    assert all(0.0 <= c["accuracy"] <= 1.0 for c in table["cells"])
    cnn_dir = workdir / "hmt_tiny-rgbd-no_transformer-no_mamba"
    saved = json.loads((cnn_dir / "config.json").read_text())
    assert (saved["use_cnn"], saved["use_transformer"], saved["use_mamba"]) == (True, False, False)
    assert [
        json.loads(x)["step"] for x in (cnn_dir / "metrics.jsonl").read_text().splitlines()
    ] == [2]
    md = (workdir / "components.md").read_text()
    assert md in capsys.readouterr().out
    assert "| CNN | Transformer | Mamba | Accuracy (%) |" in md
    assert "python -m hmt_jax.experiments components --rows cnn,all" in md
    # Rerun: both reports reused, nothing retrained, the same table.
    report = workdir / "hmt_tiny-rgbd" / "report.json"
    mtime = report.stat().st_mtime_ns
    assert ex.main(argv) == 0
    assert report.stat().st_mtime_ns == mtime
    assert (workdir / "components.md").read_text() == md


def test_cli_loss_and_zoom_flags_reach_the_plan(tmp_path, monkeypatch):
    # The embedded default's loss, width weight and zoom are ours: the flags that restore the
    # paper's (or an older default's) reach every run of a table.
    seen = {}
    real = ex.make_plan

    def spy(table, base, **kw):
        seen["base"] = base
        return real(table, base, **kw)

    monkeypatch.setattr(ex, "make_plan", spy)
    argv = ["baselines", "--loss", "mean", "--width-weight", "1", "--zoom", "0.5", "1"]
    assert ex.main([*argv, "--dry-run", "--workdir", str(tmp_path)]) == 0
    base = seen["base"]
    assert (base.optim.loss, base.optim.width_weight, base.data.zoom) == ("mean", 1.0, (0.5, 1.0))
    default = Config.for_dataset("synthetic_grasp")
    assert (default.optim.loss, default.optim.width_weight, default.data.zoom) == (
        "positive",
        5.0,
        (1.0, 1.0),
    )
