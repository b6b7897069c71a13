"""The one configuration object of a training / evaluation run, with per-dataset presets.

Run the embedded default (procedural RGB-D scenes, ``small`` model with ``EMBEDDED_HMT``'s
cheaper SSM, grasps ordered by quality x slack; no download; within 15 minutes on a 2-core
CPU; what it reaches: docs/results.md)::

    python train.py

or a paper protocol, e.g. Cornell 5-fold image-wise cross-validation::

    python train.py --dataset cornell --manual-dir ~/datasets/cornell

In code::

    from hmt_jax.config import Config
    from hmt_jax.train.trainer import train_and_evaluate
    cfg = Config.for_dataset("jacquard", manual_dir="...", preset="paper")
    cfg.optim.lr, cfg.model.name, cfg.data.split, cfg.eval.rank   # the four parts
    report = train_and_evaluate(cfg, "runs/jacquard")

``Config.for_dataset`` applies the paper's optimiser settings for the dataset
(``DATASET_DEFAULTS``), then any override, by the flags' flat names (``lr=...``); every
setting can be overridden.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

_EMBEDDED = dict(
    lr=1e-3,
    lr_schedule="cosine",
    batch_size=2,
    epochs=5,
    max_steps_per_epoch=320,
    loss="positive",
    width_weight=5.0,
    rank="slack",
    zoom=(1.0, 1.0),
    folds=1,
    val_fraction=0.1,
)
# The paper's protocols (Sec. IV-A): optimiser, batch, epochs, split; then the embedded sets'.
DATASET_DEFAULTS: dict[str, dict[str, Any]] = {
    "cornell": dict(lr=2e-4, batch_size=8, epochs=100, folds=5, split="image"),
    "jacquard": dict(lr=1e-3, batch_size=8, epochs=200, folds=1, val_fraction=0.1, split="image"),
    "ocid_grasp": dict(lr=1e-3, batch_size=8, epochs=80, folds=5, split="image"),
    # Ours: sized so that `python train.py` (the small HMT with EMBEDDED_HMT's cheaper SSM) on
    # a 2-core CPU stays within 15 minutes: 5 rounds of 320 steps of 2 images (3200 images),
    # each ended by a validation pass, warm-up and cosine decay. Against GR-ConvNet's recipe
    # (plain mean loss, zoom augmentation, here with batch 8): the positive-pixel means of the
    # angle and width maps (the plain mean left the angle unlearnt), the width map's terms
    # weighted 5x (its errors were the first failure cause), no zoom (it biased the openings),
    # steps of a quarter of the batch, the steps a cheaper SSM buys, and grasps ordered by
    # quality x slack (by quality alone the top-1 drifted onto the widest grasps, the
    # metric's least tolerant, and longer runs ended lower) (measured gains: docs/results.md,
    # "Training levers"). --max-steps-per-epoch 0: full epochs.
    "synthetic_grasp": _EMBEDDED,
    # Physics-labelled benchmark scenes (data/sim_grasp): the synthetic set's settings, so the
    # two train alike, except the ranking: "slack" was measured on the synthetic set only (the
    # sim_grasp results in docs/results.md rank by quality); --split object keeps each object
    # (isolated) or object pool (clutter) on one side.
    "sim_grasp": dict(_EMBEDDED, rank="quality"),
}
EMBEDDED_DATASETS = ("synthetic_grasp", "sim_grasp")

# The embedded default's network on top of the small preset: a cheaper SSM (state size 4
# instead of 16, inner width 1x instead of 2x) makes a train step 40% cheaper, spent on more
# steps in the 15-minute budget (docs/results.md, "Training levers"). Applied by for_dataset
# on the embedded datasets with --model hmt and the small preset only; a value given wins.
EMBEDDED_HMT = dict(d_state=4, ssm_expand=1)

# The HMT presets' input sizes (hmt_jax.models.hmt.HMTConfig.preset); baselines take any.
PRESET_IMAGE_SIZE = {"paper": 224, "small": 224, "tiny": 64}
PRESETS = tuple(PRESET_IMAGE_SIZE)
# The selective-scan implementations (hmt_jax.ops.IMPLS, and "auto"), named here so that a
# bad --scan-impl is refused before the dataset is built (tests check the two agree).
SCAN_IMPLS = ("auto", "reference", "associative", "chunked", "fused", "native", "pallas")
MODALITY_CHANNELS = {"rgbd": 4, "rgb": 3, "d": 1}  # channels: depth, R, G, B
MODALITIES = tuple(MODALITY_CHANNELS)
SPLITS = ("image", "object")
MODELS = ("hmt", "grconvnet", "ggcnn2")
IOU_MODES = ("raster", "polygon")
LR_SCHEDULES = ("constant", "cosine")
# hmt_jax.models.loss.LOSS_WEIGHTINGS: "mean" (the paper's), "positive" (ours, see loss.py).
LOSS_WEIGHTINGS = ("mean", "positive")
# How a grasp's pixels are drawn in the quality target (hmt_jax.grasp.targets): "binary" (1, the
# reference's) or "opening" (ours: 1 - opening / width_scale, falling to 0 at the gripper's
# maximum).
QUALITY_TARGETS = ("binary", "opening")
# What orders the detector's grasps (hmt_jax.grasp.decode_reference.rerank): "quality" (the
# reference's) or "slack" (ours: the best quality peaks by quality x (1 - opening / scale)).
RANKINGS = ("quality", "slack")
# The network's width output is the gripper opening / WIDTH_SCALE px (targets clip the opening
# to [0, WIDTH_SCALE] first): 150, as the reference's post-processing (its released GR-ConvNets
# trained with 112). The default of Config.data.width_scale and of every width_scale argument.
WIDTH_SCALE = 150.0
# The rectangle metric (Jiang et al. 2011; GR-ConvNet's evaluation): a grasp is correct when its
# angle is within ANGLE_THRESHOLD rad of a ground-truth rectangle's and their Jaccard index is
# above IOU_THRESHOLD. The defaults of Config.eval.iou_threshold and of every threshold argument.
ANGLE_THRESHOLD = math.pi / 6
IOU_THRESHOLD = 0.25


def _flag(field: str) -> str:
    return "--" + field.replace("_", "-")


# Each Config field with a fixed set of values, and the set (an error names them).
CHOICES = {
    "dataset": tuple(DATASET_DEFAULTS),
    "modality": MODALITIES,
    "split": SPLITS,
    "model": MODELS,
    "preset": PRESETS,
    "scan_impl": SCAN_IMPLS,
    "iou_mode": IOU_MODES,
    "lr_schedule": LR_SCHEDULES,
    "loss": LOSS_WEIGHTINGS,
    "quality_target": QUALITY_TARGETS,
    "rank": RANKINGS,
}
# Help of the Config fields a command line sets: train.py, evaluate.py and
# ``python -m hmt_jax.experiments`` make their flags from these with ``add_config_flags``, so
# a flag's type, choices and help are written once, here.
FIELD_HELP = {
    "dataset_config": "TFDS builder config (e.g. jacquard: perfect|stereo)",
    "manual_dir": "folder holding the downloaded raw dataset",
    "data_dir": "where built TFDS datasets are kept (default: <workdir>/../tfds)",
    "modality": "input: d (depth), rgb or rgbd",
    "split": "image-wise or object-wise split",
    "fold": "train only this fold (0-based) of --folds",
    "folds": "k of k-fold cross-validation (1: one split)",
    "val_fraction": "validation share of the scenes when --folds is 1",
    "image_size": "network input side (default: the preset's)",
    "model": "the network",
    "preset": "HMT size preset",
    "scan_impl": "selective-scan implementation (default auto)",
    "use_cnn": "HMT ablation: without the CNN encoder branch",
    "use_transformer": "HMT ablation: without the Swin Transformer branch",
    "use_mamba": "HMT ablation: without the Mamba (VSS) branch",
    "use_skips": "HMT ablation: without the decoder's skip connections",
    "d_state": "HMT: SSM state size (default: the preset's)",
    "ssm_expand": "HMT: VSS inner width / block width (default: the preset's)",
    "epochs": "training epochs (rounds)",
    "batch_size": "training batch size",
    "eval_batch_size": "evaluation batch size",
    "lr": "Adam learning rate",
    "lr_schedule": "constant (paper) or cosine",
    "loss": "mean: plain mean smooth L1 (the paper protocols'); positive: plus the angle/width "
    "mean over grasp pixels (synthetic_grasp's default)",
    "width_weight": "multiplies the width map's loss terms (1: the paper protocols' equal "
    "weights; synthetic_grasp's default 5)",
    "rank": "what the top-k peaks rank: quality (the paper protocols') or slack (quality x "
    "(1 - opening / width scale), synthetic_grasp's default); validation, evaluation and "
    "the exports rank alike",
    "quality_target": "the quality map on grasp pixels: binary (1, the paper protocols') or "
    "opening (1 - opening / width scale, synthetic_grasp's default)",
    "zoom": "training zoom range (1 1: none, the evaluation's scale; synthetic_grasp's "
    "default); the paper protocols': their loaders' 0.5 1",
    "train_scenes": "synthetic_grasp: train on N new scenes rendered on the fly (0: the built "
    "split)",
    "seed": "random seed (initialisation, data order, split)",
    "num_workers": "grain worker processes",
    "max_steps_per_epoch": "truncate epochs (quick checks)",
    "checkpoint_every_steps": "also checkpoint every N steps (0: at each epoch's end only)",
    "iou_mode": "rectangle IoU: raster (the reference's) or polygon (exact)",
    "num_grasps": "top-k grasps per image (default 1: the protocol's top-1)",
    "init_weights": "grconvnet: start from a weights file (.npz, hmt_jax.models.weights)",
    "channel_size": "grconvnet width (default 32 or the file's)",
    "dropout": "grconvnet head dropout (default 0.1 or the file's)",
    "width_scale": "width targets clip(opening, 0, s) / s and predictions x s (default 150; "
    "the authors' released GR-ConvNets were trained with 112)",
}


def add_config_flags(parser, fields, help: dict[str, str] | None = None) -> None:
    """Adds ``--<field>`` for each of ``fields`` (Config field names) to an argparse parser:
    type from the field's annotation, choices from ``CHOICES``, help from ``FIELD_HELP``
    (``help`` overrides it per field). The flags default to None (not given: the dataset's
    default, ``Config.for_dataset``); a True-by-default bool ``use_<part>`` becomes
    ``--no-<part>``, and the zoom pair ``--zoom LO HI``."""
    types = {flat: f.type for flat, (_, f) in _FIELDS.items()} | {"seed": "int"}
    for name in fields:
        if name not in types:
            raise ValueError(f"add_config_flags: {name!r} is not a Config field")
        text = (help or {}).get(name, FIELD_HELP[name])
        kind = types[name].replace(" | None", "")
        if kind == "bool":
            parser.add_argument(
                "--no-" + name.removeprefix("use_").replace("_", "-"),
                dest=name, action="store_const", const=False, help=text,
            )  # fmt: skip
        elif kind == "tuple[float, float]":
            parser.add_argument(_flag(name), type=float, nargs=2, metavar=("LO", "HI"), help=text)
        else:
            parser.add_argument(
                _flag(name), type={"int": int, "float": float, "str": str}[kind],
                choices=CHOICES.get(name), help=text,
            )  # fmt: skip


# Each integer Config field with a lower bound (None, where a field allows it: unset).
AT_LEAST = {
    "train_scenes": 0,
    "folds": 1,
    "epochs": 1,
    "batch_size": 1,
    "eval_batch_size": 1,
    "num_grasps": 1,
    "max_steps_per_epoch": 0,
    "checkpoint_every_steps": 0,
    "num_workers": 0,
    "keep_checkpoints": 1,
    "max_consecutive_nonfinite": 1,
    "image_size": 1,
    "d_state": 1,
    "ssm_expand": 1,
}


def _field(default, *, only: str | None = None, resumable: bool = False):
    """A part's field. ``only``: the one network it applies to (a flag given with another
    ``--model`` is refused); ``resumable``: a change that alters how a run is carried out,
    not what it computes (where data lives, how it is read, how often checkpoints are kept,
    the evaluation batch, which fold of the same protocol a command trains), so a run may
    resume with it changed."""
    return dataclasses.field(default=default, metadata={"only": only, "resumable": resumable})


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What the network learns from and is scored on: the dataset, its split, the training
    augmentation and the targets drawn from its grasps."""

    dataset: str = "synthetic_grasp"
    dataset_config: str | None = None  # TFDS builder config, e.g. jacquard "stereo".
    # where built TFDS datasets live (default: workdir/../tfds)
    data_dir: str | None = _field(None, resumable=True)
    # the downloaded raw dataset (Cornell, Jacquard, OCID)
    manual_dir: str | None = _field(None, resumable=True)
    split: str = "image"
    folds: int = 1  # >1: k-fold cross-validation.
    # with folds > 1: one fold only; None runs every fold.
    fold: int | None = _field(None, resumable=True)
    val_fraction: float = 0.1  # with folds == 1.
    # Training zoom range (hmt_jax.data.transforms.Protocol.zoom); None: the protocol's own
    # (U[0.5, 1], the reference loaders'). (1, 1): no zoom, the evaluation's scale.
    zoom: tuple[float, float] | None = None
    # synthetic_grasp only: >0 trains on this many new scenes of the family, rendered on the fly
    # (hmt_jax.data.synthetic.SceneSource), instead of the built training split; validation
    # stays the built split's.
    train_scenes: int = 0
    num_workers: int = _field(0, resumable=True)  # grain worker processes (0: in-process).
    # The quality target on a grasp's pixels: "binary" (1, the paper protocols') or "opening"
    # (1 - opening / width_scale; hmt_jax.grasp.targets).
    quality_target: str = "binary"
    # The network's width output is opening / width_scale px (see WIDTH_SCALE): the targets
    # are drawn with it and the predictions decoded with it.
    width_scale: float = WIDTH_SCALE

    def __post_init__(self):
        if self.zoom is not None:
            zoom = tuple(float(z) for z in self.zoom)
            if len(zoom) != 2 or not 0.0 < zoom[0] <= zoom[1] <= 1.0:
                raise ValueError(f"--zoom {self.zoom!r}: two values lo hi with 0 < lo <= hi <= 1")
            object.__setattr__(self, "zoom", zoom)
        _check_part(self)
        if self.train_scenes and self.dataset != "synthetic_grasp":
            raise ValueError(
                f"--train-scenes {self.train_scenes}: fresh scenes exist only for "
                f"synthetic_grasp, not {self.dataset}"
            )
        if self.fold is not None and not 0 <= self.fold < self.folds:
            raise ValueError(
                f"--fold {self.fold}: must be in [0, {self.folds}) for --folds {self.folds}"
            )
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"--val-fraction {self.val_fraction}: must be in (0, 1)")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The network: which one (``name``, the ``--model`` flag), its input, size and ablations.
    Every field but ``scan_impl`` (how the scan is computed, not what) is the checkpoint's
    own when it is loaded; ``HMTConfig.from_config`` makes the HMT's own config from it."""

    name: str = "hmt"
    preset: str = "small"
    modality: str = "rgbd"
    image_size: int | None = None  # network input side; None: the preset's (tiny 64, else 224)
    scan_impl: str = "auto"
    # HMT ablations (the paper's skip-connection and component tables): False removes that
    # encoder branch / the decoder's skip connections (HMTConfig).
    use_cnn: bool = _field(True, only="hmt")
    use_transformer: bool = _field(True, only="hmt")
    use_mamba: bool = _field(True, only="hmt")
    use_skips: bool = _field(True, only="hmt")
    # HMT's SSM state size per channel and the VSS blocks' inner width factor (None: the
    # preset's, 16 and 2 for paper and small): what the embedded default's 15-minute budget
    # buys (docs/results.md, "Training levers").
    d_state: int | None = _field(None, only="hmt")
    ssm_expand: int | None = _field(None, only="hmt")
    # GR-ConvNet: width and head dropout (None: 32 and 0.1, or a weights file's).
    channel_size: int | None = _field(None, only="grconvnet")
    dropout: float | None = _field(None, only="grconvnet")

    def __post_init__(self):
        if self.image_size is None:
            object.__setattr__(self, "image_size", PRESET_IMAGE_SIZE.get(self.preset, 224))
        if self.name != "hmt":
            # HMT's SSM sizes do not apply: dropped, so that the embedded default's config can
            # become a baseline's (experiments, replace(model=...)); a flag given with another
            # --model is refused by for_dataset
            for f in SSM_FIELDS:
                object.__setattr__(self, f, None)
        _check_part(self)
        if not (self.use_cnn or self.use_transformer or self.use_mamba):
            raise ValueError("--no-cnn --no-transformer --no-mamba: keep at least one branch")

    @property
    def in_channels(self) -> int:
        return MODALITY_CHANNELS[self.modality]


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """How the network is trained: budget, optimiser, loss, where it starts and how the run
    keeps its checkpoints."""

    epochs: int = 6
    batch_size: int = 8
    lr: float = 1e-3
    # "constant" (the paper's Adam) or "cosine" (5% warm-up, cosine decay to 1% of --lr).
    lr_schedule: str = "constant"
    # "mean": the plain mean smooth L1 per map (GR-ConvNet's and the paper's loss); "positive":
    # plus the angle and width maps' mean over grasp pixels (hmt_jax.models.loss).
    loss: str = "mean"
    # Multiplies the width map's loss terms ("width" and, with --loss positive, "width_pos");
    # 1: the paper's equal weights (hmt_jax.models.loss).
    width_weight: float = 1.0
    # GR-ConvNet: a weights file (hmt_jax.models.weights) to start training from;
    # train_and_evaluate fills channel_size and dropout from it.
    init_weights: str | None = _field(None, only="grconvnet")
    max_steps_per_epoch: int | None = None  # truncate epochs (quick checks and tests).
    max_consecutive_nonfinite: int = 20  # this many skipped steps in a row stop the run.
    # 0: at the end of every epoch only.
    checkpoint_every_steps: int = _field(0, resumable=True)
    keep_checkpoints: int = _field(3, resumable=True)

    def __post_init__(self):
        _check_part(self)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """How predictions are scored: the rectangle metric and the grasps' order."""

    eval_batch_size: int = _field(8, resumable=True)
    num_grasps: int = 1  # top-k predicted grasps per image (top-1 is the protocol).
    iou_mode: str = "raster"
    iou_threshold: float = IOU_THRESHOLD
    # What orders the top-k grasps: "quality" (the paper protocols', GR-ConvNet's) or "slack"
    # (ours, the embedded default's: the best quality peaks reordered by quality x (1 -
    # opening / width_scale); hmt_jax.grasp.decode_reference). Validation, evaluate.py, the
    # exports and the predictor all rank alike.
    rank: str = "quality"

    def __post_init__(self):
        _check_part(self)
        if not 0.0 <= self.iou_threshold < 1.0:
            raise ValueError(f"--iou-threshold {self.iou_threshold}: must be in [0, 1)")


