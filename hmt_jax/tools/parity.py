"""Parity checker: compare our implementations with recorded PyTorch/numpy reference outputs.

Usage::

    python -m hmt_jax.tools.parity tests/fixtures/*.npz

Each fixture is an ``.npz`` in the format of ``tests/fixtures/README.md``: a JSON ``meta``
entry whose ``kind`` picks the checker, ``input/*`` arrays the reference was called with,
``output/*`` what it returned, ``param/*`` torch ``state_dict`` entries and ``grad/*``
gradients of ``sum(output * cotangent)``. The checker runs our code on the inputs and prints
one line per file::

    PASS  grasp_iou_pairs   tests/fixtures/grasp_iou_pairs.npz  worst: iou mismatches 0/4000

Exit status: 0 if every file passes, 1 if any comparison fails, 2 if a file is unreadable, of
a kind we do not know, lacks an entry its checker needs, or its checker fails (the other
files are still checked). Checkers read shapes and configs from the fixture itself, so files
recorded with other seeds, sizes or counts work as well.

Closeness of float arrays is measured as ``max|got - want| / max(max|want|, tiny)``, the
worst absolute error relative to the array's scale: per-element relative error is meaningless
where the reference is close to zero (gradients often are), while a scale-free bound still
catches any real disagreement. Float32 module parity is held to about 1e-5 of that scale.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

# kind -> "module:function"; each function takes a Fixture and returns a list of Comparison.
# Imported lazily so that checking grasp fixtures never imports the model code (or JAX).
CHECKERS: dict[str, str] = {
    "grasp_iou_pairs": "hmt_jax.tools.checks_grasp:check_iou_pairs",
    "grasp_match": "hmt_jax.tools.checks_grasp:check_match",
    "grasp_postprocess": "hmt_jax.tools.checks_grasp:check_postprocess",
    "grasp_draw": "hmt_jax.tools.checks_grasp:check_draw",
    "jacquard_parse": "hmt_jax.tools.checks_grasp:check_jacquard_parse",
    "cornell_parse": "hmt_jax.tools.checks_grasp:check_cornell_parse",
    "selective_scan": "hmt_jax.tools.checks_ops:check_selective_scan",
    "swin_block": "hmt_jax.tools.checks_models:check_swin_block",
    "patch_merging": "hmt_jax.tools.checks_models:check_patch_merging",
    "ss2d": "hmt_jax.tools.checks_models:check_ss2d",
    "vss_block": "hmt_jax.tools.checks_models:check_vss_block",
    "double_conv": "hmt_jax.tools.checks_models:check_double_conv",
    "grconvnet_pretrained": "hmt_jax.tools.checks_pretrained:check_grconvnet_pretrained",
}


class FixtureError(Exception):
    """A fixture file that cannot be read or dispatched (exit status 2)."""


class _Section(dict):
    """A fixture's ``meta`` or its ``config``: a key a checker needs and the file lacks is a
    FixtureError naming the file, so that the other files are still checked."""

    def __init__(self, path: Path, name: str, items: dict):
        super().__init__(items)
        self._path, self._name = path, name

    def __missing__(self, key):
        raise FixtureError(f"{self._path}: {self._name} has no {key!r}")


@dataclasses.dataclass
class Fixture:
    path: Path
    meta: dict
    arrays: dict[str, np.ndarray]

    @property
    def kind(self) -> str:
        return self.meta["kind"]

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self.arrays[key]
        except KeyError:
            raise FixtureError(
                f"{self.path}: missing entry {key!r} for kind {self.kind!r}"
            ) from None

    def __contains__(self, key: str) -> bool:
        return key in self.arrays

    def group(self, prefix: str) -> dict[str, np.ndarray]:
        """Entries under ``prefix/`` with the prefix removed, e.g. ``group("param")``."""
        p = prefix.rstrip("/") + "/"
        return {k[len(p) :]: v for k, v in self.arrays.items() if k.startswith(p)}

    @property
    def config(self) -> dict:
        return _Section(self.path, "meta['config']", self.meta.get("config", {}))


@dataclasses.dataclass
class Comparison:
    """One compared quantity: ``error`` is a scale-relative error or a mismatch count."""

    name: str
    error: float
    tol: float
    unit: str = "rel"  # "rel" (scale-relative float error) or "mismatch" (count of n)
    n: int = 0

    @property
    def ok(self) -> bool:
        return bool(np.isfinite(self.error)) and self.error <= self.tol

    def describe(self) -> str:
        if self.unit == "mismatch":
            return f"{self.name} mismatches {int(self.error)}/{self.n}"
        return f"{self.name} {self.error:.2e} (tol {self.tol:.0e})"


def scale_error(got, want) -> float:
    """``max|got - want| / max|want|``; inf on a shape mismatch or any non-finite value."""
    got = np.asarray(got, dtype=np.float64)
    want = np.asarray(want, dtype=np.float64)
    if got.shape != want.shape:
        return float("inf")
    if want.size == 0:
        return 0.0
    if not (
        np.all(np.isfinite(got) == np.isfinite(want))
        and np.array_equal(np.isnan(got), np.isnan(want))
    ):
        return float("inf")
    fin = np.isfinite(want)
    if not fin.any():
        return 0.0
    scale = max(float(np.max(np.abs(want[fin]))), 1e-30)
    return float(np.max(np.abs(got[fin] - want[fin]))) / scale


def close(name: str, got, want, tol: float = 1e-5) -> Comparison:
    return Comparison(name, scale_error(got, want), tol)


def exact(name: str, got, want, tol: int = 0) -> Comparison:
    """Element-wise equality (NaN equals NaN); counts mismatching elements."""
    got = np.asarray(got)
    want = np.asarray(want)
    if got.shape != want.shape:
        return Comparison(name, float("inf"), tol, "mismatch", int(want.size))
    eq = got == want
    if np.issubdtype(want.dtype, np.floating):
        eq |= np.isnan(got) & np.isnan(want)
    return Comparison(name, float(np.count_nonzero(~eq)), tol, "mismatch", int(want.size))


def load_fixture(path: str | Path) -> Fixture:
    path = Path(path)
    if not path.is_file():
        raise FixtureError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):  # np.load would call any other file "pickled data"
        raise FixtureError(f"{path}: not an .npz file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any read failure is reported the same way
        raise FixtureError(f"{path}: cannot read as .npz ({type(e).__name__}: {e})") from None
    if "meta" not in arrays:
        raise FixtureError(f"{path}: no 'meta' entry; not a parity fixture")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as e:
        raise FixtureError(f"{path}: 'meta' is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or "kind" not in meta:
        raise FixtureError(f"{path}: 'meta' has no 'kind'")
    return Fixture(path, _Section(path, "meta", meta), arrays)


def checker_for(kind: str, path: str | Path = "") -> Callable[[Fixture], list[Comparison]]:
    if kind not in CHECKERS:
        where = f"{path}: " if path else ""
        raise FixtureError(
            f"{where}unknown fixture kind {kind!r}; known: {', '.join(sorted(CHECKERS))}"
        )
    module, _, fn = CHECKERS[kind].partition(":")
    return getattr(importlib.import_module(module), fn)


def check_file(path: str | Path) -> tuple[Fixture, list[Comparison]]:
    """Loads and checks one fixture. Raises FixtureError for unreadable or unknown files."""
    fx = load_fixture(path)
    comparisons = checker_for(fx.kind, path)(fx)
    if not comparisons:
        raise FixtureError(f"{path}: checker for {fx.kind!r} compared nothing")
    return fx, comparisons


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hmt_jax.tools.parity",
        description="Compare hmt_jax with recorded reference outputs (.npz fixtures).",
    )
    parser.add_argument("files", nargs="+", help="fixture files (.npz)")
    parser.add_argument("-v", "--verbose", action="store_true", help="print every comparison")
    args = parser.parse_args(argv)

    status = 0
    for f in args.files:
        try:
            fx, comps = check_file(f)
        except FixtureError as e:
            print(f"ERROR {e}")
            status = 2
            continue
        except Exception as e:  # noqa: BLE001 - one broken file must not hide the others
            print(f"ERROR {f}: the checker failed ({type(e).__name__}: {e})")
            status = 2
            continue
        failed = [c for c in comps if not c.ok]
        worst = failed[0] if failed else max(comps, key=lambda c: c.error / max(c.tol, 1e-30))
        verdict = "FAIL" if failed else "PASS"
        print(f"{verdict}  {fx.kind:<18} {f}  worst: {worst.describe()}")
        if args.verbose or failed:
            for c in comps:
                print(f"        {'ok ' if c.ok else 'BAD'} {c.describe()}")
        if failed and status == 0:
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
