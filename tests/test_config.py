"""hmt_jax.config: Config refuses bad names when built, and its name lists are the only ones."""

from __future__ import annotations

import dataclasses

import pytest

import train
from hmt_jax.config import (
    FIELDS,
    MODALITY_CHANNELS,
    MODELS,
    PRESET_IMAGE_SIZE,
    PRESETS,
    SCAN_IMPLS,
    SPLITS,
    WIDTH_SCALE,
    Config,
)


@pytest.mark.parametrize(
    "field, allowed", [("preset", PRESETS), ("scan_impl", SCAN_IMPLS), ("model", MODELS)]
)
def test_a_bad_name_is_a_value_error_naming_the_argument(field, allowed):
    flag = "--" + field.replace("_", "-")
    with pytest.raises(ValueError) as e:
        Config.create(**{field: "nonsense"})
    assert str(e.value) == f"{flag} 'nonsense': choose from {allowed}"
    with pytest.raises(ValueError, match=f"^{flag} 'nonsense': choose from"):
        Config.for_dataset("cornell", **{field: "nonsense"})


@pytest.mark.parametrize("field", ["preset", "scan_impl", "model"])
def test_every_listed_name_builds(field):
    allowed = {"preset": PRESETS, "scan_impl": SCAN_IMPLS, "model": MODELS}[field]
    for name in allowed:
        assert Config.create(**{field: name}).get(field) == name


@pytest.mark.parametrize("flag", ["--preset", "--scan-impl", "--model"])
def test_train_cli_offers_the_config_names(flag, capsys):
    with pytest.raises(SystemExit) as e:
        train.parse_args([flag, "nonsense"])
    assert e.value.code == 2
    assert f"argument {flag}: invalid choice: 'nonsense'" in capsys.readouterr().err


def test_the_image_size_follows_the_preset_unless_given():
    for name, size in PRESET_IMAGE_SIZE.items():
        assert Config.create(preset=name).model.image_size == size
    assert Config.create(preset="tiny", image_size=96).model.image_size == 96


def test_other_modules_use_the_config_lists():
    from hmt_jax.data import splits, transforms
    from hmt_jax.models.hmt import PRESETS as MODEL_PRESETS
    from hmt_jax.models.hmt import HMTConfig

    assert MODEL_PRESETS is PRESETS
    assert {n: HMTConfig.preset(n).image_size for n in PRESETS} == PRESET_IMAGE_SIZE
    assert transforms.MODALITIES is MODALITY_CHANNELS
    assert splits.SPLIT_KINDS is SPLITS


def test_the_width_scale_is_defined_once():
    from hmt_jax.data import pipeline, synthetic
    from hmt_jax.grasp import decode_jax, decode_reference, targets

    assert Config.create().data.width_scale == WIDTH_SCALE == 150.0
    for module in (decode_jax, decode_reference, targets):
        assert module.WIDTH_SCALE is WIDTH_SCALE
    assert synthetic.MAX_OPENING_PX == WIDTH_SCALE
    assert pipeline.GraspTask.width_scale == WIDTH_SCALE
    assert set(pipeline.TASK_FIELDS) <= set(FIELDS)


def _flag_actions(parser, dests):
    """dest -> what makes the flag: option strings, type, choices, nargs, const, help."""
    return {
        a.dest: (tuple(a.option_strings), a.type, a.choices, a.nargs, a.const, a.help)
        for a in parser._actions
        if a.dest in dests
    }


def _command_lines():
    import evaluate
    from hmt_jax.experiments import paper

    return {
        "train.py": (train.build_parser(), train.TRAIN_FLAGS),
        "evaluate.py": (evaluate.build_parser(), evaluate.EVAL_FLAGS),
        "experiments": (paper.build_parser(), paper.EXPERIMENT_FLAGS),
    }


