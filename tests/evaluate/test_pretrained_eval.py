"""A weights file wherever our checkpoints go: the reference protocol end to end on real
Jacquard views (flags equal to the reference's), the default protocol, --width-scale,
fine-tuning with --init-weights, GraspPredictor.from_weights and export --weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
from flax import nnx

import evaluate
from hmt_jax.config import Config
from hmt_jax.data.jacquard_reference import list_views, load_view, reference_resize
from hmt_jax.models.grconvnet import GRConvNet, grconvnet_torch_state_dict
from hmt_jax.models.weights import WeightsFileError, read_weights, write_weights
from hmt_jax.testing import FIXTURES
from hmt_jax.tools import parity

FIXTURE = FIXTURES / "grconvnet_pretrained_0.npz"


@pytest.fixture(scope="module")
def fx():
    return parity.load_fixture(FIXTURE)


@pytest.fixture(scope="module")
def pretrained(fx, tmp_path_factory):
    """The authors' Cornell GR-ConvNet (the fixture's copy) as a weights file."""
    path = tmp_path_factory.mktemp("w") / "cornell.npz"
    return write_weights(path, fx.group("param"), {"architecture": fx.meta["architecture"]})


@pytest.fixture(scope="module")
def fixture_views(fx, jacquard_samples, tmp_path_factory):
    """A Jacquard folder of the fixture's three views (links to ../shared, nothing copied)."""
    root = tmp_path_factory.mktemp("jacquard")
    for name in fx.meta["views"]:
        obj = name.split("_", 1)[1]
        (root / obj).mkdir(exist_ok=True)
        for f in (jacquard_samples / "Samples" / obj).glob(f"{name}_*"):
            (root / obj / f.name).symlink_to(f)
    return root


@pytest.fixture(scope="module")
def smoke_dir(smoke_data_dir):
    return smoke_data_dir  # conftest.py


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory):
    """A random 4-channel GR-ConvNet of width 4 whose quality head reaches the 0.2 peak
    threshold (a random network's never does), as a weights file."""
    model = GRConvNet(4, 4, 0.1, rngs=nnx.Rngs(3))
    sd = grconvnet_torch_state_dict(model)
    sd["pos_output.weight"] = sd["pos_output.weight"] * 30
    sd["pos_output.bias"] = np.array([0.3], np.float32)
    meta = {"architecture": {"input_channels": 4, "channel_size": 4, "dropout": True, "prob": 0.1}}
    return write_weights(tmp_path_factory.mktemp("w") / "small.npz", sd, meta)


def test_reference_input_is_the_references_bit_for_bit(fx, fixture_views):
    files = {f.name[: -len("_grasps.txt")]: f for f in list_views(fixture_views)}
    for j, name in enumerate(fx.meta["views"]):
        v = load_view(files[name])
        np.testing.assert_array_equal(v["image"].transpose(2, 0, 1), fx[f"input/{j}/image"])
        np.testing.assert_array_equal(v["gt_points"], fx[f"input/{j}/gt_points"])
    depth_only = load_view(files[fx.meta["views"][0]], modality="d")["image"]
    np.testing.assert_array_equal(depth_only[..., 0], fx["input/0/image"][0])


