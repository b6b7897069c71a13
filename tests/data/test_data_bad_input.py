"""Bad raw data: a missing manual dir or file stops the build naming the path; a corrupt
image, an unusable depth map or an annotation without a valid rectangle is skipped, counted
and named in the build summary (and an all-bad dataset stops the build)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from hmt_jax.data import build_summary, prepare, raw

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def copy_dummy(tmp_path):
    def make(name):
        dst = tmp_path / f"{name}_manual"
        shutil.copytree(REPO / "data" / name / "dummy_data", dst)
        return dst

    return make


@pytest.mark.parametrize("name", ["cornell", "jacquard", "ocid_grasp"])
def test_missing_manual_dir_names_it(tmp_path, name):
    from hmt_jax.data import builder_class

    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match=str(missing)) as err:
        prepare(name, tmp_path / "tfds", missing)
    msg = str(err.value)
    assert msg.startswith(f"{name}: manual dir {missing} does not exist or is empty.\n")
    instructions = builder_class(name).MANUAL_DOWNLOAD_INSTRUCTIONS.strip().splitlines()[0]
    assert msg.count(instructions.strip()) == 1  # the download instructions, once


@pytest.mark.parametrize(
    "name, needle",
    [("cornell", "pcdXXXXcpos.txt"), ("jacquard", "_grasps.txt"), ("ocid_grasp", "data_split")],
)
def test_manual_dir_without_the_dataset_names_what_is_missing(tmp_path, name, needle):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=needle):
        prepare(name, tmp_path / "tfds", empty)


def _skips(builder):
    s = build_summary(builder)
    return s, {Path(k["path"]).name: k["reason"] for k in s["skipped_examples"]}


def test_corrupt_png_is_skipped_and_reported(tmp_path, copy_dummy):
    manual = copy_dummy("jacquard")
    bad = sorted(manual.rglob("*_RGB.png"))[1]
    bad.write_bytes(bad.read_bytes()[:200])  # truncated PNG
    summary, skipped = _skips(prepare("jacquard", tmp_path / "tfds", manual))
    assert summary["written"] == 3 and summary["skipped"] == 1
    assert "cannot decode" in skipped[bad.name]


def test_corrupt_tiff_is_skipped_and_reported(tmp_path, copy_dummy):
    manual = copy_dummy("jacquard")
    bad = sorted(manual.rglob("*_perfect_depth.tiff"))[0]
    bad.write_bytes(b"II*\x00" + b"\x07" * 64)  # TIFF magic, garbage after
    summary, skipped = _skips(prepare("jacquard", tmp_path / "tfds", manual))
    assert summary["written"] == 3 and "cannot decode" in skipped[bad.name]


def test_all_invalid_depth_is_skipped_and_reported(tmp_path, copy_dummy):
    import cv2

    manual = copy_dummy("ocid_grasp")
    bad = sorted(manual.rglob("depth/*.png"))[0]
    cv2.imwrite(str(bad), np.zeros((120, 160), np.uint16))  # no reading anywhere
    summary, skipped = _skips(prepare("ocid_grasp", tmp_path / "tfds", manual))
    assert summary["written"] == 3 and skipped[bad.name] == "depth map has no valid pixel"


def test_annotation_without_valid_rectangle_is_skipped_and_reported(tmp_path, copy_dummy):
    manual = copy_dummy("cornell")
    bad = manual / "01" / "pcd0101cpos.txt"
    bad.write_text("nan nan\n1 2\n3 4\n5 6\n")
    summary, skipped = _skips(prepare("cornell", tmp_path / "tfds", manual))
    assert summary["written"] == 2 and skipped[bad.name] == "no valid grasp rectangle"
    assert any(k["path"] == str(bad) and k["line"] == 1 for k in summary["skipped_rectangle_lines"])


def test_malformed_annotation_lines_are_listed_with_their_line(tmp_path, copy_dummy, caplog):
    manual = copy_dummy("jacquard")
    f = sorted(manual.rglob("*_grasps.txt"))[0]
    good = f.read_text().splitlines()
    f.write_text("\n".join([good[0], "1;2;3", good[1], "a;b;c;d;e"]) + "\n")
    with caplog.at_level(logging.WARNING, logger="hmt_jax.data.builders"):
        builder = prepare("jacquard", tmp_path / "tfds", manual)
    summary = build_summary(builder)
    lines = [(Path(k["path"]).name, k["line"]) for k in summary["skipped_rectangle_lines"]]
    assert lines == [(f.name, 2), (f.name, 4)]
    # Shown as a warning (on the terminal), not only counted in the metadata.
    shown = "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)
    assert "left out 2 annotation rectangles" in shown
    assert f"left out {f} line 2: " in shown and f"left out {f} line 4: " in shown
    assert len(builder.as_data_source("train")[0]["grasps"]) == 2


def test_missing_companion_file_is_skipped_and_reported(tmp_path, copy_dummy):
    manual = copy_dummy("cornell")
    (manual / "01" / "pcd0100.txt").unlink()  # neither point cloud nor d.tiff for pcd0100
    summary, skipped = _skips(prepare("cornell", tmp_path / "tfds", manual))
    assert summary["written"] == 2
    assert skipped["pcd0100.txt"] == "no depth: neither this nor pcd0100d.tiff found"


def test_nothing_buildable_stops_the_build(tmp_path, copy_dummy):
    manual = copy_dummy("jacquard")
    for f in manual.rglob("*_RGB.png"):
        f.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="no example could be built"):
        prepare("jacquard", tmp_path / "tfds", manual)


def test_readers_name_the_file(tmp_path):
    with pytest.raises(raw.DataFileError, match="missing.png: file not found"):
        raw.read_rgb(tmp_path / "missing.png")
    (tmp_path / "x.tiff").write_bytes(b"garbage")
    with pytest.raises(raw.DataFileError, match="x.tiff: cannot decode"):
        raw.read_depth_tiff(tmp_path / "x.tiff")
    with pytest.raises(raw.DataFileError, match="d.tiff: depth map has no valid pixel"):
        raw.prepare_depth(np.full((4, 4), np.nan, np.float32), "d.tiff")


BUILD_IN_CHILD = r"""
import sys
from hmt_jax.data import prepare
b = prepare("synthetic_grasp", sys.argv[1], None, "smoke")
print(len(b.as_data_source(split="train")))
"""


def test_a_second_first_build_into_one_data_dir_waits_and_reuses_the_first(tmp_path):
    """Two first runs started together built one dataset at once, and the second failed on
    tfds's rename ("Cannot rename ... already exists") though the data was fine."""
    import os
    import subprocess
    import sys

    from hmt_jax.data import load_builder
    from hmt_jax.files import exclusive_lock

    data_dir = tmp_path / "tfds"
    builder = load_builder("synthetic_grasp", data_dir, "smoke")
    version = Path(builder.data_dir)
    lock = version.parent / f".build-{version.name}.lock"
    with exclusive_lock(lock, "building it in the test") as waited:
        assert not waited
        child = subprocess.Popen(
            [sys.executable, "-c", BUILD_IN_CHILD, str(data_dir)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = child.stderr.readline()  # the child's first words: it waits for us
        assert line.startswith(f"waiting for process {os.getpid()} on "), line
        assert "which is building it in the test" in line
        builder.download_and_prepare()  # the first build, while the child waits
    built = version.stat().st_ino
    out, err = child.communicate(timeout=300)
    assert child.returncode == 0, err[-2000:]
    assert int(out.split()[-1]) == 48  # the whole smoke split, read from the first build
    assert "Generating" not in err and version.stat().st_ino == built  # not built twice
    assert [p.name for p in version.parent.iterdir() if p.name.startswith("incomplete")] == []


def test_a_jacquard_object_folder_present_twice_is_built_once_and_named(
    tmp_path, copy_dummy, caplog
):
    from hmt_jax.data.pipeline import check_unique_ids

    manual = copy_dummy("jacquard")
    obj = next(p for p in (manual / "Samples").iterdir() if any(p.iterdir()))
    shutil.copytree(obj, manual / "Samples_copy" / obj.name)  # extracted twice
    copies = sorted((manual / "Samples_copy" / obj.name).glob("*_grasps.txt"))
    with caplog.at_level(logging.WARNING, logger="hmt_jax.data.builders"):
        builder = prepare("jacquard", tmp_path / "tfds", manual)
    ids = builder.info.metadata["image_id"]
    assert len(ids) == len(set(ids)) == 4  # was 4 + 2 copies, with no warning
    skipped = {Path(s["path"]): s["reason"] for s in build_summary(builder)["skipped_examples"]}
    assert sorted(skipped) == copies
    original = obj / copies[0].name
    assert skipped[copies[0]] == (
        f"same image id {copies[0].name[: -len('_grasps.txt')]!r} as {original} (a copy of "
        "its object folder?)"
    )
    shown = "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)
    assert f"skipping {copies[0]}: same image id" in shown
    # A dataset built before this (with the copies in it) is refused before it is split.
    with pytest.raises(ValueError, match=r"D: 1 record\(s\) repeat an image id \(e.g. 'a', re"):
        check_unique_ids(["a", "b", "a"], "D")