PARTS = {"data": DataConfig, "model": ModelConfig, "optim": OptimConfig, "eval": EvalConfig}


def _flat(attr: str) -> str:
    """A part attribute's flat name: its own, except the network's ``name``: ``model``."""
    return "model" if attr == "name" else attr


# Every setting by its flat name (a flag's, a saved config.json's key) -> its part's field.
_FIELDS = {_flat(f.name): (part, f) for part, cls in PARTS.items() for f in dataclasses.fields(cls)}
# flat name -> (part, attribute); the seed is Config's own.
FIELDS = {flat: (part, f.name) for flat, (part, f) in _FIELDS.items()} | {"seed": (None, "seed")}
_ONLY = {flat: f.metadata["only"] for flat, (_, f) in _FIELDS.items() if f.metadata.get("only")}
# Each setting's declared default (None where the part resolves it, e.g. image_size): what a
# saved config written before a setting existed is read as.
DEFAULTS = {flat: f.default for flat, (_, f) in _FIELDS.items()} | {"seed": 0}
# Derived from the parts, not kept by hand:
ABLATIONS = tuple(f for f, net in _ONLY.items() if f.startswith("use_"))  # --no-cnn, ...
SSM_FIELDS = tuple(f for f, net in _ONLY.items() if net == "hmt" and f not in ABLATIONS)
# The network's fields: a checkpoint's own, whatever config evaluates it.
NETWORK_FIELDS = tuple(
    _flat(f.name) for f in dataclasses.fields(ModelConfig) if f.name != "scan_impl"
)
# What a resumed run may change (train.workdir): how a run is carried out, not what it computes.
RESUMABLE_FIELDS = tuple(flat for flat, (_, f) in _FIELDS.items() if f.metadata.get("resumable"))


