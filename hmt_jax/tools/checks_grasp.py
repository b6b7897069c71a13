"""Parity checkers for the grasp fixture kinds (see hmt_jax/tools/parity.py).

Each takes a :class:`Fixture` and returns Comparisons. Sizes, counts and which entries exist
are read from the fixture, so recordings with other seeds, sizes or counts check the same way.
Raster IoU, success flags, peak positions, drawn maps and parsed integer corners must match
exactly; float maps to float32 precision (the reference computed them in float32 torch/numpy,
whose atan2 may differ from numpy's in the last bit).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from hmt_jax.grasp.decode_reference import detect_grasps, post_process
from hmt_jax.grasp.io import parse_cornell_text, read_jacquard_grasps
from hmt_jax.grasp.iou import rect_iou
from hmt_jax.grasp.match import match_grasps
from hmt_jax.grasp.targets import draw_grasp_maps
from hmt_jax.tools.parity import Comparison, Fixture, FixtureError, close, exact

# float32 maps: a few ulp of float32 (1.2e-7) relative to the map's scale.
F32_TOL = 1e-6
# Parsed float64 corners: the same float64 operations as the reference; allow last-bit
# differences of libm's sin/cos (1e-15 of the scale is ~5 ulp).
F64_TOL = 1e-12

REPO = Path(__file__).resolve().parents[2]
JACQUARD_ENV = "HMT_JACQUARD_ROOT"


def check_iou_pairs(fx: Fixture) -> list[Comparison]:
    got = rect_iou(_get(fx, "pred"), _get(fx, "gt"))
    return [exact("iou", got, _get(fx, "iou", "output"))]


def check_match(fx: Fixture) -> list[Comparison]:
    max_iou, success = match_grasps(
        _get(fx, "det"), _get(fx, "det_count"), _get(fx, "gt"), _get(fx, "gt_count")
    )
    return [
        exact("max_iou", max_iou, _get(fx, "max_iou", "output")),
        exact("success", success, _get(fx, "success", "output")),
    ]


def check_postprocess(fx: Fixture) -> list[Comparison]:
    raw = _get(fx, "raw")
    q, ang, width = post_process(raw)
    comps = []
    if _has(fx, "processed", "output"):
        want = _get(fx, "processed", "output")  # (P, 3, H, W) for the first P images
        n = len(want)
        for k, (name, got) in enumerate((("q", q), ("angle", ang), ("width", width))):
            comps.append(close(f"processed/{name}", got[:n], want[:, k], F32_TOL))
    keys = sorted(k for k in fx.arrays if re.fullmatch(r"(output/)?peaks_\d+", k))
    if not keys:
        raise FixtureError(f"{fx.path}: no peaks_<k> entry for kind {fx.kind!r}")
    for key in keys:
        want = fx[key]  # (N, k, 5)
        got = detect_grasps(q, ang, width, num_peaks=want.shape[1])
        name = key.rsplit("/", 1)[-1]
        comps.append(exact(f"{name}/position", got[..., :2], want[..., :2]))
        comps.append(close(f"{name}/angle,length,width", got[..., 2:], want[..., 2:], F32_TOL))
    return comps


def check_draw(fx: Fixture) -> list[Comparison]:
    want = _get(fx, "maps", "output")  # (N, 3, H, W)
    got = draw_grasp_maps(_get(fx, "gt"), _get(fx, "gt_count"), want.shape[-2:])
    return [
        exact(name, g, want[:, k])
        for k, (name, g) in enumerate(zip(("pos", "angle", "width"), got, strict=True))
    ]


def jacquard_root(fx: Fixture) -> Path:
    """Where the fixture's ``files`` are: $HMT_JACQUARD_ROOT, else
    ``../shared/data/jacquard_samples/Samples`` beside the repository, else the CWD."""
    files = fx.meta.get("files")
    if not files:
        raise FixtureError(f"{fx.path}: meta has no 'files' list for kind {fx.kind!r}")
    candidates = []
    if os.environ.get(JACQUARD_ENV):
        candidates.append(Path(os.environ[JACQUARD_ENV]))
    candidates += [REPO.parent / "shared" / "data" / "jacquard_samples" / "Samples", Path.cwd()]
    for root in candidates:
        if all((root / f).is_file() for f in files):
            return root
    tried = ", ".join(str(c) for c in candidates)
    raise FixtureError(
        f"{fx.path}: the Jacquard files it names (e.g. {files[0]}) are not under any of: "
        f"{tried}; set {JACQUARD_ENV} to the folder that holds them (jacquard_samples/Samples)"
    )


def _jacquard_scale(name: str, path) -> float:
    if name == "full":
        return 1.0
    m = re.fullmatch(r"scaled_(\d+)", name)
    if not m:
        raise FixtureError(f"{path}: unknown Jacquard entry {name!r} (want full or scaled_<px>)")
    return int(m.group(1)) / 1024  # Jacquard images are 1024 px; scaled_224 is 224/1024


def check_jacquard_parse(fx: Fixture) -> list[Comparison]:
    root = jacquard_root(fx)
    comps = []
    for i, rel in enumerate(fx.meta["files"]):
        entries = {k.rsplit("/", 1)[-1]: v for k, v in fx.group(f"points/{i}").items()}
        if not entries:
            raise FixtureError(f"{fx.path}: no points/{i}/* entries for {rel}")
        for name, want in sorted(entries.items()):
            got = read_jacquard_grasps(root / rel, scale=_jacquard_scale(name, fx.path))
            comps.append(close(f"points/{i}/{name}", got.points, want, F64_TOL))
    return comps


def check_cornell_parse(fx: Fixture) -> list[Comparison]:
    texts = fx.meta.get("texts")
    if texts is None:
        raise FixtureError(f"{fx.path}: meta has no 'texts' for kind {fx.kind!r}")
    comps = []
    skip_diff = 0
    for i, text in enumerate(texts):
        # The reference skips any rectangle it cannot convert; so do we here, and count them.
        got = parse_cornell_text(text, f"{fx.path}:texts[{i}]", on_error="skip")
        want = fx[f"points/{i}"]
        comps.append(exact(f"points/{i}", got.points, want))
        groups = -(-len(text.rstrip().splitlines()) // 4) if text.strip() else 0
        skip_diff += abs(len(got.skipped) - (groups - len(want)))
    comps.append(Comparison("skipped rectangles", float(skip_diff), 0, "mismatch", len(texts)))
    return comps


def _has(fx: Fixture, name: str, prefix: str = "input") -> bool:
    return f"{prefix}/{name}" in fx or name in fx


def _get(fx: Fixture, name: str, prefix: str = "input") -> np.ndarray:
    """``prefix/name`` if present, else the bare ``name`` (the grasp fixtures use bare names)."""
    return fx[f"{prefix}/{name}"] if f"{prefix}/{name}" in fx else fx[name]
