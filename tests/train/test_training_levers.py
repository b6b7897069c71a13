"""The training levers of the embedded default: the positive-pixel loss, the zoom and fresh-scene
options, their validation, and the diagnosis that explains a model's failures."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from hmt_jax.config import Config
from hmt_jax.evaluate.diagnose import (
    CAUSES,
    failure_cause,
    nearest_label_opening,
    opening_bands,
    positive_pixel_errors,
)
from hmt_jax.figures import curves_figure, learning_curve_figure
from hmt_jax.grasp.geometry import grasp_to_points
from hmt_jax.models.loss import grasp_loss, grasp_loss_terms

REPO = Path(__file__).resolve().parents[2]


def _smooth_l1(d):
    d = np.abs(d.astype(np.float64))
    return np.where(d < 1.0, 0.5 * d * d, d - 0.5)


def test_positive_weighting_adds_grasp_pixel_means():
    rng = np.random.default_rng(0)
    pred = rng.normal(0, 1.5, (2, 8, 8, 4)).astype(np.float32)
    target = rng.uniform(-1, 1, (2, 8, 8, 4)).astype(np.float32)
    pos = rng.random((2, 8, 8)) < 0.1
    target[..., 0] = pos
    mean = grasp_loss_terms(jnp.asarray(pred), jnp.asarray(target))
    terms = grasp_loss_terms(jnp.asarray(pred), jnp.asarray(target), "positive")
    assert list(terms) == ["pos", "cos", "sin", "width", "cos_pos", "sin_pos", "width_pos"]
    for name in mean:  # the four plain terms are unchanged
        np.testing.assert_allclose(float(terms[name]), float(mean[name]), rtol=1e-6)
    for i, name in ((1, "cos"), (2, "sin"), (3, "width")):
        want = _smooth_l1(pred[..., i] - target[..., i])[pos].mean()
        np.testing.assert_allclose(float(terms[f"{name}_pos"]), want, rtol=1e-5)
    total = float(grasp_loss(jnp.asarray(pred), jnp.asarray(target), "positive"))
    np.testing.assert_allclose(total, sum(float(v) for v in terms.values()), rtol=1e-6)


@pytest.mark.parametrize("weighting", ["mean", "positive"])
def test_width_weight_scales_only_the_width_terms(weighting):
    rng = np.random.default_rng(1)
    pred = jnp.asarray(rng.normal(0, 1, (2, 8, 8, 4)).astype(np.float32))
    target = rng.uniform(0, 1, (2, 8, 8, 4)).astype(np.float32)
    target[..., 0] = rng.random((2, 8, 8)) < 0.2
    terms = {k: float(v) for k, v in grasp_loss_terms(pred, jnp.asarray(target), weighting).items()}
    width = sum(v for k, v in terms.items() if k.startswith("width"))
    assert width > 0
    plain = float(grasp_loss(pred, jnp.asarray(target), weighting))
    weighted = float(grasp_loss(pred, jnp.asarray(target), weighting, width_weight=4.0))
    np.testing.assert_allclose(weighted, plain + 3.0 * width, rtol=1e-6)


def test_positive_weighting_counts_every_pixel_of_quality_above_zero():
    # The "opening" quality target draws grasps below 0.5 (wide openings): still grasp pixels.
    rng = np.random.default_rng(2)
    pred = rng.normal(0, 1, (1, 6, 6, 4)).astype(np.float32)
    target = rng.uniform(-1, 1, (1, 6, 6, 4)).astype(np.float32)
    q = np.zeros((1, 6, 6), np.float32)
    q[0, :2] = 0.2
    q[0, 2, :3] = 0.9
    target[..., 0] = q
    terms = grasp_loss_terms(jnp.asarray(pred), jnp.asarray(target), "positive")
    want = _smooth_l1(pred[..., 3] - target[..., 3])[q > 0].mean()
    np.testing.assert_allclose(float(terms["width_pos"]), want, rtol=1e-5)


def test_positive_weighting_without_grasp_pixels_is_the_plain_loss():
    pred = jnp.ones((1, 4, 4, 4))
    target = jnp.zeros((1, 4, 4, 4))
    terms = grasp_loss_terms(pred, target, "positive")
    assert all(float(terms[f"{n}_pos"]) == 0.0 for n in ("cos", "sin", "width"))
    with pytest.raises(ValueError, match="loss weighting 'focal'"):
        grasp_loss_terms(pred, target, "focal")


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(loss="focal"), "--loss 'focal'"),
        (dict(zoom=(0.0, 1.0)), "--zoom"),
        (dict(zoom=(1.0, 0.5)), "--zoom"),
        (dict(zoom=(0.5, 1.5)), "--zoom"),
        (dict(train_scenes=-1), "--train-scenes -1"),
        (dict(width_weight=0.0), "--width-weight 0.0"),
        (dict(quality_target="gaussian"), "--quality-target 'gaussian'"),
        (dict(rank="width"), "--rank 'width'"),
        (dict(dataset="cornell", train_scenes=10), "only for synthetic_grasp"),
    ],
)
def test_config_rejects_bad_lever_values(changes, message):
    with pytest.raises(ValueError, match=message):
        Config.create(**changes)


def test_zoom_is_stored_as_a_float_pair():
    assert Config.create(zoom=[1, 1]).data.zoom == (1.0, 1.0)


def _rect(row, col, angle, length, width):
    return grasp_to_points(np.array([row, col], float), angle, length, width)


def test_the_embedded_default_uses_the_levers_and_the_paper_protocols_do_not():
    from hmt_jax.config import EMBEDDED_HMT
    from hmt_jax.data.transforms import PROTOCOLS

    synthetic = Config.for_dataset("synthetic_grasp")
    assert synthetic.optim.loss == "positive" and synthetic.data.zoom == (1.0, 1.0)
    assert synthetic.optim.width_weight == 5.0 and synthetic.eval.rank == "slack"
    assert synthetic.data.quality_target == "binary"  # "opening" was measured and not kept
    assert (
        (synthetic.model.d_state, synthetic.model.ssm_expand)
        == (4, 1)
        == tuple(EMBEDDED_HMT.values())
    )
    assert Config.for_dataset("sim_grasp").model.d_state == 4  # trains like synthetic_grasp
    assert Config.for_dataset("sim_grasp").eval.rank == "quality"  # slack: measured on synthetic
    # the cheaper SSM belongs to the small HMT: other networks and presets keep their own
    for other in (dict(model="grconvnet"), dict(model="ggcnn2"), dict(preset="tiny")):
        cfg = Config.for_dataset("synthetic_grasp", **other)
        assert (cfg.model.d_state, cfg.model.ssm_expand) == (None, None), other
    assert Config.for_dataset("synthetic_grasp", d_state=16).model.d_state == 16  # a flag wins
    for name in ("cornell", "jacquard", "ocid_grasp"):
        paper = Config.for_dataset(name)
        # GR-ConvNet's loss and its loaders' zoom: the protocol's own range is used.
        assert (
            paper.optim.loss == "mean"
            and paper.data.zoom is None
            and paper.optim.width_weight == 1.0
        )
        assert paper.data.quality_target == "binary"  # the reference's 1 on grasp pixels
        assert paper.eval.rank == "quality"  # the reference's peaks of the quality map
        assert PROTOCOLS[name].zoom == (0.5, 1.0)
        assert (paper.model.d_state, paper.model.ssm_expand) == (None, None)  # the paper's SSM


def test_failure_causes_by_counterfactual_edits():
    gt = np.stack([_rect(50, 50, 0.0, 40, 20)])  # (1, 4, 2)
    det = np.array([50.0, 50.0, 0.0, 40.0, 20.0])
    assert failure_cause(det, gt) == "success"
    assert failure_cause(det + [0, 0, np.pi / 2, 0, 0], gt) == "angle off"
    assert failure_cause(det * [1, 1, 1, 4, 4], gt) == "opening off"
    both = np.array([50.0, 50.0, np.pi / 2, 160.0, 80.0])
    assert failure_cause(both, gt) == "angle and opening off"
    assert failure_cause(det + [0, 60, 0, 0, 0], gt) == "wrong location"
    assert failure_cause(det + [15, 0, 0, 0, 0], gt, on_object=False) == "wrong location"
    assert failure_cause(det + [15, 0, 0, 0, 0], gt) == "position offset"
    assert failure_cause(np.full(5, np.nan), gt) == "no detection"
    assert set(CAUSES) >= {"success", "no detection", "position offset"}


def test_positive_pixel_errors():
    target = np.zeros((1, 4, 4, 4), np.float32)
    target[0, :2, :, 0] = 1.0  # 8 grasp pixels at angle 0, opening 60 px
    target[0, :2, :, 1] = 1.0
    target[0, :2, :, 3] = 60.0 / 150.0
    angle = np.zeros((1, 4, 4), np.float32)
    angle[0, 0, :] = np.radians(45)  # half of them 45 degrees off
    width = np.full((1, 4, 4), 90.0, np.float32)
    e = positive_pixel_errors(angle, width, target)
    assert e["pixels"] == 8 and e["angle_within_30deg"] == 0.5
    np.testing.assert_allclose(e["opening_ratio_median"], 1.5, rtol=1e-6)
    assert positive_pixel_errors(angle, width, np.zeros_like(target)) == {"pixels": 0}


def test_curve_figures():
    metrics = [
        {"epoch": e, "train_loss": 1.0 / e, "val_accuracy": 0.1 * e, "train_pos": 0.5 / e}
        for e in range(1, 5)
    ]
    img = learning_curve_figure(metrics)
    assert img.shape == (260, 720, 3) and img.dtype == np.uint8
    assert (img != 255).any(axis=-1).mean() > 0.02  # something was drawn
    one = curves_figure([1], {"a": {"x": [0.5]}})  # a single round still draws
    assert one.shape == (260, 360, 3)


def test_every_lever_is_a_valid_config():
    from hmt_jax import levers

    for name in levers.LEVERS:
        cfg = levers.lever_config(name, 1)
        assert cfg.seed == 1 and cfg.data.dataset == "synthetic_grasp"
    with pytest.raises(ValueError, match="--levers 'nope'"):
        levers.lever_config("nope", 0)
    # the embedded default trains what the lever that decided it trained, validated alike
    lever = levers.lever_config("d4e1_b2x1600_ww5_slack", 0).to_dict()
    default = Config.for_dataset("synthetic_grasp").to_dict()
    differ = {k for k in default if default[k] != lever[k]}
    assert differ == set(), {k: (default[k], lever[k]) for k in differ}


def test_a_finished_lever_run_of_another_configuration_is_not_reused(tmp_path):
    """A lever edited after its run: the stored config.json differs, and the benchmark says
    which fields instead of reporting the old run as the new lever."""
    import json

    spec = importlib.util.spec_from_file_location(
        "train_levers", REPO / "benchmarks" / "train_levers.py"
    )
    levers = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(levers)
    run_dir = tmp_path / "reference-s0"
    run_dir.mkdir()
    cfg = levers.lever_config("reference", 0)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    (run_dir / "report.json").write_text(json.dumps({"accuracy": 0.4}))
    assert levers.run("reference", 0, tmp_path) == {"accuracy": 0.4}  # the same: reused
    edited = {**cfg.to_dict(), "lr": cfg.optim.lr * 2}
    (run_dir / "config.json").write_text(json.dumps(edited))
    with pytest.raises(ValueError, match="another configuration .*lr"):
        levers.run("reference", 0, tmp_path)


def test_failure_cause_judges_with_the_given_iou_threshold():
    gt = np.stack([_rect(50, 50, 0.0, 40, 20)])
    shifted = np.array([58.0, 50.0, 0.0, 40.0, 20.0])  # IoU 0.43 with the label
    assert failure_cause(shifted, gt) == "success"
    assert failure_cause(shifted, gt, threshold=0.6) == "position offset"


def test_top1_opening_bands():
    gt = np.stack([_rect(20, 20, 0.0, 30.0, 10.0), _rect(60, 60, 0.0, 90.0, 20.0)])
    assert nearest_label_opening(np.array([22.0, 18.0, 0, 40, 20]), gt) == pytest.approx(30.0)
    assert nearest_label_opening(np.array([58.0, 61.0, 0, 40, 20]), gt) == pytest.approx(90.0)
    assert np.isnan(nearest_label_opening(np.full(5, np.nan), gt))
    r = opening_bands([30.0, 50.0, 55.0, 90.0, np.nan], [True, True, False, False, False])
    assert r["median_px"] == pytest.approx(52.5)
    assert r["bands"]["0-40"] == {"count": 1, "accuracy": 1.0}
    assert r["bands"]["40-60"] == {"count": 2, "accuracy": 0.5}
    assert r["bands"]["60-80"] == {"count": 0, "accuracy": None}
    assert r["bands"][">= 80"] == {"count": 1, "accuracy": 0.0}