def test_reference_resize_is_skimages():
    transform = pytest.importorskip("skimage.transform", reason="scikit-image not installed")
    rng = np.random.default_rng(0)
    cases = [
        (rng.integers(0, 256, (97, 61, 3), dtype=np.uint8), (23, 17)),  # shrink, anti-aliased
        (rng.normal(size=(64, 64)).astype(np.float32), (17, 29)),  # float32, mixed
        (rng.normal(size=(10, 12)).astype(np.float32), (23, 31)),  # enlarge: no smoothing
    ]
    for img, shape in cases:
        want = transform.resize(img, shape, preserve_range=True)
        got = reference_resize(img, shape)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_evaluate_reference_protocol_flags_equal_the_references(
    fx, pretrained, fixture_views, tmp_path, capsys
):
    out = tmp_path / "out"
    args = ["--weights", str(pretrained), "--model", "grconvnet", "--dataset", "jacquard"]
    args += ["--manual-dir", str(fixture_views), "--protocol", "reference", "--subset", "all"]
    assert evaluate.main([*args, "--out", str(out), "--figures", "1"]) == 0
    report = json.loads((out / "eval_report.json").read_text())
    assert report["count"] == 3 and report["protocol"]["name"] == "reference"
    assert len(report["figures"]) == 1 and (out / "grasp_000.png").stat().st_size > 1000
    assert report["protocol"]["width_scale"] == 150.0
    got = {r["name"]: r for r in report["per_image"]}
    assert sorted(got) == sorted(fx.meta["views"])
    for j, name in enumerate(fx.meta["views"]):
        assert got[name]["success"] == bool(fx[f"output/{j}/success"])
        assert got[name]["max_iou"] == float(fx[f"output/{j}/max_iou"])
        want = fx[f"output/{j}/grasp"]
        assert got[name]["grasp"][:2] == list(want[:2])
        np.testing.assert_allclose(got[name]["grasp"][2:], want[2:], rtol=1e-5)
    assert "all:" in capsys.readouterr().out


def test_reference_val_subset_is_the_references_split(fixture_views, jacquard_samples):
    from hmt_jax.data.jacquard_reference import ReferenceJacquard

    # The reference's evaluate.py default (--split 0.9, no shuffle): views floor(0.9 n) on,
    # in path order (object folder, then file).
    data = ReferenceJacquard(fixture_views, subset="val")
    assert list(data.indices) == [2] and data.names[2].endswith("b1f4459eae651d4a1e4a40c5ca6a557d")
    full = ReferenceJacquard(jacquard_samples, subset="val")
    assert list(full.indices) == list(range(43, 48)) and len(full.names) == 48


def test_reference_protocol_refuses_what_it_is_not(pretrained, tmp_path, capsys):
    base = ["--weights", str(pretrained), "--dataset", "jacquard", "--protocol", "reference"]
    base += ["--out", str(tmp_path / "o")]
    empty = tmp_path / "empty"
    empty.mkdir()
    for extra, message in [
        (["--manual-dir", str(empty)], f"{empty}: no Jacquard views"),
        (["--manual-dir", str(tmp_path / "nope")], "Jacquard folder not found"),
        (["--manual-dir", str(empty), "--num-grasps", "3"], "--num-grasps 3: the reference"),
        (["--manual-dir", str(empty), "--width-scale", "112"], "--width-scale 112.0"),
        (["--manual-dir", str(empty), "--rank", "slack"], "--rank slack: the reference"),
        ([], "give --manual-dir"),
    ]:
        with pytest.raises(SystemExit) as e:
            evaluate.main(base + extra)
        assert e.value.code == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--weights", str(pretrained), "--dataset", "jacquard"])  # no --out
    assert "--weights needs --out" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--workdir", str(tmp_path), "--protocol", "reference"])
    assert "apply to --weights" in capsys.readouterr().err


def test_default_protocol_subset_all_and_width_scale(small_weights, smoke_dir, tmp_path):
    from hmt_jax.evaluate.pretrained import evaluate_weights

    common = dict(
        dataset="synthetic_grasp", dataset_config="smoke", data_dir=str(smoke_dir), image_size=64
    )
    r = evaluate_weights(small_weights, subset="all", overrides=common, out_dir=tmp_path / "a")
    assert r["count"] == 48 and len(r["per_image"]) == 48
    assert r["protocol"] == {
        "name": "default",
        "num_grasps": 1,
        "iou_mode": "raster",
        "iou_threshold": 0.25,
        "angle_threshold_deg": 30,
        "width_scale": 150.0,
        "rank": "quality",  # a weights file ranks as its reference, even on synthetic_grasp
    }
    assert len({p["name"] for p in r["per_image"]}) == 48
    val = evaluate_weights(
        small_weights, overrides={**common, "width_scale": 75.0}, out_dir=tmp_path / "val"
    )
    assert val["count"] == 5 and val["protocol"]["width_scale"] == 75.0  # 10% of 48 scenes
    every = {p["name"]: p for p in r["per_image"]}
    found = [(every[b["name"]], b) for b in val["per_image"] if b["grasp"]]
    assert found  # the steepened quality head gives grasps
    for a, b in found:  # same peaks, openings and jaws scaled by 75 / 150
        assert a["grasp"][:3] == b["grasp"][:3]
        np.testing.assert_allclose(b["grasp"][3:], np.array(a["grasp"][3:]) / 2, rtol=1e-5)