@pytest.mark.parametrize("command", ["train.py", "evaluate.py", "experiments"])
def test_every_config_flag_of_a_command_line_comes_from_the_config(command):
    """Each command line's flags that set a Config field are the ones add_config_flags makes
    (type, choices, nargs and help written once, in hmt_jax.config), and no other flag sets a
    Config field by hand (--dataset aside: it picks the dataset's defaults first)."""
    import argparse

    from hmt_jax.config import add_config_flags

    parser, fields = _command_lines()[command]
    reference = argparse.ArgumentParser(add_help=False)
    add_config_flags(reference, fields)
    want = _flag_actions(reference, set(fields))
    got = _flag_actions(parser, set(fields))
    assert set(got) == set(fields)
    # help may be the command's own wording; everything else is the config's
    assert {k: v[:5] for k, v in got.items()} == {k: v[:5] for k, v in want.items()}
    by_hand = {a.dest for a in parser._actions if a.dest in FIELDS} - set(fields)
    # evaluate's --model names the network a --weights file holds; experiments' --modality
    # is a comma list of the table's columns
    own = {"train.py": set(), "evaluate.py": {"model"}, "experiments": {"modality"}}[command]
    assert by_hand == {"dataset"} | own


def test_experiments_takes_the_flags_it_had_drifted_from():
    """--d-state, --ssm-expand, --iou-mode and --width-scale reach every run's Config, and
    --scan-impl is checked against the implementations like train.py's."""
    from hmt_jax.experiments import paper

    plan, _, _ = paper.parse_args(
        ["components", "--d-state", "4", "--ssm-expand", "1", "--iou-mode", "polygon",
         "--width-scale", "112", "--dry-run"]
    )  # fmt: skip
    for run in plan.runs:
        c = run.config
        assert (c.model.d_state, c.model.ssm_expand, c.eval.iou_mode, c.data.width_scale) == (
            4,
            1,
            "polygon",
            112.0,
        )
    with pytest.raises(SystemExit) as e:
        paper.parse_args(["components", "--scan-impl", "nonsense"])
    assert e.value.code == 2


def test_add_config_flags_refuses_a_name_that_is_not_a_field():
    import argparse

    from hmt_jax.config import add_config_flags

    with pytest.raises(ValueError, match="'learning_rate' is not a Config field"):
        add_config_flags(argparse.ArgumentParser(), ["learning_rate"])


def test_the_parts_hold_each_setting_once_and_speak_the_flat_names():
    c = Config.for_dataset("synthetic_grasp", lr=2e-3, rank="quality", zoom=(0.5, 1.0), seed=3)
    assert (c.optim.lr, c.model.name, c.eval.rank, c.data.zoom, c.seed) == (
        2e-3, "hmt", "quality", (0.5, 1.0), 3,
    )  # fmt: skip
    assert set(c.to_dict()) == set(FIELDS)  # one flat name per setting, config.json's keys
    assert Config.create(**c.to_dict()) == c
    assert c.replace(model="ggcnn2").model.name == "ggcnn2"
    assert c.replace(model="ggcnn2").model.d_state is None  # the HMT's SSM does not carry over
    assert c.get("lr") == 2e-3 and c.get("model") == "hmt"
    with pytest.raises(TypeError, match=r"unknown settings \['learning_rate'\]"):
        Config.create(learning_rate=1e-3)


def test_the_hand_kept_lists_are_read_off_the_parts():
    from hmt_jax.config import ABLATIONS, NETWORK_FIELDS, RESUMABLE_FIELDS, SSM_FIELDS, ModelConfig

    model_part = {f.name for f in dataclasses.fields(ModelConfig)}
    assert set(NETWORK_FIELDS) == (model_part - {"name", "scan_impl"}) | {"model"}
    assert ABLATIONS == ("use_cnn", "use_transformer", "use_mamba", "use_skips")
    assert SSM_FIELDS == ("d_state", "ssm_expand")
    assert set(RESUMABLE_FIELDS) == {
        "data_dir", "manual_dir", "num_workers", "fold", "checkpoint_every_steps",
        "keep_checkpoints", "eval_batch_size",
    }  # fmt: skip


def test_the_hmt_config_comes_from_the_model_part():
    from hmt_jax.models.hmt import HMTConfig

    part = Config.create(preset="tiny", d_state=2, use_skips=False, modality="d").model
    h = HMTConfig.from_config(part)
    assert (h.d_state, h.ssm_expand, h.use_skips, h.use_cnn) == (2, 2, False, True)
    assert (h.in_channels, h.image_size, h.base_width) == (1, 64, 16)  # the tiny preset's
