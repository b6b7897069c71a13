"""Builds jacquard from its dummy data and from the real sample pack; reads back with tfds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import tensorflow_datasets as tfds

from hmt_jax.data import build_summary, prepare
from hmt_jax.grasp.io import read_jacquard_grasps

DUMMY = Path(__file__).parent / "dummy_data"


@pytest.mark.parametrize("config", ["perfect", "stereo"])
def test_dummy_data(tmp_path, config):
    builder = prepare("jacquard", tmp_path, DUMMY, config=config)
    src = tfds.data_source(f"jacquard/{config}", data_dir=str(tmp_path), split="train")
    files = sorted(DUMMY.rglob("*_grasps.txt"))
    assert len(src) == len(files) == 4
    for i, f in enumerate(files):
        ex = src[i]
        stem = f.name[: -len("_grasps.txt")]
        assert ex["image_id"].decode() == stem
        g = read_jacquard_grasps(f)
        np.testing.assert_array_equal(ex["grasps_jacquard"], g.native)
        np.testing.assert_array_equal(ex["grasps"], g.points.astype(np.float32))
        raw_depth = cv2.imread(str(f.parent / f"{stem}_{config}_depth.tiff"), cv2.IMREAD_UNCHANGED)
        holes = raw_depth <= 0
        np.testing.assert_array_equal(ex["depth_valid"], ~holes)
        np.testing.assert_array_equal(ex["depth"][~holes], raw_depth[~holes])
        assert (ex["depth"] > 0).all()
    assert (config == "stereo") == any(not src[i]["depth_valid"].all() for i in range(4))
    assert builder.info.metadata["object_id"] == [0, 0, 1, 1]


def test_real_samples_every_grasp_line_kept(tmp_path, jacquard_samples):
    builder = prepare("jacquard", tmp_path, jacquard_samples)
    src = tfds.data_source("jacquard/perfect", data_dir=str(tmp_path), split="train")
    files = sorted(jacquard_samples.rglob("*_grasps.txt"))
    assert len(src) == len(files) == 48
    summary = build_summary(builder)
    assert summary["skipped"] == 0 and summary["skipped_rectangles"] == 0
    total_lines = 0
    for i in (0, 13, 47):
        f = files[i]
        ex = src[i]
        lines = [ln for ln in f.read_text().splitlines() if ln.strip()]
        assert len(ex["grasps"]) == len(ex["grasps_jacquard"]) == len(lines)
        first = [float(v) for v in lines[0].split(";")]
        np.testing.assert_array_equal(ex["grasps_jacquard"][0], first)
        assert ex["rgb"].shape == (1024, 1024, 3)
        assert ex["depth"].shape == (1024, 1024) and 1.0 < ex["depth"].mean() < 2.0
    for f in files:
        total_lines += sum(1 for ln in f.read_text().splitlines() if ln.strip())
    assert summary["grasps"] == total_lines
    # Ten objects; the object id groups an object's views together.
    ids = builder.info.metadata["object_id"]
    assert len(set(ids)) == 10 and ids == sorted(ids)
