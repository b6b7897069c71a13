"""grain pipelines over built datasets: batch contents, shuffling per epoch, determinism,
mid-epoch resume from a JSON state (in-process and with worker processes), eval padding."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hmt_jax.config import Config
from hmt_jax.data import make_task
from hmt_jax.data.transforms import PROTOCOLS
from hmt_jax.grasp.io import read_jacquard_grasps


@pytest.fixture(scope="module")
def data_dir(smoke_data_dir):
    return smoke_data_dir  # conftest.py


def _task(data_dir, **kw):
    kw = {
        "dataset": "synthetic_grasp",
        "dataset_config": "smoke",
        "data_dir": data_dir,
        "batch_size": 4,
        **kw,
    }
    return make_task(**kw)


def test_train_batches(data_dir):
    task = _task(data_dir)
    assert (task.train_size, task.val_size) == (43, 5)
    assert task.split_report["train"] == 43 and task.split_report["config"] == "smoke"
    it = task.train_iterator(num_epochs=1, seed=0)
    b = next(it)
    assert b["image"].shape == (4, 224, 224, 4) and b["image"].dtype == np.float32
    assert b["target"].shape == (4, 224, 224, 4) and b["target"].dtype == np.float32
    pos, cos, sin, width = np.moveaxis(b["target"], -1, 0)
    assert set(np.unique(pos)) == {0.0, 1.0}
    on = pos == 1
    np.testing.assert_allclose(cos[on] ** 2 + sin[on] ** 2, 1.0, atol=1e-5)
    assert (width[on] > 0).all() and (width <= 1).all()
    # Off the rectangles the angle is 0 (cos 1, sin 0) and the width 0, as the reference.
    assert (cos[~on] == 1).all() and (sin[~on] == 0).all() and (width[~on] == 0).all()
    assert np.isin(b["index"], task.train_indices).all()


def test_each_epoch_is_a_new_permutation(data_dir):
    task = _task(data_dir)
    it = task.train_iterator(num_epochs=2, seed=0)
    idx = np.concatenate([next(it)["index"] for _ in range(20)])  # 2 x 43 = 86 -> 21 batches
    first, second = idx[:43], idx[43:80]
    np.testing.assert_array_equal(np.sort(first), task.train_indices)
    assert not np.array_equal(first[:37], second)
    # Same seed, same stream; another seed, another order.
    again = task.train_iterator(num_epochs=2, seed=0)
    np.testing.assert_array_equal(
        np.concatenate([next(again)["index"] for _ in range(5)]), idx[:20]
    )
    other = task.train_iterator(num_epochs=2, seed=1)
    assert not np.array_equal(next(other)["index"], idx[:4])


def _resume_matches(task, workers_state_steps=3):
    it = task.train_iterator(num_epochs=3, seed=5)
    for _ in range(workers_state_steps):
        next(it)
    state = json.loads(json.dumps(it.get_state()))  # what a checkpoint stores
    expect = [next(it) for _ in range(3)]
    resumed = task.train_iterator(num_epochs=3, seed=5)
    resumed.set_state(state)
    got = [next(resumed) for _ in range(3)]
    for e, g in zip(expect, got, strict=True):
        np.testing.assert_array_equal(e["index"], g["index"])
        np.testing.assert_array_equal(e["image"], g["image"])  # same augmentation too
        np.testing.assert_array_equal(e["target"], g["target"])
    for i in (it, resumed):
        if hasattr(i, "close"):
            i.close()
    return expect


def test_resume_mid_epoch(data_dir):
    _resume_matches(_task(data_dir))


def test_resume_with_worker_processes(data_dir):
    expect = _resume_matches(_task(data_dir, num_workers=2))
    # Worker processes produce the same stream as the main process.
    solo = _task(data_dir).train_iterator(num_epochs=3, seed=5)
    solo = [next(solo) for _ in range(6)][3:]
    for e, s in zip(expect, solo, strict=True):
        np.testing.assert_array_equal(e["index"], s["index"])


def test_eval_batches_cover_validation_once_with_padding(data_dir):
    task = _task(data_dir, eval_batch_size=2)
    src = task.source
    batches = list(task.eval_batches(pad_to_multiple=3))  # batch 3, 5 images -> 3 + (2 + 1 pad)
    assert [len(b["index"]) for b in batches] == [3, 3]
    valid = np.concatenate([b["valid"] for b in batches])
    np.testing.assert_array_equal(valid, [True] * 5 + [False])
    idx = np.concatenate([b["index"] for b in batches])[valid]
    np.testing.assert_array_equal(idx, task.val_indices)
    for b in batches:
        assert b["gt_points"].shape[1] % 8 == 0 and b["rgb"].dtype == np.uint8
        for i in range(len(b["index"])):
            n = b["gt_count"][i]
            g = src[int(b["index"][i])]["grasps"]
            # Synthetic scenes are already 224 px: the eval transform is the identity.
            np.testing.assert_allclose(b["gt_points"][i, :n], g, atol=1e-4)
            assert (b["gt_points"][i, n:] == 0).all()
            np.testing.assert_array_equal(b["rgb"][i], src[int(b["index"][i])]["rgb"])


@pytest.mark.parametrize("modality, channels", [("d", 1), ("rgb", 3), ("rgbd", 4)])
def test_modalities_and_config_objects(data_dir, modality, channels):
    cfg = Config.create(
        dataset="synthetic_grasp",
        dataset_config="smoke",
        data_dir=data_dir,
        modality=modality,
        batch_size=2,
        eval_batch_size=2,
        seed=0,
    )
    task = make_task(cfg)
    assert next(task.train_iterator(seed=0))["image"].shape == (2, 224, 224, channels)
    assert next(task.eval_batches())["image"].shape[-1] == channels


def test_object_wise_and_k_fold_tasks(tmp_path):
    from pathlib import Path

    manual = Path(__file__).resolve().parents[2] / "data" / "jacquard" / "dummy_data"
    folds = [
        make_task(
            dataset="jacquard",
            data_dir=tmp_path,
            manual_dir=manual,
            split="object",
            folds=2,
            fold=f,
        )
        for f in range(2)
    ]
    meta_groups = np.array(folds[0].records["groups"])
    for t in folds:
        assert np.intersect1d(meta_groups[t.train_indices], meta_groups[t.val_indices]).size == 0
        assert t.split_report["kind"] == "object" and t.split_report["val_groups"] == 1
    np.testing.assert_array_equal(
        np.sort(np.concatenate([t.val_indices for t in folds])), np.arange(4)
    )


def test_jacquard_eval_frame(tmp_path, jacquard_samples):
    task = make_task(
        dataset="jacquard", data_dir=tmp_path, manual_dir=jacquard_samples, eval_batch_size=5
    )
    assert task.train_size + task.val_size == 48 and task.protocol == PROTOCOLS["jacquard"]
    b = next(task.eval_batches())
    assert b["image"].shape == (5, 224, 224, 4)
    files = sorted(jacquard_samples.rglob("*_grasps.txt"))
    for i in range(5):
        ref = read_jacquard_grasps(files[int(b["index"][i])], scale=224 / 1024).points
        n = b["gt_count"][i]
        assert n == len(ref)
        # The reference scales corners by 224/1024; we map pixel centres onto pixel centres,
        # x' = (x + 0.5) s - 0.5, which differs by 0.5 (1 - s) = 0.39 px at most.
        np.testing.assert_allclose(b["gt_points"][i, :n], ref, atol=0.4)


def test_fresh_scenes_render_what_the_builder_stores(data_dir):
    """SceneSource scene i is the built record i (lossless PNG and depth), so training on
    fresh scenes changes only which scenes, not what a scene looks like."""
    from hmt_jax.data.synthetic import CONFIGS, SceneSource

    task = _task(data_dir)
    fresh = SceneSource(CONFIGS["smoke"], start=3, count=2)
    assert len(fresh) == 2
    for i in range(2):
        built, new = task.source[3 + i], fresh[i]
        np.testing.assert_array_equal(new["rgb"], built["rgb"])
        np.testing.assert_array_equal(new["depth"], built["depth"])
        np.testing.assert_array_equal(new["grasps"], built["grasps"])
        assert new["image_id"] == built["image_id"].decode()
    with pytest.raises(IndexError):
        fresh[2]


def test_train_scenes_are_new_and_validation_unchanged(data_dir):
    plain = _task(data_dir)
    task = _task(data_dir, train_scenes=12)
    np.testing.assert_array_equal(task.val_indices, plain.val_indices)
    assert task.train_size == 12 and task.train_source.start == 48  # after the 48 built
    assert "48..59" in task.split_report["train_source"]
    b = next(task.train_iterator(num_epochs=1, seed=0))
    assert b["image"].shape == (4, 224, 224, 4) and set(b["index"]) <= set(range(12))
    ids = {task.train_source[int(i)]["image_id"] for i in b["index"]}
    assert all(int(s.rsplit("_", 1)[1]) >= 48 for s in ids)


def test_zoom_override_reaches_the_protocol(data_dir):
    assert _task(data_dir).protocol.zoom == PROTOCOLS["synthetic_grasp"].zoom
    task = _task(data_dir, zoom=(1.0, 1.0))
    assert task.protocol.zoom == (1.0, 1.0)
    # Without zoom or rotation, a train target equals the evaluation-frame drawing.
    task.protocol = dataclasses.replace(task.protocol, rotations=(0,))
    b = next(task.train_iterator(num_epochs=1, seed=0))
    ev = next(dataclasses.replace(task, val_indices=b["index"][:1]).eval_batches(batch_size=1))
    from hmt_jax.grasp.targets import training_targets

    n = int(ev["gt_count"][0])
    want = training_targets(ev["gt_points"][0][:n], n, (224, 224))
    np.testing.assert_array_equal(b["target"][0], want)


def test_quality_target_reaches_the_train_targets(data_dir):
    # Same seed, same scenes and augmentation: only the quality channel differs, by 1 - width.
    binary = next(_task(data_dir).train_iterator(num_epochs=1, seed=0))
    opening = next(_task(data_dir, quality_target="opening").train_iterator(num_epochs=1, seed=0))
    np.testing.assert_array_equal(binary["index"], opening["index"])
    pos, width = binary["target"][..., 0], binary["target"][..., 3]
    np.testing.assert_array_equal(opening["target"][..., 1:], binary["target"][..., 1:])
    # 1 - w is taken in float64 before the float32 cast: one float32 ulp at most (6e-8).
    want = np.where(pos == 1, 1 - width, 0)
    np.testing.assert_allclose(opening["target"][..., 0], want, rtol=0, atol=1e-7)
    on = pos == 1
    assert (opening["target"][..., 0][on] < 1).all() and (opening["target"][..., 0][on] > 0).all()


def test_diagnosis_scores_the_target_maps_as_a_perfect_network_would(data_dir):
    # A "network" that outputs each scene's own target maps: its accuracy must equal the
    # diagnosis' score of those maps, for each quality drawing.
    from hmt_jax.evaluate.diagnose import diagnose_split
    from hmt_jax.grasp.targets import training_targets

    for quality in ("binary", "opening"):
        task = _task(data_dir, quality_target=quality)
        maps = []
        for b in task.eval_batches():
            n = b["gt_count"]
            maps.append(
                np.stack(
                    [
                        training_targets(p[:k], k, (224, 224), quality=quality)
                        for p, k in zip(b["gt_points"], n, strict=True)
                    ]
                )
            )
        it = iter(maps)
        summary, _ = diagnose_split(lambda x, it=it: next(it), task, target_maps=True)
        assert summary["count"] == task.val_size
        assert summary["accuracy"] == summary["target_maps"][quality] >= 0.8
        # Below 1 only where the evaluator's smoothing (sigma 2) mixes neighbouring strips.
        assert summary["positive_pixels"]["angle_within_30deg"] > 0.85


def test_diagnosis_scores_with_the_runs_own_iou_threshold(data_dir):
    """The same perfect maps judged with a stricter threshold succeed less often, and the
    failure causes use that threshold too (a run with --iou-threshold 0.6 is diagnosed by
    its own metric, not the default 0.25)."""
    from hmt_jax.evaluate.diagnose import diagnose_split
    from hmt_jax.grasp.targets import training_targets

    task = _task(data_dir)
    maps = []
    for b in task.eval_batches():
        maps.append(
            np.stack(
                [
                    training_targets(p[:k], k, (224, 224))
                    for p, k in zip(b["gt_points"], b["gt_count"], strict=True)
                ]
            )
        )

    def replay():
        it = iter(maps)
        return lambda x: next(it)

    loose, _ = diagnose_split(replay(), task, target_maps=True)
    strict, _ = diagnose_split(replay(), task, target_maps=True, iou_threshold=0.6)
    assert strict["accuracy"] < loose["accuracy"]
    assert strict["target_maps"]["binary"] == round(strict["accuracy"] * strict["count"])
    assert sum(strict["causes"].values()) == strict["count"]
    assert strict["causes"]["success"] < loose["causes"]["success"]