def _check_part(part) -> None:
    """The checks every part's fields share: finite floats, fixed choices, lower bounds, and
    the strictly positive scales; each error names the flag."""
    for f in dataclasses.fields(part):
        flat, value = _flat(f.name), getattr(part, f.name)
        # NaN passes every comparison below unnoticed (and trains a NaN model).
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{_flag(flat)} {value}: must be a finite number")
        if flat in CHOICES and value not in CHOICES[flat]:
            raise ValueError(f"{_flag(flat)} {value!r}: choose from {CHOICES[flat]}")
        if flat in AT_LEAST and value is not None and value < AT_LEAST[flat]:
            hint = " (0: full epochs)" if flat == "max_steps_per_epoch" else ""
            raise ValueError(f"{_flag(flat)} {value}: must be >= {AT_LEAST[flat]}{hint}")
        if flat in ("width_scale", "lr", "width_weight") and not value > 0:
            raise ValueError(f"{_flag(flat)} {value}: must be > 0")


@dataclasses.dataclass(frozen=True)
class Config:
    """One run's settings in four parts, ``data``, ``model``, ``optim`` and ``eval``, and the
    seed (initialisation, data order, split). Built from flat settings (the flags' names) by
    ``Config.create`` or ``Config.for_dataset``; ``replace`` and ``to_dict`` speak them too,
    so a saved ``config.json`` is one flat object."""

    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    seed: int = 0

    def __post_init__(self):
        # The settings of one network (each field's ``only``), in whichever part they sit,
        # given with another; HMT's SSM sizes are dropped instead (ModelConfig).
        name = self.model.name
        ablated = [f for f in ABLATIONS if not self.get(f)]
        if ablated and name != "hmt":
            flags = " ".join(f"--no-{f.removeprefix('use_')}" for f in ablated)
            raise ValueError(f"{flags}: ablations apply to --model hmt only, not {name!r}")
        given = [f for f, net in _ONLY.items() if net == "grconvnet" and self.get(f) is not None]
        if given and name != "grconvnet":
            flags = " ".join(_flag(f) for f in given)
            raise ValueError(f"{flags}: apply to --model grconvnet only, not {name!r}")

    @classmethod
    def create(cls, **flat) -> Config:
        """A Config from flat settings (``lr=1e-3, model="ggcnn2", ...``); the rest default."""
        unknown = sorted(set(flat) - set(FIELDS))
        if unknown:
            raise TypeError(f"Config: unknown settings {unknown}")
        parts = {name: {} for name in PARTS}
        for key, value in flat.items():
            part, attr = FIELDS[key]
            if part is not None:
                parts[part][attr] = value
        built = {name: PARTS[name](**values) for name, values in parts.items()}
        return cls(**built, seed=flat.get("seed", 0))

    def get(self, name: str):
        """The setting of flat name ``name`` (``"lr"``, ``"model"``, ...)."""
        part, attr = FIELDS[name]
        return getattr(self if part is None else getattr(self, part), attr)

    @classmethod
    def for_dataset(cls, dataset: str = "synthetic_grasp", **overrides) -> Config:
        """The paper's settings for ``dataset``, then ``overrides`` (flat settings, None values
        ignored); on the embedded datasets the small HMT also gets ``EMBEDDED_HMT``."""
        if dataset not in DATASET_DEFAULTS:
            raise ValueError(f"--dataset {dataset!r}: choose from {tuple(DATASET_DEFAULTS)}")
        values = dict(DATASET_DEFAULTS[dataset])
        values.update({k: v for k, v in overrides.items() if v is not None})
        for f in SSM_FIELDS:
            if overrides.get(f) is not None and values.get("model", "hmt") != "hmt":
                raise ValueError(
                    f"{_flag(f)}: applies to --model hmt only, not {values['model']!r}"
                )
        embedded = dataset in EMBEDDED_DATASETS
        if (
            embedded
            and values.get("model", "hmt") == "hmt"
            and values.get("preset") in (None, "small")
        ):
            values = {**EMBEDDED_HMT, **values}
        return cls.create(dataset=dataset, **values)

    def replace(self, **changes) -> Config:
        """This config with flat settings ``changes``."""
        return Config.create(**{**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        """The flat settings: {flag name: value}, what config.json and reports hold."""
        return {name: self.get(name) for name in FIELDS}
