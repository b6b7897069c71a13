"""The main job end to end on the tiny preset: train, resume, evaluate, export, predict.

All runs use the 48-scene ``smoke`` config of the synthetic dataset, built once per session.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from hmt_jax.config import Config
from hmt_jax.testing import needs_cxx, train_with_signal, two_cpu_devices_env

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def data_dir(smoke_data_dir):
    return smoke_data_dir  # conftest.py


def _config(data_dir, **kw):
    base = dict(
        dataset_config="smoke",
        data_dir=str(data_dir),
        preset="tiny",
        epochs=2,
        batch_size=4,
        eval_batch_size=8,
        max_steps_per_epoch=3,
        val_fraction=0.25,
        scan_impl="fused",
    )
    base.update(kw)
    return Config.for_dataset("synthetic_grasp", **base)


def _final_params(workdir: Path):
    mgr = ocp.CheckpointManager((workdir / "checkpoints").absolute())
    step = mgr.latest_step()
    restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    return step, restored["state"]


def _np(x):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def _run_cli(args, check=True):
    proc = subprocess.run(
        [sys.executable, str(REPO / "train.py"), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"train.py failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def test_train_resume_evaluate_export_predict(data_dir, tmp_path):
    from hmt_jax.deploy.export import export_model, inference_fn, load_exported
    from hmt_jax.deploy.predictor import GraspPredictor
    from hmt_jax.evaluate.trained import evaluate
    from hmt_jax.train.checkpoints import load_model
    from hmt_jax.train.trainer import train_and_evaluate

    cfg = _config(data_dir, rank="slack")  # a ranking of its own, to follow it everywhere
    workdir = tmp_path / "run"
    report = train_and_evaluate(cfg, workdir)
    assert report["count"] == 12
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]
    assert all(np.isfinite(json.loads(x)["train_loss"]) for x in lines)
    assert list((workdir / "tb").glob("events.out.tfevents.*"))
    assert (workdir / "best").is_dir()
    step, params = _final_params(workdir)
    assert step == 6

    # The same command again resumes at the end: no step is repeated, nothing changes.
    again = train_and_evaluate(cfg, workdir)
    assert len((workdir / "metrics.jsonl").read_text().splitlines()) == 2
    assert again["step"] == 6
    assert _final_params(workdir)[0] == 6

    ev = evaluate(workdir, figures=2, out_dir=tmp_path / "eval")
    assert ev["count"] == 12 and ev["folds"] == 1
    # evaluate.py re-scores the best checkpoint on the same split: the training's own figure.
    assert ev["per_fold"][0]["accuracy"] == report["best_val_accuracy"]
    assert ev["latency"]["median_ms"] > 0 and ev["latency"]["device"].startswith("cpu")
    assert len(ev["figures"]) == 2 and all(Path(p).stat().st_size > 1000 for p in ev["figures"])
    saved = json.loads((tmp_path / "eval" / "eval_report.json").read_text())
    assert saved["count"] == 12 and saved["protocol"]["rank"] == "slack"  # the run's ranking
    # The reference's ranking on the same run: the same images, scored by another peak order.
    ref = evaluate(workdir, overrides={"rank": "quality"}, out_dir=tmp_path / "eval_quality")
    assert ref["count"] == 12 and ref["protocol"]["rank"] == "quality"

    model, mcfg = load_model(workdir / "best")
    out_path = export_model(model, mcfg, tmp_path / "model.hmt", num_grasps=3, platforms=("cpu",))
    call, meta = load_exported(out_path)
    assert meta["image_size"] == 64 and meta["in_channels"] == 4 and meta["rank"] == "slack"
    x = jax.random.normal(jax.random.key(0), (3, 64, 64, 4))
    live_fn = jax.jit(inference_fn(model, 3, rank=mcfg.eval.rank))
    live = live_fn(x)
    got = call(np.asarray(x))
    # Same program, same device: the deserialized export computes what the live model does.
    for k in ("q", "angle", "width"):
        np.testing.assert_allclose(got[k], np.asarray(live[k]), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.isnan(got["grasps"]), np.isnan(np.asarray(live["grasps"])))
    with pytest.raises(ValueError, match=r"image must be \(B, 64, 64, 4\)"):
        call(np.zeros((1, 32, 32, 4), np.float32))

    predictor = GraspPredictor.from_export(out_path)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = 0.7 + 0.01 * rng.standard_normal((120, 160)).astype(np.float32)
    g = predictor.predict(rgb=rgb, depth=depth)
    # The export's maps, through the predictor's crop and resize, are the live model's on the
    # same network input (where the grasps land in the image: test_predict.py).
    x_net, _ = predictor.preprocess(rgb, depth)
    # The same compiled program as above (batch 3), the predictor's input in every slot.
    live_q = np.asarray(live_fn(np.repeat(np.asarray(x_net), 3, axis=0))["q"][0])
    np.testing.assert_allclose(g.maps["q"], live_q, rtol=1e-5, atol=1e-6)
    assert len(g) <= 3 and g.image_shape == (120, 160)


def test_sigkill_mid_epoch_then_resume_equals_uninterrupted(data_dir, tmp_path):
    # GG-CNN2 (BatchNorm): the resume is the loop's; its step compiles in seconds in each of
    # the three processes where the tiny HMT's takes tens.
    args = [
        "--dataset-config",
        "smoke",
        "--data-dir",
        str(data_dir),
        "--model",
        "ggcnn2",
        "--preset",
        "tiny",
        "--epochs",
        "2",
        "--batch-size",
        "4",
        "--max-steps-per-epoch",
        "3",
        "--checkpoint-every-steps",
        "2",
    ]
    killed = tmp_path / "killed"
    proc = train_with_signal([*args, "--workdir", killed], at=2, how="SIGKILL")
    assert proc.returncode == -9, proc.stderr[-2000:]  # SIGKILL, no cleanup ran
    assert _final_params(killed)[0] == 2  # the mid-epoch checkpoint (epoch 1 has 3 steps)
    resumed = _run_cli([*args, "--workdir", str(killed)])
    assert "resumed from step 2" in resumed.stderr
    straight = tmp_path / "straight"
    _run_cli([*args, "--workdir", str(straight)])
    step_a, a = _final_params(killed)
    step_b, b = _final_params(straight)
    assert step_a == step_b == 6
    # The same metrics rows: epoch 1's loss averages its 3 steps, not the one after the
    # resume (the epoch's sums travel in the checkpoint). Throughput is the machine's.
    rows = [
        [{k: v for k, v in json.loads(x).items() if k != "images_per_s"} for x in lines]
        for lines in ((d / "metrics.jsonl").read_text().splitlines() for d in (killed, straight))
    ]
    assert rows[0] == rows[1] and len(rows[0]) == 2
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b) > 10
    for x, y in zip(leaves_a, leaves_b, strict=True):
        # Same program on the same data in the same order: bit-identical on CPU.
        np.testing.assert_array_equal(_np(x), _np(y))


TWO_DEVICE_SCRIPT = r"""
import sys
import jax, jax.numpy as jnp, numpy as np, optax
from flax import nnx
from hmt_jax import parallel
from hmt_jax.config import Config
from hmt_jax.train.trainer import build_model, build_optimizer, make_train_step
assert jax.device_count() == 2, jax.devices()
cfg = Config.create(preset="tiny", batch_size=4, scan_impl=sys.argv[1])
rng = np.random.default_rng(0)
batches = [{"image": rng.standard_normal((4, 64, 64, 4)).astype(np.float32),
            "target": rng.uniform(-1, 1, (4, 64, 64, 4)).astype(np.float32)} for _ in range(2)]

