"""hmt_jax.config: Config refuses bad names when built, and its name lists are the only ones."""

from __future__ import annotations

import pytest

import train
from hmt_jax.config import (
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
        Config(**{field: "nonsense"})
    assert str(e.value) == f"{flag} 'nonsense': choose from {allowed}"
    with pytest.raises(ValueError, match=f"^{flag} 'nonsense': choose from"):
        Config.for_dataset("cornell", **{field: "nonsense"})


@pytest.mark.parametrize("field", ["preset", "scan_impl", "model"])
def test_every_listed_name_builds(field):
    allowed = {"preset": PRESETS, "scan_impl": SCAN_IMPLS, "model": MODELS}[field]
    for name in allowed:
        assert getattr(Config(**{field: name}), field) == name


@pytest.mark.parametrize("flag", ["--preset", "--scan-impl", "--model"])
def test_train_cli_offers_the_config_names(flag, capsys):
    with pytest.raises(SystemExit) as e:
        train.parse_args([flag, "nonsense"])
    assert e.value.code == 2
    assert f"argument {flag}: invalid choice: 'nonsense'" in capsys.readouterr().err


def test_the_image_size_follows_the_preset_unless_given():
    for name, size in PRESET_IMAGE_SIZE.items():
        assert Config(preset=name).image_size == size
    assert Config(preset="tiny", image_size=96).image_size == 96


def test_other_modules_use_the_config_lists():
    from hmt_jax.data import splits, transforms
    from hmt_jax.models.hmt import PRESETS as MODEL_PRESETS
    from hmt_jax.models.hmt import HMTConfig

    assert MODEL_PRESETS is PRESETS
    assert {n: HMTConfig.preset(n).image_size for n in PRESETS} == PRESET_IMAGE_SIZE
    assert transforms.MODALITIES is MODALITY_CHANNELS
    assert splits.SPLIT_KINDS is SPLITS


def test_the_width_scale_is_defined_once():
    from hmt_jax import grasp_jax
    from hmt_jax.data import pipeline, synthetic
    from hmt_jax.grasp import postprocess, targets

    assert Config().width_scale == WIDTH_SCALE == 150.0
    for module in (grasp_jax, postprocess, targets):
        assert module.WIDTH_SCALE is WIDTH_SCALE
    assert synthetic.MAX_OPENING_PX == WIDTH_SCALE
    assert pipeline.GraspTask.width_scale == WIDTH_SCALE
    assert set(pipeline.TASK_FIELDS) <= {f for f in Config.__dataclass_fields__}
