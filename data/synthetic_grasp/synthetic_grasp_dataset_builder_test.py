"""Builds synthetic_grasp/smoke into a temporary data dir and reads it back with tfds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import tensorflow_datasets as tfds

from hmt_jax.data import build_summary, prepare
from hmt_jax.data.synthetic import CONFIGS, MAX_OPENING_PX, SceneGenerator, hand_free
from hmt_jax.grasp.geometry import rect_length


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("tfds")
    builder = prepare("synthetic_grasp", data_dir, config="smoke")
    return builder, data_dir


def test_reads_back_with_tfds_data_source(built):
    builder, data_dir = built
    src = tfds.data_source("synthetic_grasp/smoke", data_dir=str(data_dir), split="train")
    assert len(src) == CONFIGS["smoke"].num_images == 48
    ex = src[3]
    assert ex["rgb"].shape == (224, 224, 3) and ex["rgb"].dtype == np.uint8
    assert ex["depth"].shape == (224, 224) and ex["depth"].dtype == np.float32
    assert ex["depth_valid"].dtype == np.bool_
    assert ex["grasps"].ndim == 3 and ex["grasps"].shape[1:] == (4, 2)
    assert ex["mask"].shape == (224, 224, 1)
    assert ex["image_id"] == b"smoke_00003" and ex["object_id"] == 3
    # Records are in generation order and the metadata lists follow them.
    meta = builder.info.metadata
    assert meta["image_id"][3] == "smoke_00003" and meta["groups"] == list(range(48))
    summary = build_summary(builder)
    assert summary["written"] == 48 and summary["skipped"] == 0
    assert summary["grasps"] == sum(len(src[i]["grasps"]) for i in range(48))


def test_records_equal_the_generator(built):
    builder, _ = built
    src = builder.as_data_source("train")
    gen = SceneGenerator(CONFIGS["smoke"])
    for i in (0, 17, 47):
        scene = gen.scene(i)
        ex = src[i]
        # PNG is lossless and the rectangles are stored as float32: exact equality.
        np.testing.assert_array_equal(ex["rgb"], scene.rgb)
        np.testing.assert_array_equal(ex["mask"][..., 0], scene.labels)
        np.testing.assert_array_equal(ex["grasps"], scene.points)
        np.testing.assert_array_equal(ex["depth_valid"], scene.depth > 0)
        # Valid depth pixels are stored as generated; holes are filled with plausible values.
        valid = scene.depth > 0
        np.testing.assert_array_equal(ex["depth"][valid], scene.depth[valid])
        assert 0.5 < ex["depth"][~valid].min() and ex["depth"][~valid].max() < 0.95


def test_grasps_are_antipodal_and_collision_free(built):
    builder, _ = built
    src = builder.as_data_source("train")
    for i in range(0, 48, 6):
        ex = src[i]
        pts, labels = ex["grasps"].astype(np.float64), ex["mask"][..., 0]
        assert len(pts) > 0
        assert (pts >= 0).all() and (pts <= 223).all()
        assert (rect_length(pts) <= MAX_OPENING_PX).all()
        owner = ex["grasp_object"]
        assert owner.min() >= 0 and owner.max() < len(ex["object_shape"])
        # The rectangle centre lies on the object it grasps; both jaw edges on free table.
        centre = np.round(pts.mean(axis=1)).astype(int)
        assert (labels[centre[:, 0], centre[:, 1]] == owner + 1).mean() > 0.95
        for a, b in ((1, 2), (3, 0)):
            mid = np.round((pts[:, a] + pts[:, b]) / 2).astype(int)
            assert (labels[mid[:, 0], mid[:, 1]] == 0).all()


def test_scenes_are_seeded_and_varied():
    gen = SceneGenerator(CONFIGS["light"])
    a, b = gen.scene(5), SceneGenerator(CONFIGS["light"]).scene(5)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.points, b.points)
    c = gen.scene(6)
    assert not np.array_equal(a.rgb, c.rgb)
    # Depth looks like a sensor: noisy, quantised to 1 mm, with some holes.
    valid = a.depth > 0
    assert 0.9 < valid.mean() < 1.0
    assert np.allclose(a.depth[valid] * 1000, np.round(a.depth[valid] * 1000), atol=1e-3)
    heavy = SceneGenerator(CONFIGS["heavy"]).scene(0)
    assert len(heavy.object_shape) >= 15 and len(heavy.points) > len(a.points)


def test_hand_labels_reject_grasps_the_hand_cannot_reach():
    """hand_free on drawn height maps (2 mm per pixel) around a 5 cm tall box, 40 rows x 20
    cols, grasped across its rows with a 50 px (10 cm) opening: each finger then spans rows
    36.5 px +- 8 px from the centre and 10.5 mm (5.25 px) either side; the palm, 3.9 cm above
    the pads (which are 3 cm below the top), spans 105 mm (52.5 px) along the closing
    direction and 31.5 mm (15.75 px) across it."""
    h = np.zeros((224, 224), np.float32)
    h[92:132, 102:122] = 0.05
    centre, angle, opening = np.array([[112.0, 112.0]]), np.array([np.pi / 2]), np.array([50.0])
    assert hand_free(centre, angle, opening, h).all()
    finger = h.copy()
    finger[70:80, 108:116] = 0.03  # under the upper finger: above its tip (1.3 cm)
    assert not hand_free(centre, angle, opening, finger).any()
    palm = h.copy()
    palm[100:124, 124:128] = 0.2  # beside the box, under the palm's edge
    assert not hand_free(centre, angle, opening, palm).any()
    low = h.copy()
    low[100:124, 124:128] = 0.055  # the same place, below the palm (5.9 cm)
    assert hand_free(centre, angle, opening, low).all()
    beside = h.copy()
    beside[100:124, 132:140] = 0.2  # beyond the palm's 6.3 cm
    assert hand_free(centre, angle, opening, beside).all()


def test_clutter_family_draws_scene_sizes_tall_objects_and_hand_checked_labels():
    cfg = CONFIGS["clutter"]
    gen = SceneGenerator(cfg)
    scenes = [gen.scene(i) for i in range(24)]
    counts = {len(s.object_shape) for s in scenes}
    assert min(counts) < 5 and max(counts) > 8  # 1 to 15 objects
    assert max(float(s.object_height.max()) for s in scenes) > 0.12  # some tall ones
    # The hand rule only removes labels: the same draw without it keeps every grasp it kept,
    # and more.
    plain = SceneGenerator(dataclasses.replace(cfg, hand_labels=False))
    removed = 0
    for i in range(8):
        a = gen._render(np.random.default_rng((cfg.seed, i, 0)))
        b = plain._render(np.random.default_rng((cfg.seed, i, 0)))
        np.testing.assert_array_equal(a.rgb, b.rgb)
        kept = {tuple(np.round(p.ravel(), 3)) for p in b.points}
        assert all(tuple(np.round(p.ravel(), 3)) in kept for p in a.points)
        removed += len(b.points) - len(a.points)
    assert removed > 0
