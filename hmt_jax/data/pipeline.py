"""grain input pipelines over the TFDS data sources: shuffled, multi-worker, checkpointable.

``make_task(config)`` is what training uses::

    task = make_task(config, workdir="runs/x")   # builds the dataset if needed, splits it
    it = task.train_iterator(num_epochs=config.optim.epochs, seed=config.seed)
    batch = next(it)                             # {"image": (B, S, S, C), "target": (B, S, S, 4)}
    state = it.get_state()                       # JSON-serialisable; it.set_state(state) resumes
    for eval_batch in task.eval_batches(pad_to_multiple=n_devices): ...

Train batches: ``image`` (B, S, S, C) float32, ``target`` (B, S, S, 4) float32
[pos, cos 2a, sin 2a, width / 150] (``hmt_jax.grasp.targets.training_targets``) and ``index``
(B,) int64 record index, with the
protocol's random rotation and zoom; ``B`` is always the full batch (the remainder of the last
epoch is dropped). Eval batches (no augmentation): ``image``, ``gt_points`` (B, M, 4, 2)
float32 (row, col) zero-padded to the batch's largest count rounded up to a multiple of 8,
``gt_count`` (B,) int32, ``rgb`` (B, S, S, 3) uint8, ``index`` (B,) int64 record index, and
``valid`` (B,) bool, False on the examples that pad the last batch to ``pad_to_multiple``.

Randomness: the shuffle (reshuffled every epoch) and each example's rotation / zoom derive
from ``seed`` and the element's position in the stream, so an iterator restored with
``set_state`` continues exactly where the saved one was, mid-epoch included, as long as it
was built with the same split, seed, batch size and worker count.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import grain
import numpy as np
import tensorflow_datasets as tfds

from hmt_jax.config import WIDTH_SCALE, Config
from hmt_jax.data import builders, splits, transforms
from hmt_jax.grasp.targets import training_targets

EVAL_POINTS_MULTIPLE = 8


class IndexedSource(grain.sources.RandomAccessDataSource):
    """The records ``indices`` of a TFDS data source, each dict gaining its record ``index``."""

    def __init__(self, source, indices):
        self._source = source
        self._indices = np.asarray(indices, np.int64)

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, i):
        idx = int(self._indices[i])
        ex = dict(self._source[idx])
        ex["index"] = idx
        return ex

    def __repr__(self) -> str:
        return f"IndexedSource({self._source!r}, {len(self)} records)"


class TrainTransform(grain.transforms.RandomMap):
    """Decoded example -> {"image", "target"} with a random protocol rotation and zoom."""

    def __init__(
        self,
        protocol: transforms.Protocol,
        modality: str,
        width_scale: float = WIDTH_SCALE,
        quality_target: str = "binary",
    ):
        self.protocol = protocol
        self.modality = modality
        self.width_scale = width_scale
        self.quality_target = quality_target

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        p = self.protocol
        k = int(rng.choice(p.rotations))
        z = float(rng.uniform(*p.zoom))
        rgb, depth, pts = transforms.apply(element, p, k, z)
        target = training_targets(
            pts, len(pts), (p.size, p.size), self.width_scale, self.quality_target
        )
        return {
            "image": transforms.network_input(rgb, depth, self.modality),
            "target": np.asarray(target, np.float32),
            "index": np.int64(element["index"]),
        }


class EvalTransform(grain.transforms.Map):
    """Decoded example -> un-augmented input, its rectangles in the input frame, and the RGB."""

    def __init__(self, protocol: transforms.Protocol, modality: str):
        self.protocol = protocol
        self.modality = modality

    def map(self, element: dict) -> dict:
        rgb, depth, pts = transforms.apply(element, self.protocol)
        return {
            "image": transforms.network_input(rgb, depth, self.modality),
            "gt_points": pts,
            "gt_count": np.int32(len(pts)),
            "rgb": rgb,
            "index": np.int64(element["index"]),
        }


@dataclasses.dataclass(frozen=True)
class EvalBatcher:
    """Stacks eval elements, zero-padding ``gt_points`` to a common count (multiple of 8)."""

    multiple: int = EVAL_POINTS_MULTIPLE

    def __call__(self, elements) -> dict:
        m = max(int(e["gt_count"]) for e in elements)
        m = -(-m // self.multiple) * self.multiple
        pts = np.zeros((len(elements), m, 4, 2), np.float32)
        for i, e in enumerate(elements):
            pts[i, : e["gt_count"]] = e["gt_points"]
        return {
            "image": np.stack([e["image"] for e in elements]),
            "gt_points": pts,
            "gt_count": np.array([e["gt_count"] for e in elements], np.int32),
            "rgb": np.stack([e["rgb"] for e in elements]),
            "index": np.array([e["index"] for e in elements], np.int64),
            "valid": np.ones(len(elements), bool),
        }


def pad_batch(batch: dict, size: int) -> dict:
    """Pad an eval batch to ``size`` rows by repeating row 0, with ``valid`` False there."""
    n = len(batch["index"])
    if n == size:
        return batch
    out = {}
    for k, v in batch.items():
        extra = np.repeat(v[:1], size - n, axis=0)
        if k == "valid":
            extra = np.zeros_like(extra)
        out[k] = np.concatenate([v, extra])
    return out


def _read_options(num_threads: int | None, buffer: int) -> grain.ReadOptions:
    return grain.ReadOptions(num_threads=num_threads or 4, prefetch_buffer_size=buffer)


def train_dataset(
    source,
    indices,
    protocol: transforms.Protocol,
    modality: str,
    batch_size: int,
    *,
    num_epochs: int | None = None,
    seed: int = 0,
    num_workers: int = 0,
    num_threads: int | None = None,
    shard: tuple[int, int] = (0, 1),
    width_scale: float = WIDTH_SCALE,
    quality_target: str = "binary",
) -> grain.IterDataset:
    """Shuffled (every epoch), augmented, batched train stream; ``num_epochs=None``: endless.

    ``width_scale``: width targets are ``clip(opening, 0, s) / s``; ``quality_target``: how
    a grasp's pixels are drawn in the quality map (both: ``training_targets``).

    ``num_workers > 0`` runs the decoding and augmentation in that many processes
    (``mp_prefetch``); its iterator state then records each worker's position.

    ``shard = (k, n)``: this is process k of n of a multi-process run, and ``batch_size`` is
    the global batch. Every process shuffles and augments the same global stream (same seed)
    and keeps its k-th block of ``batch_size / n`` examples of each global batch, so the
    processes read disjoint examples and their blocks, concatenated in process order (as
    ``jax.make_array_from_process_local_data`` does), are exactly the one-process batch.
    """
    k, n = shard
    if not 0 <= k < n or batch_size % n:
        raise ValueError(
            f"shard {shard}: process {k} of {n} must split the global batch of {batch_size} "
            "evenly; choose --batch-size as a multiple of the process count"
        )
    ds = (
        grain.MapDataset.source(IndexedSource(source, indices))
        .seed(seed)
        .shuffle()
        .repeat(num_epochs)
        .random_map(TrainTransform(protocol, modality, width_scale, quality_target))
        .batch(batch_size // n, drop_remainder=True)
    )
    if n > 1:
        ds = ds[k::n]
    # Elements are whole batches here, so a small buffer already keeps every thread busy.
    it = ds.to_iter_dataset(_read_options(num_threads, buffer=4))
    if num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return it


def eval_dataset(
    source,
    indices,
    protocol: transforms.Protocol,
    modality: str,
    batch_size: int,
    *,
    num_threads: int | None = None,
) -> grain.IterDataset:
    """The validation records in order, un-augmented, batched with :class:`EvalBatcher`."""
    ds = (
        grain.MapDataset.source(IndexedSource(source, indices))
        .map(EvalTransform(protocol, modality))
        .batch(batch_size, batch_fn=EvalBatcher())
    )
    return ds.to_iter_dataset(_read_options(num_threads, buffer=4))


@dataclasses.dataclass
class GraspTask:
    """A dataset split for one training run (one fold): sources, indices and loaders."""

    name: str
    source: Any  # random-access TFDS data source of the whole dataset
    train_indices: np.ndarray
    val_indices: np.ndarray
    protocol: transforms.Protocol
    modality: str
    batch_size: int
    eval_batch_size: int
    num_workers: int = 0
    num_threads: int | None = None
    width_scale: float = WIDTH_SCALE  # width targets: clip(opening, 0, s) / s
    quality_target: str = "binary"  # hmt_jax.grasp.targets.training_targets' ``quality``
    split_report: dict = dataclasses.field(default_factory=dict)
    build_summary: dict = dataclasses.field(default_factory=dict)
    # Per record, from the build: "image_id", "object_id", "groups" (see builders.GraspBuilder).
    records: dict = dataclasses.field(default_factory=dict)
    # Where training records come from when not ``source`` (fresh synthetic scenes).
    train_source: Any = None

    @property
    def train_size(self) -> int:
        return len(self.train_indices)

    @property
    def val_size(self) -> int:
        return len(self.val_indices)

    def train_dataset(
        self, num_epochs: int | None = None, seed: int = 0, shard: tuple[int, int] | None = None
    ) -> grain.IterDataset:
        """This process's part of the train stream (``shard`` default: the JAX process's)."""
        from hmt_jax import parallel

        return train_dataset(
            self.source if self.train_source is None else self.train_source,
            self.train_indices,
            self.protocol,
            self.modality,
            self.batch_size,
            num_epochs=num_epochs,
            seed=seed,
            num_workers=self.num_workers,
            num_threads=self.num_threads,
            shard=parallel.process_shard() if shard is None else shard,
            width_scale=self.width_scale,
            quality_target=self.quality_target,
        )

    def train_iterator(
        self, num_epochs: int | None = None, seed: int = 0, shard: tuple[int, int] | None = None
    ):
        """A checkpointable iterator over train batches (``get_state`` / ``set_state``)."""
        return iter(self.train_dataset(num_epochs, seed, shard))

    def eval_batches(
        self,
        pad_to_multiple: int = 1,
        batch_size: int | None = None,
        shard: tuple[int, int] = (0, 1),
    ):
        """Yields eval batches of the validation split; the last one padded (``valid``).

        ``shard = (k, n)``: only validation examples k, k + n, ... (process k of n)."""
        bs = batch_size or self.eval_batch_size
        bs = -(-bs // pad_to_multiple) * pad_to_multiple
        k, n = shard
        ds = eval_dataset(
            self.source,
            self.val_indices[k::n],
            self.protocol,
            self.modality,
            bs,
            num_threads=self.num_threads,
        )
        for batch in ds:
            yield pad_batch(batch, -(-len(batch["index"]) // pad_to_multiple) * pad_to_multiple)


# What the transforms read; other image / tensor features are left undecoded.
PIPELINE_FEATURES = ("rgb", "depth", "grasps", "image_id")


def pipeline_source(builder, split: str = builders.DEFAULT_SPLIT):
    """The builder's data source, decoding only :data:`PIPELINE_FEATURES` (masks and the
    like stay encoded bytes: a Jacquard mask alone costs ~10 ms to decode at 1024 px)."""
    skip = {
        k: tfds.decode.SkipDecoding()
        for k, f in builder.info.features.items()
        if k not in PIPELINE_FEATURES and isinstance(f, tfds.features.Image | tfds.features.Tensor)
    }
    return builder.as_data_source(split=split, decoders=skip)


def default_data_dir(workdir: str | Path | None = None) -> Path:
    """Where datasets are built when no ``data_dir`` is given: ``workdir/../tfds``."""
    if workdir is not None:
        return Path(workdir).expanduser().resolve().parent / "tfds"
    return Path("~/tensorflow_datasets").expanduser()


# The Config fields that make_task reads.
TASK_FIELDS = (
    "dataset",
    "dataset_config",
    "data_dir",
    "manual_dir",
    "modality",
    "split",
    "folds",
    "fold",
    "val_fraction",
    "image_size",
    "zoom",
    "train_scenes",
    "num_workers",
    "batch_size",
    "eval_batch_size",
    "seed",
    "width_scale",
    "quality_target",
)


def check_unique_ids(image_ids, where) -> None:
    """Raises ValueError if a record id occurs twice in the built dataset ``where``: an
    image-wise split could put one view in training and its copy in validation."""
    seen: dict[str, int] = {}
    dups = []
    for i, name in enumerate(image_ids):
        if name in seen:
            dups.append((name, seen[name], i))
        else:
            seen[name] = i
    if dups:
        name, a, b = dups[0]
        raise ValueError(
            f"{where}: {len(dups)} record(s) repeat an image id (e.g. {name!r}, records {a} and "
            f"{b}: a copy of its folder in the manual dir?), which an image-wise split can put "
            "on both sides: delete that folder to rebuild it (the builder skips the copies)"
        )


def make_task(config=None, *, workdir: str | Path | None = None, **overrides) -> GraspTask:
    """Build (if needed), load and split the dataset a run configuration asks for.

    ``config``: a ``hmt_jax.config.Config`` (None: its defaults), whose :data:`TASK_FIELDS`
    settings ``overrides`` (flat names) replace.
    """
    source = Config.create() if config is None else config
    cfg = {k: source.get(k) for k in TASK_FIELDS}
    cfg.update(overrides)
    name = cfg["dataset"]
    data_dir = Path(cfg["data_dir"]).expanduser() if cfg["data_dir"] else default_data_dir(workdir)
    from hmt_jax import parallel  # jax: not imported by the jax-free predictor's transforms

    with parallel.primary_first("data.prepare"):  # multi-host: built once, by process 0
        builder = builders.prepare(name, data_dir, cfg["manual_dir"], cfg["dataset_config"])
    meta = builder.info.metadata
    n = builder.info.splits[builders.DEFAULT_SPLIT].num_examples
    missing = [k for k in ("image_id", "object_id", "groups") if k not in meta]
    if missing:
        raise ValueError(
            f"{builder.data_dir} lacks the per-record metadata {missing} (built by an older "
            "builder?): delete that folder to rebuild it"
        )
    check_unique_ids(meta["image_id"], builder.data_dir)
    train, val, report = splits.split_indices(
        n,
        cfg["split"],
        groups=meta.get("groups") if cfg["split"] == "object" else None,
        folds=cfg["folds"],
        fold=cfg["fold"] or 0,
        val_fraction=cfg["val_fraction"],
        seed=cfg["seed"],
    )
    report.update(
        dataset=name, config=builder.builder_config.name if builder.builder_config else None
    )
    train_source = None
    if cfg["train_scenes"]:
        train_source, train = _fresh_scenes(builder, n, cfg["train_scenes"])
        report.update(train=len(train), train_source=repr(train_source))
    protocol = transforms.PROTOCOLS[name].with_size(cfg["image_size"])
    if cfg["zoom"] is not None:
        protocol = dataclasses.replace(protocol, zoom=tuple(cfg["zoom"]))
    return GraspTask(
        name=name,
        source=pipeline_source(builder),
        train_indices=train,
        val_indices=val,
        protocol=protocol,
        modality=cfg["modality"],
        batch_size=cfg["batch_size"],
        eval_batch_size=cfg["eval_batch_size"],
        num_workers=cfg["num_workers"],
        width_scale=cfg["width_scale"],
        quality_target=cfg["quality_target"],
        split_report=report,
        build_summary=builders.build_summary(builder),
        records={k: list(meta[k]) for k in ("image_id", "object_id", "groups")},
        train_source=train_source,
    )


def _fresh_scenes(builder, built: int, count: int):
    """-> (source, indices) of ``count`` new scenes of a synthetic builder's scene family,
    numbered after its ``built`` records so none is a validation scene."""
    from hmt_jax.data.synthetic import SceneSource

    scenes = getattr(builder.builder_config, "scenes", None)
    if scenes is None:
        raise ValueError(
            f"--train-scenes {count}: fresh scenes exist only for synthetic_grasp, "
            f"not {builder.name}"
        )
    return SceneSource(scenes, start=built, count=count), np.arange(count, dtype=np.int64)
