"""The repository's TFDS builders (``data/<name>/``): loading them by name, building, reading.

TFDS 4.9.10 builds and reads ``array_record`` datasets without TensorFlow, with three
caveats this module handles for every builder (:class:`GraspBuilder`):

- ``DatasetBuilder.code_path`` touches ``importlib_resources``, which tfds imports but no
  longer declares for Python >= 3.9 (tensorflow/datasets#11212); we return the builder
  file's path directly, which is what tfds computes when that import works.
- ``tfds.features.Image`` encodes numpy arrays through a TensorFlow graph; builders pass it
  PNG bytes (``raw.encode_png``) instead. Decoding uses OpenCV, no TensorFlow.
  Depth is a float32 ``Tensor`` with zlib encoding (pure numpy).
- Records are written in key order (``disable_shuffling``) so that record ``i`` is the
  ``i``-th generated example; the builder stores per-record ``image_id`` / ``object_id`` /
  group lists and the build summary (counted skips) in ``info.metadata``, which lets the
  split code work from metadata without decoding a single image.

Typical use::

    from hmt_jax.data import prepare, data_source
    builder = prepare("cornell", data_dir="~/tfds", manual_dir="~/datasets/cornell")
    src = data_source("cornell", data_dir="~/tfds")   # random access, numpy dicts
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import logging
from pathlib import Path
from typing import Any

import tensorflow_datasets as tfds
from etils import epath

from hmt_jax.cli import UserError

log = logging.getLogger(__name__)

BUILDERS = ("synthetic_grasp", "cornell", "jacquard", "ocid_grasp", "sim_grasp")
DEFAULT_SPLIT = "train"  # every builder writes one split; train/val come from hmt_jax.data.splits


class GraspBuilder:
    """Mixin of this repository's builders.

    ``class Builder(GraspBuilder, tfds.core.GeneratorBasedBuilder)``

    Gives array_record by default, the TensorFlow-free ``code_path``, the package folder as
    metadata path (README.md / CITATIONS.bib beside the builder), and a :class:`BuildSummary`.
    """

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # Read README.md / CITATIONS.bib from the builder's own folder, however it was imported.
        cls.pkg_dir_path = epath.Path(inspect.getfile(cls)).parent

    @tfds.core.utils.classproperty
    @classmethod
    def code_path(cls) -> epath.Path:  # see module docstring (tensorflow/datasets#11212)
        return epath.Path(inspect.getfile(cls))

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("file_format", "array_record")
        super().__init__(*args, **kwargs)
        self.summary = BuildSummary(self.name)

    def _check_manual_dir(self, dl_manager, required: tuple[str, ...] = ()) -> Path:
        """The manual dir; raises with the instructions if it or a ``required`` entry is missing."""
        try:
            manual = dl_manager.manual_dir
        except AssertionError:  # tfds's message repeats the instructions: say it once
            given = getattr(dl_manager, "_manual_dir", None)
            what = (
                f"manual dir {given} does not exist or is empty"
                if given
                else "no manual dir given (--manual-dir)"
            )
            raise FileNotFoundError(
                f"{self.name}: {what}.\n{self.MANUAL_DOWNLOAD_INSTRUCTIONS}"
            ) from None
        manual = Path(manual)
        if not manual.is_dir():
            raise FileNotFoundError(
                f"{self.name}: manual dir {manual} does not exist.\n"
                f"{self.MANUAL_DOWNLOAD_INSTRUCTIONS}"
            )
        for name in required:
            if not (manual / name).exists():
                raise FileNotFoundError(
                    f"{self.name}: {manual / name} not found in the manual dir.\n"
                    f"{self.MANUAL_DOWNLOAD_INSTRUCTIONS}"
                )
        return manual

    def _finish(self, records: dict[str, list]) -> None:
        """Store per-record lists and the build summary in the dataset's metadata and log it.

        ``records`` holds, for record ``i`` in order: ``image_id``, ``object_id`` (-1 if
        unknown) and ``groups`` (what an object-wise split keeps together).
        """
        n = self.summary.written
        missing = {"image_id", "object_id", "groups"} - set(records)
        if missing:
            raise AssertionError(f"builder metadata lacks {sorted(missing)}")
        for key, values in records.items():
            if len(values) != n:
                raise AssertionError(f"metadata {key}: {len(values)} values for {n} records")
            self.info.metadata[key] = list(values)
        self.info.metadata["build_summary"] = self.summary.as_dict()
        self.summary.log()
        if n == 0:
            raise ValueError(f"{self.name}: no example could be built. {self.summary.describe()}")


@dataclasses.dataclass
class Skip:
    path: str
    reason: str


class BuildSummary:
    """Counts what a build wrote and every example it skipped (with the file and the reason)."""

    def __init__(self, name: str):
        self.name = name
        self.written = 0
        self.skipped: list[Skip] = []
        self.skipped_lines: list[dict] = []  # annotation rectangles/lines left out (path, line)
        self.notes: dict[str, Any] = {}  # e.g. counts of dropped annotation lines

    def skip(self, path, reason: str) -> None:
        self.skipped.append(Skip(str(path), reason))
        log.warning("%s: skipping %s: %s", self.name, path, reason)

    def skip_lines(self, skipped) -> None:
        """Record the rectangles an annotation reader left out (``hmt_jax.grasp.io.Skipped``)."""
        for sk in skipped:
            self.skipped_lines.append({"path": sk.path, "line": sk.line, "reason": sk.reason})

    def count(self, key: str, n: int = 1) -> None:
        self.notes[key] = self.notes.get(key, 0) + n

    def as_dict(self) -> dict[str, Any]:
        return {
            "written": self.written,
            "skipped": len(self.skipped),
            "skipped_examples": [dataclasses.asdict(s) for s in self.skipped],
            "skipped_rectangles": len(self.skipped_lines),
            "skipped_rectangle_lines": self.skipped_lines,
            **self.notes,
        }

    def describe(self) -> str:
        s = f"{self.name}: wrote {self.written} examples, skipped {len(self.skipped)}"
        if self.skipped_lines:
            s += f", left out {len(self.skipped_lines)} annotation rectangles"
        if self.notes:
            s += " (" + ", ".join(f"{k}: {v}" for k, v in sorted(self.notes.items())) + ")"
        for sk in self.skipped[:20]:
            s += f"\n  skipped {sk.path}: {sk.reason}"
        if len(self.skipped) > 20:
            s += f"\n  ... and {len(self.skipped) - 20} more (see metadata.json)"
        for sk in self.skipped_lines[:20]:
            s += f"\n  left out {sk['path']} line {sk['line']}: {sk['reason']}"
        if len(self.skipped_lines) > 20:
            s += f"\n  ... and {len(self.skipped_lines) - 20} more lines (see metadata.json)"
        return s

    def log(self) -> None:
        # Anything left out is shown (WARNING reaches the terminal; INFO does not by default).
        bad = self.skipped or self.skipped_lines
        log.warning(self.describe()) if bad else log.info(self.describe())


def builder_class(name: str) -> type:
    """The ``Builder`` of ``data/<name>/<name>_dataset_builder.py`` (registers it with tfds).

    The repository's ``data/`` folder is installed as the package ``hmt_jax.datasets``
    (pyproject.toml), so the builders load the same way from a clone and from a wheel."""
    if name not in BUILDERS:
        raise ValueError(f"unknown dataset {name!r}: choose from {BUILDERS}")
    module = importlib.import_module(f"hmt_jax.datasets.{name}.{name}_dataset_builder")
    return module.Builder


def load_builder(
    name: str, data_dir: str | Path | None = None, config: str | None = None, **kwargs
):
    """A builder instance for dataset ``name`` (optionally a builder ``config`` name)."""
    cls = builder_class(name)
    if data_dir is not None:
        kwargs["data_dir"] = str(Path(data_dir).expanduser())
    return cls(config=config, **kwargs)


def prepare(
    name: str,
    data_dir: str | Path | None = None,
    manual_dir: str | Path | None = None,
    config: str | None = None,
    **kwargs,
):
    """Build dataset ``name`` into ``data_dir`` (a no-op if already built) -> the builder.

    Two processes building the same dataset into one ``data_dir`` (two first runs started
    together) take turns: the second waits for the first and then reuses what it built,
    instead of failing on tfds's final rename with "Cannot rename ... already exists"."""
    import multiprocessing

    from hmt_jax.files import exclusive_lock

    if getattr(multiprocessing.current_process(), "_inheriting", False):
        # A spawned worker re-running an unguarded main script: it would wait on the build
        # lock its parent holds (or spawn workers of its own), and the parent on it, forever.
        raise UserError(
            f"{name}: a worker process is re-running the script that builds the dataset "
            "(spawned workers import the main script): put that script's code under "
            "if __name__ == '__main__':"
        )
    builder = load_builder(name, data_dir, config, **kwargs)
    dl_config = tfds.download.DownloadConfig(
        manual_dir=str(Path(manual_dir).expanduser()) if manual_dir is not None else None
    )
    if builder.data_path.exists():
        return builder
    version_dir = Path(builder.data_dir)
    # Beside the version folders, under a name tfds never takes for a version.
    lock = version_dir.parent / f".build-{version_dir.name}.lock"
    what = f"building {builder.info.full_name} into {data_dir or 'the default data dir'}"
    with exclusive_lock(lock, what) as waited:
        if waited:  # built meanwhile: a builder that reads that build's info
            builder = load_builder(name, data_dir, config, **kwargs)
        try:
            builder.download_and_prepare(download_config=dl_config)
        except FileExistsError:
            # No flock on this filesystem and another build renamed its folder first: the
            # data is that build's, complete.
            if not builder.data_path.exists():
                raise
            log.warning(f"{builder.data_dir}: built meanwhile by another process; using it")
            builder = load_builder(name, data_dir, config, **kwargs)
    return builder


def data_source(
    name: str,
    data_dir: str | Path | None = None,
    config: str | None = None,
    split: str = DEFAULT_SPLIT,
    manual_dir: str | Path | None = None,
    build: bool = True,
):
    """Random-access source of decoded examples (numpy dicts) of a built dataset.

    With ``build`` the dataset is prepared first if missing (needs ``manual_dir`` for the real
    datasets). Equivalent to ``tfds.data_source(f"{name}/{config}", data_dir=...)`` once the
    builder module is imported.
    """
    if build:
        builder = prepare(name, data_dir, manual_dir, config)
    else:
        builder = load_builder(name, data_dir, config)
    return builder.as_data_source(split=split)


def build_summary(builder) -> dict[str, Any]:
    """The build summary (written / skipped counts and reasons) stored with a built dataset."""
    return dict(builder.info.metadata.get("build_summary", {}))