def run(n, make_opt):
    mesh = parallel.make_mesh(jax.devices()[:n])
    model = build_model(cfg, rngs=nnx.Rngs(0))
    p0 = [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]
    graphdef, state = nnx.split((model, make_opt(model)))
    state = parallel.replicate(state, mesh)
    step = jax.jit(make_train_step(graphdef))
    losses = []
    for b in batches:
        state, out = step(state, parallel.shard_batch(b, mesh))
        losses.append(float(out["loss"]))
    merged = nnx.merge(graphdef, state)[0]
    stats = [np.asarray(x) for x in jax.tree.leaves(nnx.state(merged, nnx.BatchStat))]
    params = [np.asarray(x) for x in jax.tree.leaves(nnx.state(merged, nnx.Param))]
    return np.array(losses), [p - q for p, q in zip(params, p0)], stats

def worst(a, b):
    # Largest difference relative to the largest value over all leaves: a leaf-wise scale is
    # meaningless for biases feeding a BatchNorm, whose exact gradient (and update) is zero.
    scale = max(float(np.max(np.abs(x))) for x in a)
    return max(float(np.max(np.abs(x - y))) for x, y in zip(a, b)) / scale

# Plain SGD: the parameter updates are linear in the gradients, which agree between the
# sharded and the single-device program to float32 reduction-order noise: 1.7e-5 and 1.4e-5
# of the largest update after one and two steps (measured). Two steps, not more: by the
# third, train-mode BatchNorm over the tiny preset's 2x2 stage-4 maps amplifies that noise
# chaotically (1.7e-3, equally with the reference scan), which says nothing about sharding.
# Adam would not do: its first update is lr * sign(g) elementwise, so parameters
# whose exact gradient is zero move by +-lr on rounding noise in either run.
sgd = lambda m: nnx.Optimizer(m, optax.sgd(1e-2), wrt=nnx.Param)  # noqa: E731
(l1, d1, s1), (l2, d2, s2) = run(1, sgd), run(2, sgd)
print("sgd losses", l1, l2, "updates", worst(d1, d2), "bn", worst(s1, s2))
np.testing.assert_allclose(l1, l2, rtol=1e-5)
# BatchNorm running statistics: global-batch statistics on both meshes (per-device
# statistics over half the batch would differ at the 1e-1 level).
assert worst(s1, s2) < 1e-4, ("BatchNorm statistics differ", worst(s1, s2))
assert worst(d1, d2) < 1e-4, ("parameter updates differ", worst(d1, d2))
print("OK")
"""


# The C++ kernel runs per batch shard (custom_partitioning); the plain-XLA scans' data
# parallelism is tests/train/test_multihost.py's (two processes against one with two devices).
@needs_cxx
@pytest.mark.parametrize("scan_impl", ["native"])
def test_two_devices_equal_one_device(scan_impl):
    env = two_cpu_devices_env()
    proc = subprocess.run(
        [sys.executable, "-c", TWO_DEVICE_SCRIPT, scan_impl],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stdout + proc.stderr[-3000:]


class _NaNTask:
    """A task whose training images are NaN: every step is non-finite."""

    train_size, val_size = 8, 4
    split_report: dict = {}

    def train_iterator(self, num_epochs=None, seed=0):
        class It:
            def __next__(self):
                return {
                    "image": np.full((4, 64, 64, 4), np.nan, np.float32),
                    "target": np.zeros((4, 64, 64, 4), np.float32),
                }

            def get_state(self):
                return {}

            def set_state(self, s):
                pass

        return It()

    def eval_batches(self, **kw):
        raise AssertionError("never reached")


def test_nonfinite_steps_are_skipped_then_stop_the_run(tmp_path):
    from hmt_jax.train.trainer import NonFiniteLossError, train_fold

    cfg = Config.create(
        model="ggcnn2", preset="tiny", batch_size=4, epochs=3, max_consecutive_nonfinite=2
    )
    with pytest.raises(
        NonFiniteLossError, match=r"every training step was non-finite \(steps 1-2\)"
    ):
        train_fold(cfg, tmp_path, _NaNTask())


def test_real_jacquard_samples_train_evaluate_export_predict(jacquard_samples, tmp_path):
    """The same path on the real Jacquard sample pack (48 views), in place in ../shared."""
    import cv2

    from hmt_jax.deploy.export import export_model
    from hmt_jax.deploy.predictor import GraspPredictor
    from hmt_jax.evaluate.trained import evaluate
    from hmt_jax.train.checkpoints import load_model
    from hmt_jax.train.trainer import train_and_evaluate

    cfg = Config.for_dataset(
        "jacquard",
        manual_dir=str(jacquard_samples),
        data_dir=str(tmp_path / "tfds"),
        model="ggcnn2",  # what is tested is the real data's path (the HMT's: the test above)
        preset="tiny",
        epochs=1,
        max_steps_per_epoch=2,
        batch_size=4,
        eval_batch_size=8,
        val_fraction=0.25,
    )
    report = train_and_evaluate(cfg, tmp_path / "run")
    assert report["count"] == 12  # 25% of the 48 real views
    assert report["split"]["num_examples"] == 48
    ev = evaluate(tmp_path / "run", figures=1, out_dir=tmp_path / "eval")
    assert ev["count"] == 12 and len(ev["figures"]) == 1
    model, mcfg = load_model(tmp_path / "run" / "best")
    path = export_model(model, mcfg, tmp_path / "jq.hmt", platforms=("cpu",))
    rgb_path = next(jacquard_samples.rglob("*_RGB.png"))
    rgb = cv2.cvtColor(cv2.imread(str(rgb_path)), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(
        str(rgb_path).replace("_RGB.png", "_perfect_depth.tiff"), cv2.IMREAD_UNCHANGED
    )
    g = GraspPredictor.from_export(path).predict(rgb=rgb, depth=depth)
    assert len(g) <= 1 and g.maps["q"].shape == (64, 64) and np.isfinite(g.maps["q"]).all()
    assert g.image_shape == rgb.shape[:2]


def test_learning_rate_schedules():
    from hmt_jax.train.trainer import learning_rate

    assert learning_rate(Config.create(lr=3e-4, lr_schedule="constant"), 100) == 3e-4
    sched = learning_rate(Config.create(lr=1e-3, lr_schedule="cosine"), 100)
    assert float(sched(0)) == 0.0  # warm-up starts from zero ...
    np.testing.assert_allclose(float(sched(5)), 1e-3, rtol=1e-6)  # ... peaks at 5% ...
    assert float(sched(50)) < float(sched(20)) < 1e-3  # ... then decays ...
    np.testing.assert_allclose(float(sched(100)), 1e-5, rtol=1e-4)  # ... to 1% at the end
    with pytest.raises(ValueError, match="--lr-schedule 'linear'"):
        Config.create(lr_schedule="linear")


def test_positive_loss_run_writes_its_curve_and_a_diagnosis(data_dir, tmp_path):
    from hmt_jax.evaluate.diagnose import CAUSES, diagnose
    from hmt_jax.train.trainer import train_and_evaluate

    # GG-CNN2: the loss terms, the curve and the diagnosis are the loop's, whatever the network.
    cfg = _config(
        data_dir,
        model="ggcnn2",
        loss="positive",
        zoom=(1.0, 1.0),
        train_scenes=8,
        quality_target="opening",
    )
    workdir = tmp_path / "run"
    train_and_evaluate(cfg, workdir)
    record = json.loads((workdir / "metrics.jsonl").read_text().splitlines()[-1])
    assert {"train_cos_pos", "train_sin_pos", "train_width_pos"} <= set(record)
    assert (workdir / "learning_curve.png").stat().st_size > 1000
    d = diagnose(workdir, train_examples=4, figures=2)
    assert d["val"]["count"] == 12 and d["train"]["count"] == 4
    for split in ("val", "train"):
        assert set(d[split]["causes"]) == set(CAUSES)
        assert sum(d[split]["causes"].values()) == d[split]["count"]
        detected = d[split]["count"] - d[split]["causes"]["no detection"]
        assert sum(b["count"] for b in d[split]["top1_opening"]["bands"].values()) == detected
    # Only validation's own target maps are scored (their values: test_data_pipeline.py).
    assert set(d["val"]["target_maps"]) == {"binary", "opening"} and "target_maps" not in d["train"]
    assert (workdir / "diagnosis" / "diagnosis.json").exists()
    assert (workdir / "diagnosis" / "loss_terms.png").exists()
    fails = d["val"]["count"] - d["val"]["causes"]["success"]
    assert len(d["figures"]) == min(2, fails)


def test_evaluating_on_another_dataset_drops_the_runs_dataset_config():
    from hmt_jax.evaluate.trained import config_for_evaluation

    saved = Config.for_dataset("sim_grasp", dataset_config="isolated-1000", preset="tiny")
    other = config_for_evaluation(saved, {"dataset": "synthetic_grasp", "split": None})
    assert (other.data.dataset, other.data.dataset_config, other.data.split) == (
        "synthetic_grasp",
        None,
        saved.data.split,
    )
    # given with it, or the same dataset: the config is the command line's or the run's
    assert (
        config_for_evaluation(
            saved, {"dataset": "synthetic_grasp", "dataset_config": "moderate"}
        ).data.dataset_config
        == "moderate"
    )
    same = config_for_evaluation(saved, {"dataset": "sim_grasp", "dataset_config": None})
    assert same.data.dataset_config == "isolated-1000"
