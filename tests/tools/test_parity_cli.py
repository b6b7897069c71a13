"""The parity CLI on the grasp fixtures, run in-process through parity.main."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from hmt_jax.testing import FIXTURES, JACQUARD_SAMPLES
from hmt_jax.tools import parity

GRASP = [
    "grasp_iou_pairs.npz",
    "grasp_match.npz",
    "grasp_postprocess.npz",
    "grasp_draw.npz",
    "cornell_parse.npz",
]


def _rewrite(src, dst, **changes):
    """Copies a fixture to dst with some entries replaced (meta as a dict)."""
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        arrays[k] = np.array(json.dumps(v)) if k == "meta" else v
    np.savez(dst, **arrays)
    return dst


def test_grasp_fixtures_pass(capsys):
    files = [str(FIXTURES / f) for f in GRASP]
    assert parity.main(files) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(files)
    for line, f in zip(out, files, strict=True):
        assert line.startswith("PASS") and f in line


@pytest.mark.parametrize("how", ["env", "beside_repo", "cwd"])
def test_jacquard_fixture_passes(jacquard_samples, capsys, monkeypatch, tmp_path, how):
    from hmt_jax.tools import checks_grasp

    samples = jacquard_samples / "Samples"
    monkeypatch.delenv("HMT_JACQUARD_ROOT", raising=False)
    if how == "env":
        monkeypatch.setenv("HMT_JACQUARD_ROOT", str(samples))
        monkeypatch.setattr(checks_grasp, "REPO", tmp_path / "repo")  # default root absent
    elif how == "cwd":
        monkeypatch.setattr(checks_grasp, "REPO", tmp_path / "repo")
        monkeypatch.chdir(samples)
    elif checks_grasp.REPO.parent / "shared" != JACQUARD_SAMPLES.parent.parent:
        pytest.skip("HMT_SHARED points elsewhere than ../shared")
    assert parity.main([str(FIXTURES / "jacquard_parse.npz")]) == 0
    assert capsys.readouterr().out.startswith("PASS  jacquard_parse")


def test_jacquard_missing_files_is_a_clear_error(tmp_path, capsys, monkeypatch):
    with np.load(FIXTURES / "jacquard_parse.npz") as z:
        meta = json.loads(str(z["meta"]))
    meta["files"] = ["no_such_object/0_no_such_object_grasps.txt"] + meta["files"][1:]
    f = _rewrite(FIXTURES / "jacquard_parse.npz", tmp_path / "j.npz", meta=meta)
    monkeypatch.setenv("HMT_JACQUARD_ROOT", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    assert parity.main([str(f)]) == 2
    out = capsys.readouterr().out
    assert out.startswith("ERROR") and "HMT_JACQUARD_ROOT" in out and "no_such_object" in out


@pytest.mark.parametrize(
    "name, key, corrupt",
    [
        ("grasp_iou_pairs.npz", "iou", lambda a: np.where(np.arange(a.size) == 7, 0.5, a)),
        ("grasp_match.npz", "success", lambda a: ~a),
        ("grasp_draw.npz", "maps", lambda a: a * np.float32(1.0001)),
        ("grasp_postprocess.npz", "peaks_1", lambda a: a + np.array([1, 0, 0, 0, 0])),
    ],
)
def test_corrupted_fixture_fails_with_exit_1(tmp_path, capsys, name, key, corrupt):
    with np.load(FIXTURES / name) as z:
        bad = corrupt(z[key])
    f = _rewrite(FIXTURES / name, tmp_path / name, **{key: bad})
    assert parity.main([str(f)]) == 1
    out = capsys.readouterr().out
    assert out.startswith("FAIL") and "BAD" in out


def test_other_sizes_are_read_from_the_file(tmp_path, capsys):
    # A subset with other counts, as a recording with another seed or size would have.
    with np.load(FIXTURES / "grasp_match.npz") as z:
        arrays = {k: z[k] for k in z.files}
    sub = {k: (v if k == "meta" else v[:37, ...]) for k, v in arrays.items()}
    sub["gt"] = sub["gt"][:, :20]
    sub["gt_count"] = np.minimum(sub["gt_count"], 20)
    f = tmp_path / "m.npz"
    np.savez(f, **sub)
    # Cutting ground truth changes the truth: recompute the expected values by the plain twin.
    from hmt_jax.grasp.match import match_grasps_reference

    mi, su = match_grasps_reference(sub["det"], sub["det_count"], sub["gt"], sub["gt_count"])
    _rewrite(f, f, max_iou=mi, success=su)
    assert parity.main(["-v", str(f)]) == 0
    out = capsys.readouterr().out
    assert "max_iou mismatches 0/111" in out and "success mismatches 0/37" in out


def test_unknown_kind_and_unreadable_file_exit_2(tmp_path, capsys):
    with np.load(FIXTURES / "grasp_draw.npz") as z:
        meta = json.loads(str(z["meta"]))
    meta["kind"] = "grasp_teleport"
    unknown = _rewrite(FIXTURES / "grasp_draw.npz", tmp_path / "u.npz", meta=meta)
    garbage = tmp_path / "g.npz"
    garbage.write_bytes(b"not a zip file")
    good = tmp_path / "ok.npz"
    shutil.copy(FIXTURES / "grasp_iou_pairs.npz", good)
    assert parity.main([str(good), str(unknown)]) == 2
    assert parity.main([str(garbage)]) == 2
    assert parity.main([str(tmp_path / "missing.npz")]) == 2
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("PASS")
    assert out[1].startswith("ERROR") and "grasp_teleport" in out[1]
    assert out[2].startswith("ERROR") and "g.npz" in out[2]
    assert out[3].startswith("ERROR") and "missing.npz" in out[3]


def test_bad_files_are_named_and_the_others_still_checked(tmp_path, capsys):
    notes = tmp_path / "notes.npz"
    notes.write_text("not numpy at all")
    with np.load(FIXTURES / "grasp_draw.npz") as z:
        meta = json.loads(str(z["meta"]))
    unknown = _rewrite(FIXTURES / "grasp_draw.npz", tmp_path / "u.npz", meta={**meta, "kind": "x"})
    with np.load(FIXTURES / "double_conv_0.npz") as z:
        meta = json.loads(str(z["meta"]))
    del meta["config"]["cin"]
    no_key = _rewrite(FIXTURES / "double_conv_0.npz", tmp_path / "k.npz", meta=meta)
    good = str(FIXTURES / "grasp_iou_pairs.npz")
    assert parity.main([str(notes), str(unknown), str(no_key), good]) == 2
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"ERROR {notes}: not an .npz file (not a zip archive)"
    assert out[1].startswith(f"ERROR {unknown}: unknown fixture kind 'x'")
    assert out[2] == f"ERROR {no_key}: meta['config'] has no 'cin'"
    assert out[3].startswith("PASS") and len(out) == 4
