"""Builds cornell from its dummy data into a temporary data dir; reads back with tfds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import tensorflow_datasets as tfds

from hmt_jax.data import build_summary, prepare, raw
from hmt_jax.datasets.cornell.cornell_dataset_builder import read_object_mapping
from hmt_jax.grasp.io import read_cornell_grasps

DUMMY = Path(__file__).parent / "dummy_data"


def test_dummy_data(tmp_path):
    builder = prepare("cornell", tmp_path, DUMMY)
    src = tfds.data_source("cornell", data_dir=str(tmp_path), split="train")
    assert len(src) == 3
    assert [src[i]["image_id"] for i in range(3)] == [b"pcd0100", b"pcd0101", b"pcd0102"]
    # z.txt maps 100 and 101 to object 0 and 102 to object 1.
    assert [int(src[i]["object_id"]) for i in range(3)] == [0, 0, 1]
    assert builder.info.metadata["groups"] == [0, 0, 1]
    summary = build_summary(builder)
    assert summary["depth_from_point_cloud"] == 2 and summary["depth_from_tiff"] == 1
    # pcd0102cpos.txt ends with a NaN rectangle: skipped, and listed with its line.
    (nan,) = summary["skipped_rectangle_lines"]
    assert nan["path"].endswith("pcd0102cpos.txt") and "non-finite" in nan["reason"]
    for i in range(3):
        ex = src[i]
        g = read_cornell_grasps(DUMMY / "01" / f"pcd010{i}cpos.txt", on_error="skip")
        np.testing.assert_array_equal(ex["grasps"], g.points.astype(np.float32))
        np.testing.assert_array_equal(ex["grasps_cornell"], g.native)
        assert ex["rgb"].shape == (60, 80, 3) and ex["depth"].shape == (60, 80)
        neg = read_cornell_grasps(DUMMY / "01" / f"pcd010{i}cneg.txt").points
        np.testing.assert_array_equal(ex["negative_grasps"], neg.astype(np.float32))
    assert sum(len(src[i]["negative_grasps"]) for i in range(3)) > 0


def test_depth_from_point_cloud(tmp_path):
    src = prepare("cornell", tmp_path, DUMMY).as_data_source("train")
    ex = src[0]
    pcd = DUMMY / "01" / "pcd0100.txt"
    rows = [ln.split() for ln in pcd.read_text().splitlines()[10:]]
    xyz = np.array([[float(v) for v in r[:3]] for r in rows])
    idx = np.array([int(r[4]) for r in rows])
    r, c = idx // 80, idx % 80
    # The point's range in metres at (index // W, index % W), as DepthImage.from_pcd.
    np.testing.assert_allclose(ex["depth"][r, c], np.linalg.norm(xyz, axis=1) / 1000, rtol=1e-6)
    valid = np.zeros((60, 80), bool)
    valid[r, c] = True
    np.testing.assert_array_equal(ex["depth_valid"], valid)
    assert (~valid).any() and (ex["depth"][~valid] > 0).all()  # holes inpainted


def test_read_cornell_pcd_layout(tmp_path):
    f = tmp_path / "pcd0001.txt"
    f.write_text(
        "# .PCD v.7 - Point Cloud Data file format\nFIELDS x y z rgb index\nDATA ascii\n"
        "3000 4000 0 0 5\n"  # row 1, col 1 of a 4-wide image; range 5 m
        "not a point line\n"
        "0 0 1000 0 0\n"
    )
    d = raw.read_cornell_pcd(f, (2, 4))
    expect = np.zeros((2, 4), np.float32)
    expect[1, 1], expect[0, 0] = 5.0, 1.0
    np.testing.assert_array_equal(d, expect)
    f.write_text("0 0 1000 0 8\n")
    with pytest.raises(raw.DataFileError, match=r"pcd0001.txt: line 1: pixel index 8"):
        raw.read_cornell_pcd(f, (2, 4))


def test_without_mapping_object_ids_are_unknown(dummy_copy, tmp_path):
    manual = dummy_copy("cornell")
    (manual / "processedData" / "z.txt").unlink()
    builder = prepare("cornell", tmp_path / "tfds", manual)
    assert builder.info.metadata["object_id"] == [-1, -1, -1]
    assert build_summary(builder)["no_object_id"] == 3


def test_mapping_file_errors_name_the_line(tmp_path):
    f = tmp_path / "z.txt"
    # The release repeats lines; the first line of an image wins, disagreements are counted.
    f.write_text("0100 4 mug\n0100 4 mug\npcd0101 5\n0101 6 cup\n")
    assert read_object_mapping(f) == ({100: 4, 101: 5}, 1)
    f.write_text("100 4 mug\nmug 100\n")
    with pytest.raises(ValueError, match=r"z.txt:2: expected"):
        read_object_mapping(f)


def test_depth_tiff_is_read_as_stored(tmp_path):
    src = prepare("cornell", tmp_path, DUMMY).as_data_source("train")
    stored = cv2.imread(str(DUMMY / "01" / "pcd0101d.tiff"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(src[1]["depth"], stored)
    assert src[1]["depth_valid"].all()
