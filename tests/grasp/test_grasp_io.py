"""Annotation readers: equal to the reference fixtures, and loud about malformed input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hmt_jax.grasp.geometry import grasp_to_points, points_to_grasp
from hmt_jax.grasp.io import (
    GraspFormatError,
    parse_cornell_text,
    parse_jacquard_text,
    read_cornell_grasps,
    read_jacquard_grasps,
    read_ocid_grasps,
)
from hmt_jax.testing import FIXTURES


def _load(name):
    with np.load(FIXTURES / name) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(str(arrays.pop("meta"))), arrays


def test_cornell_matches_reference_and_counts_nan_skips():
    meta, arrays = _load("cornell_parse.npz")
    total_skipped = 0
    for i, text in enumerate(meta["texts"]):
        got = parse_cornell_text(text, f"text{i}")
        want = arrays[f"points/{i}"]
        # Corners are rounded to integers on both sides: exact equality.
        np.testing.assert_array_equal(got.points, want)
        n_rects = -(-len(text.splitlines()) // 4)
        assert len(got.skipped) == n_rects - len(want)
        for s in got.skipped:
            assert s.path == f"text{i}"
            assert "nan" in text.splitlines()[s.line - 1].lower()
        total_skipped += len(got.skipped)
    assert total_skipped > 0  # the fixture has NaN corners; otherwise this test proves little


def test_jacquard_matches_reference_on_real_files(jacquard_samples):
    meta, arrays = _load("jacquard_parse.npz")
    root = jacquard_samples / "Samples"
    for i, rel in enumerate(meta["files"]):
        full = read_jacquard_grasps(root / rel)
        small = read_jacquard_grasps(root / rel, scale=224 / 1024)
        # Same float operations in the same order as the reference: bit-identical.
        np.testing.assert_array_equal(full.points, arrays[f"points/{i}/full"])
        np.testing.assert_array_equal(small.points, arrays[f"points/{i}/scaled_224"])
        assert full.skipped == [] and full.native.shape == (len(full.points), 5)


def test_jacquard_conventions_and_crlf():
    text = "100.5;200.25;30;40;10\r\n50;60;-90;20;8\r\n"
    g = parse_jacquard_text(text, "a_grasps.txt")
    assert g.points.shape == (2, 4, 2)
    center, angle, length, width = points_to_grasp(g.points, integer_center=False)
    np.testing.assert_allclose(center[0], [200.25, 100.5])  # (row, col) = (y, x)
    np.testing.assert_allclose(angle[0], -np.pi / 6)  # Jacquard's angle sign is flipped
    np.testing.assert_allclose([length[0], width[0]], [40, 10])
    np.testing.assert_allclose(g.native[1], [50, 60, -90, 20, 8])
    scaled = parse_jacquard_text(text, scale=0.5)
    np.testing.assert_allclose(scaled.points, g.points * 0.5)
    # A last line without a newline keeps all its digits (the reference would cut one).
    last = parse_jacquard_text("1;2;0;30;10", "b.txt")
    np.testing.assert_allclose(rect_len(last.points), 30)


def rect_len(points):
    return points_to_grasp(points)[2]


@pytest.mark.parametrize(
    "text, line",
    [
        ("1;2;3;4;5\n1;2;3;4\n", 2),  # missing field
        ("1;2;3;4;5\n\n1;2;x;4;5\n", 3),  # not a number (blank line 2 is ignored)
    ],
)
def test_jacquard_malformed_line_raises_naming_file_and_line(tmp_path, text, line):
    f = tmp_path / "x_grasps.txt"
    f.write_text(text)
    with pytest.raises(GraspFormatError) as err:
        read_jacquard_grasps(f)
    assert err.value.line == line and str(f) in str(err.value) and f":{line}:" in str(err.value)
    g = read_jacquard_grasps(f, on_error="skip")
    assert len(g.points) == 1 and [s.line for s in g.skipped] == [line]


def test_cornell_malformed_raises_or_skips_counted(tmp_path):
    good = "10 20\n10 40\n20 40\n20 20\n"
    bad = "10 20\n10 forty\n20 40\n20 20\n"
    f = tmp_path / "pcd0100cpos.txt"
    f.write_text(good + bad + good + "\n\n")  # trailing blank lines are not data
    with pytest.raises(GraspFormatError) as err:
        read_cornell_grasps(f)
    assert err.value.line == 6 and str(f) in str(err.value)
    g = read_cornell_grasps(f, on_error="skip")
    assert len(g.points) == 2 and len(g.skipped) == 1 and g.skipped[0].line == 6
    np.testing.assert_array_equal(g.points[0], [[20, 10], [40, 10], [40, 20], [20, 20]])


def test_cornell_truncated_rectangle_and_inf(tmp_path):
    f = tmp_path / "pcd0101cpos.txt"
    f.write_text("1 2\n3 4\n5 6\n7 8\n1 2\n3 4\n")
    with pytest.raises(GraspFormatError, match=r":6: truncated rectangle"):
        read_cornell_grasps(f)
    assert len(read_cornell_grasps(f, on_error="skip").skipped) == 1
    # A non-finite corner is skipped like the reference's NaN, even in "raise" mode, and listed.
    g = parse_cornell_text("1 2\ninf 4\n5 6\n7 8\n")
    assert len(g.points) == 0 and g.skipped[0].line == 2


def test_cornell_rounds_half_to_even_like_python_round():
    g = parse_cornell_text("0.5 1.5\n2.5 -0.5\n3.49 3.51\n-1.5 4\n")
    # Python's round(): 0.5 -> 0, 1.5 -> 2, 2.5 -> 2, -0.5 -> 0, -1.5 -> -2; stored (row, col).
    np.testing.assert_array_equal(g.points[0], [[2, 0], [0, 2], [4, 3], [4, -2]])


def test_ocid_reads_cornell_style(tmp_path):
    f = tmp_path / "result_2018-08-20-11-22-33.txt"
    pts = grasp_to_points(np.array([[50.0, 80.0]]), np.array([0.3]), np.array([30.0]), [12.0])
    f.write_text("".join(f"{c:.3f} {r:.3f}\n" for r, c in pts[0]))
    g = read_ocid_grasps(f)
    np.testing.assert_array_equal(g.points, np.rint(pts))


def test_unknown_on_error_and_non_utf8(tmp_path):
    with pytest.raises(ValueError, match="on_error"):
        parse_cornell_text("", on_error="ignore")
    f = tmp_path / "bad.txt"
    f.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(GraspFormatError, match="UTF-8"):
        read_cornell_grasps(f)
