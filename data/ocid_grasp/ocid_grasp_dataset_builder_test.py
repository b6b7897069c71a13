"""Builds ocid_grasp from its dummy data into a temporary data dir; reads back with tfds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import tensorflow_datasets as tfds

from hmt_jax.data import build_summary, prepare
from hmt_jax.grasp.io import read_ocid_grasps

DUMMY = Path(__file__).parent / "dummy_data"


def _listed():
    items = {}
    for f in sorted((DUMMY / "data_split").glob("*.txt")):
        for line in f.read_text().split():
            seq, name = line.split(",")
            items.setdefault((seq, name), []).append(f.stem)
    return sorted(items.items())


def test_dummy_data(tmp_path):
    builder = prepare("ocid_grasp", tmp_path, DUMMY)
    src = tfds.data_source("ocid_grasp", data_dir=str(tmp_path), split="train")
    listed = _listed()
    assert len(src) == len(listed) == 4
    meta = builder.info.metadata
    assert meta["sequences"] == sorted({seq for (seq, _), _ in listed})
    for i, ((seq, name), split_files) in enumerate(listed):
        ex = src[i]
        stem = name[:-4]
        assert ex["sequence"].decode() == seq
        assert ex["image_id"].decode() == f"{seq}/{stem}"
        assert [s.decode() for s in ex["data_split"]] == split_files
        assert meta["groups"][i] == meta["sequences"].index(seq)
        g = read_ocid_grasps(DUMMY / seq / "Annotations" / f"{stem}.txt")
        np.testing.assert_array_equal(ex["grasps_ocid"], g.native)
        # Corners re-ordered so that p0->p1 is the opening: the jaw edges (p1-p2, p3-p0)
        # then sit on the table beside the object, not across it.
        np.testing.assert_array_equal(ex["grasps"], np.roll(g.points, -1, axis=1))
        seg0 = ex["seg_mask"][..., 0]
        for a, b in ((1, 2), (3, 0)):
            mid = np.round((ex["grasps"][:, a] + ex["grasps"][:, b]) / 2).astype(int)
            assert (seg0[mid[:, 0], mid[:, 1]] == 0).all()
        # Depth: 16-bit millimetres -> metres; zero readings flagged and inpainted.
        mm = cv2.imread(str(DUMMY / seq / "depth" / name), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(ex["depth_valid"], mm > 0)
        np.testing.assert_allclose(ex["depth"][mm > 0], mm[mm > 0] / 1000.0, rtol=1e-6)
        assert (ex["depth"] > 0).all()
        # Each rectangle's class is the folder of the per-class file that lists it, which
        # the dummy data took from the class-labelled mask under the rectangle's centre.
        seg = ex["seg_mask"][..., 0]
        centre = np.round(ex["grasps"].mean(axis=1)).astype(int)
        np.testing.assert_array_equal(ex["grasp_class"], seg[centre[:, 0], centre[:, 1]])
    summary = build_summary(builder)
    assert summary["written"] == 4 and summary["grasps_without_class"] == 0


def test_rectangle_in_no_class_file_gets_minus_one(dummy_copy, tmp_path):
    manual = dummy_copy("ocid_grasp")
    ann = next(manual.rglob("Annotations/*.txt"))
    ann.write_text(ann.read_text() + "1.0 1.0\n2.0 1.0\n2.0 2.0\n1.0 2.0\n")
    builder = prepare("ocid_grasp", tmp_path / "tfds", manual)
    assert build_summary(builder)["grasps_without_class"] == 1
    src = builder.as_data_source("train")
    seq = ann.parents[1].relative_to(manual).as_posix()
    i = builder.info.metadata["image_id"].index(f"{seq}/{ann.stem}")
    assert src[i]["grasp_class"][-1] == -1 and (src[i]["grasp_class"][:-1] >= 0).all()
