"""Image-wise, object-wise and k-fold splits: disjoint, complete, deterministic, reported."""

from __future__ import annotations

import numpy as np
import pytest

from hmt_jax.data.splits import split_indices


def test_image_wise_90_10():
    train, val, rep = split_indices(1000, "image", val_fraction=0.1, seed=3)
    assert len(train) == 900 and len(val) == 100
    assert np.intersect1d(train, val).size == 0
    np.testing.assert_array_equal(np.sort(np.concatenate([train, val])), np.arange(1000))
    assert rep == {
        "kind": "image",
        "seed": 3,
        "folds": 1,
        "fold": None,
        "num_examples": 1000,
        "val_fraction": 0.1,
        "train": 900,
        "val": 100,
    }
    again, val2, _ = split_indices(1000, "image", val_fraction=0.1, seed=3)
    np.testing.assert_array_equal(val, val2)
    _, other, _ = split_indices(1000, "image", val_fraction=0.1, seed=4)
    assert not np.array_equal(val, other)


def test_image_wise_k_fold_partitions_the_data():
    n, k = 885, 5  # Cornell's size
    vals = [split_indices(n, "image", folds=k, fold=f, seed=0)[1] for f in range(k)]
    allv = np.concatenate(vals)
    np.testing.assert_array_equal(np.sort(allv), np.arange(n))  # each image validates once
    assert {len(v) for v in vals} == {177}
    for f in range(k):
        train, val, rep = split_indices(n, "image", folds=k, fold=f, seed=0)
        assert len(train) + len(val) == n and np.intersect1d(train, val).size == 0
        assert rep["fold"] == f and rep["folds"] == k


def test_object_wise_keeps_objects_on_one_side():
    rng = np.random.default_rng(0)
    groups = rng.integers(0, 40, 300)
    for folds, fold in [(1, 0), (5, 0), (5, 4)]:
        train, val, rep = split_indices(
            300, "object", groups=groups, folds=folds, fold=fold, val_fraction=0.2, seed=1
        )
        assert np.intersect1d(groups[train], groups[val]).size == 0
        assert len(train) + len(val) == 300
        assert rep["train_groups"] + rep["val_groups"] == rep["groups"] == len(np.unique(groups))
    # k folds of objects: every object is validated in exactly one fold.
    seen = np.concatenate(
        [
            np.unique(groups[split_indices(300, "object", groups=groups, folds=5, fold=f)[1]])
            for f in range(5)
        ]
    )
    np.testing.assert_array_equal(np.sort(seen), np.unique(groups))


def test_object_wise_refuses_unknown_or_too_few_objects():
    with pytest.raises(ValueError, match="2 of 4 examples have no object id"):
        split_indices(4, "object", groups=[0, -1, 1, -1])
    with pytest.raises(ValueError, match="1 distinct objects"):
        split_indices(3, "object", groups=[7, 7, 7])
    with pytest.raises(ValueError, match="needs the group"):
        split_indices(3, "object")


def test_bad_arguments():
    with pytest.raises(ValueError, match="split 'scene'"):
        split_indices(10, "scene")
    with pytest.raises(ValueError, match="fold 5 of 5"):
        split_indices(10, "image", folds=5, fold=5)
    with pytest.raises(ValueError, match="val_fraction 1.0"):
        split_indices(10, "image", val_fraction=1.0)