def test_init_weights_fine_tunes_from_the_file(small_weights, smoke_dir, tmp_path, monkeypatch):
    import jax.numpy as jnp

    from hmt_jax.train import trainer
    from hmt_jax.train.checkpoints import load_model

    # The train step replaced by one that changes nothing (its compilation costs ~30 s on
    # two cores), so the run's checkpoint holds exactly the weights it started from.
    def still(graphdef, loss="mean", width_weight=1.0):
        return lambda state, batch: (state, {"loss": jnp.float32(0.5), "finite": jnp.bool_(True)})

    monkeypatch.setattr(trainer, "make_train_step", still)
    cfg = Config.for_dataset(
        "synthetic_grasp",
        dataset_config="smoke",
        data_dir=str(smoke_dir),
        model="grconvnet",
        preset="tiny",
        init_weights=str(small_weights),
        width_scale=112.0,
        epochs=1,
        max_steps_per_epoch=1,
        batch_size=4,
    )
    trainer.train_and_evaluate(cfg, tmp_path / "run")
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert (saved["channel_size"], saved["dropout"], saved["width_scale"]) == (4, 0.1, 112.0)
    assert saved["init_weights"] == str(small_weights.resolve())
    model, _ = load_model(tmp_path / "run" / "best")  # rebuilt from the config, no file
    sd = read_weights(small_weights).params
    np.testing.assert_array_equal(model.conv1.kernel[...], sd["conv1.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(model.res[4].bn2.var[...], sd["res5.bn2.running_var"])
    np.testing.assert_array_equal(model.heads.bias[1], sd["cos_output.bias"][0])
    with pytest.raises(WeightsFileError, match=r"--init-weights .*input channels.*--modality d"):
        trainer.train_and_evaluate(cfg.replace(modality="d"), tmp_path / "bad")
    with pytest.raises(WeightsFileError, match=r"channel size: the file has 4, the network 32"):
        trainer.train_and_evaluate(cfg.replace(channel_size=32), tmp_path / "bad")
    with pytest.raises(ValueError, match="--init-weights: apply to --model grconvnet only"):
        Config.create(init_weights=str(small_weights))


def test_predictor_and_export_from_weights(small_weights, tmp_path, capsys):
    from hmt_jax.deploy import export
    from hmt_jax.deploy.predictor import GraspPredictor

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (80, 96, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.7, (80, 96)).astype(np.float32)
    preds = {
        s: GraspPredictor.from_weights(small_weights, width_scale=s, num_grasps=2, image_size=64)
        for s in (150.0, 112.0)
    }
    g150, g112 = (p.predict(rgb=rgb, depth=depth) for p in preds.values())
    assert len(g150) >= 1 and preds[112.0].meta["width_scale"] == 112.0
    np.testing.assert_array_equal(g150.center, g112.center)
    np.testing.assert_allclose(g112.length, g150.length * 112 / 150, rtol=1e-5)
    out = tmp_path / "g.hmt"
    args = ["--weights", str(small_weights), "--width-scale", "112", "--out", str(out)]
    assert export.main([*args, "--platforms", "cpu"]) == 0
    assert "grconvnet" in capsys.readouterr().out
    call, meta = export.load_exported(out)
    assert meta["width_scale"] == 112.0 and meta["model"] == "grconvnet"
    assert meta["rank"] == "quality"  # a weights file ranks as its reference
    assert (meta["image_size"], meta["in_channels"]) == (224, 4)
    x = rng.normal(size=(1, 224, 224, 4)).astype(np.float32)
    y = call(x)
    assert y["width"].shape == (1, 224, 224) and np.isfinite(y["width"]).all()
