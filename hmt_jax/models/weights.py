"""Pretrained weights files: a torch ``state_dict`` as plain arrays, loaded into our networks.

A weights file is an ``.npz`` (the format of ``../shared/models`` and of the reference
fixtures): every ``state_dict`` entry as ``param/KEY`` in torch layouts (Conv2d
``(out, in, kh, kw)``, ConvTranspose2d ``(in, out, kh, kw)``, BatchNorm ``weight``, ``bias``,
``running_mean``, ``running_var``, ``num_batches_tracked``), and a ``meta`` entry (a JSON
string; optional) whose ``architecture`` records ``class``, ``input_channels``,
``channel_size``, ``dropout`` (bool) and ``prob``. ``python -m hmt_jax.tools.convert_torch``
writes one from a torch checkpoint. Reading needs numpy only, no torch.

The one architecture with weights files is GR-ConvNet (the reference's ``grconvnet3``
``GenerativeResnet``, our ``hmt_jax.models.grconvnet.GRConvNet``)::

    from hmt_jax.models.weights import grconvnet_from_weights
    model, arch = grconvnet_from_weights("grconvnet3_cornell_rgbd_ch16.npz")  # eval mode
    arch.in_channels, arch.channel_size, arch.dropout                          # 4, 16, 0.1

Input channels and channel size are read from the arrays' shapes (and checked against the
meta where it has them); the dropout from the meta (``prob`` when ``dropout`` is true, else
0), or the reference training script's default 0.1 where the meta does not say. A file of
another architecture, or one whose channels differ from what the caller asks for, raises
:class:`WeightsFileError` saying what differs.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

GRCONVNET_CLASS = "inference/models/grconvnet3.py: GenerativeResnet"
# The reference's train_network.py defaults: --use-dropout 1 --dropout-prob 0.1.
DEFAULT_DROPOUT = 0.1
# What a grconvnet3 state_dict has and other GR-ConvNet variants or networks lack.
GRCONVNET_KEYS = (
    "conv1.weight",
    "conv2.weight",
    "conv3.weight",
    "res1.conv1.weight",
    "res5.bn2.running_var",
    "conv4.weight",
    "conv5.weight",
    "conv6.weight",
    "pos_output.weight",
    "width_output.weight",
)


class WeightsFileError(ValueError):
    """A weights file that cannot be read, or holds another network than the one asked for."""


@dataclasses.dataclass
class WeightsFile:
    """The ``param/*`` arrays of a weights file (keys without the prefix) and its meta."""

    path: str
    params: dict[str, np.ndarray]
    meta: dict

    @property
    def architecture(self) -> dict:
        arch = self.meta.get("architecture", {})
        return arch if isinstance(arch, dict) else {}


@dataclasses.dataclass(frozen=True)
class GRConvNetArch:
    in_channels: int
    channel_size: int
    dropout: float  # our rate: the reference's prob where its dropout flag is set, else 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def read_weights(path: str | Path) -> WeightsFile:
    """Reads a weights ``.npz``; raises :class:`WeightsFileError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise WeightsFileError(f"{path}: weights file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any read failure is reported the same way
        raise WeightsFileError(f"{path}: cannot read as .npz ({type(e).__name__}: {e})") from None
    meta = {}
    if "meta" in arrays:
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except json.JSONDecodeError as e:
            raise WeightsFileError(f"{path}: 'meta' is not valid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise WeightsFileError(f"{path}: 'meta' is not a JSON object")
    params = {k[len("param/") :]: v for k, v in arrays.items() if k.startswith("param/")}
    if not params:
        others = sorted(arrays)[:5]
        raise WeightsFileError(
            f"{path}: no 'param/KEY' entries (a weights file holds the torch state_dict as "
            f"param/KEY arrays; found {others}); convert a torch checkpoint with "
            "python -m hmt_jax.tools.convert_torch"
        )
    return WeightsFile(str(path), params, meta)


def write_weights(path: str | Path, state_dict: Mapping, meta: dict) -> Path:
    """Writes ``state_dict`` (name -> array) and ``meta`` as a compressed weights file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"param/{k}": np.asarray(v) for k, v in state_dict.items()}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)  # never a half-written file under the final name
    return path


def grconvnet_architecture(wf: WeightsFile) -> GRConvNetArch:
    """The GR-ConvNet a weights file holds, from its arrays' shapes and its meta.

    Raises :class:`WeightsFileError` for another architecture (meta class, or keys of
    grconvnet3 missing) or a meta that contradicts the shapes."""
    cls = wf.architecture.get("class")
    if cls is not None and "grconvnet3" not in str(cls).lower():
        raise WeightsFileError(
            f"{wf.path}: architecture differs: the file holds {cls!r}, GR-ConvNet weights are "
            f"{GRCONVNET_CLASS!r} (grconvnet3; a copy of it under another name: convert its "
            "state_dict)"
        )
    missing = [k for k in GRCONVNET_KEYS if k not in wf.params]
    if missing:
        some = sorted(wf.params)[:4]
        raise WeightsFileError(
            f"{wf.path}: architecture differs: not a grconvnet3 state_dict (no {missing[:3]}"
            f"{' ...' if len(missing) > 3 else ''}; its keys start {some})"
        )
    w1 = wf.params["conv1.weight"]
    if w1.ndim != 4 or w1.shape[2:] != (9, 9):
        raise WeightsFileError(
            f"{wf.path}: architecture differs: conv1.weight has shape {w1.shape}, grconvnet3's "
            "is (channel_size, input_channels, 9, 9)"
        )
    channel_size, in_channels = int(w1.shape[0]), int(w1.shape[1])
    arch = wf.architecture
    for key, got in (("input_channels", in_channels), ("channel_size", channel_size)):
        if key in arch and int(arch[key]) != got:
            raise WeightsFileError(
                f"{wf.path}: meta says {key} {arch[key]}, but conv1.weight {w1.shape} is "
                f"{key} {got}"
            )
    if "dropout" in arch or "prob" in arch:
        rate = float(arch.get("prob", DEFAULT_DROPOUT)) if arch.get("dropout", True) else 0.0
    else:
        rate = DEFAULT_DROPOUT
    if not 0.0 <= rate < 1.0:
        raise WeightsFileError(f"{wf.path}: meta dropout prob {rate} is not in [0, 1)")
    return GRConvNetArch(in_channels, channel_size, rate)


def check_grconvnet_matches(
    arch: GRConvNetArch,
    where: str,
    *,
    in_channels: int | None = None,
    channel_size: int | None = None,
) -> None:
    """Raises :class:`WeightsFileError` naming each of input channels / channel size that the
    caller's network (``in_channels``, ``channel_size``; None: anything) does not share."""
    diffs = []
    if in_channels is not None and in_channels != arch.in_channels:
        diffs.append(
            f"input channels: the file has {arch.in_channels} "
            f"({channels_modality(arch.in_channels)}), the network takes {in_channels} "
            f"({channels_modality(in_channels)})"
        )
    if channel_size is not None and channel_size != arch.channel_size:
        diffs.append(f"channel size: the file has {arch.channel_size}, the network {channel_size}")
    if diffs:
        raise WeightsFileError(f"{where}: GR-ConvNet weights differ: " + "; ".join(diffs))


def channels_modality(in_channels: int) -> str:
    """Input channels -> our modality name (the reference's order: depth, then R, G, B)."""
    return {1: "d", 3: "rgb", 4: "rgbd"}.get(in_channels, f"{in_channels} channels")


def load_grconvnet_weights(model, weights: str | Path | WeightsFile) -> GRConvNetArch:
    """Loads a weights file into an existing ``GRConvNet`` (checking its channels first)."""
    from hmt_jax.models.common import TorchStateDict
    from hmt_jax.models.grconvnet import load_torch_grconvnet

    wf = weights if isinstance(weights, WeightsFile) else read_weights(weights)
    arch = grconvnet_architecture(wf)
    check_grconvnet_matches(
        arch, wf.path, in_channels=model.in_channels, channel_size=model.channel_size
    )
    try:
        load_torch_grconvnet(model, TorchStateDict(wf.params, where=wf.path))
    except (KeyError, ValueError) as e:
        raise WeightsFileError(e.args[0] if e.args else str(e)) from None
    return arch


def grconvnet_from_weights(
    weights: str | Path | WeightsFile,
    *,
    in_channels: int | None = None,
    channel_size: int | None = None,
    seed: int = 0,
):
    """-> (GRConvNet in eval mode with the file's weights, its :class:`GRConvNetArch`).

    ``in_channels`` / ``channel_size``: what the caller needs (None: whatever the file has);
    a file that differs raises :class:`WeightsFileError` saying what differs."""
    from flax import nnx

    from hmt_jax.models.grconvnet import GRConvNet

    wf = weights if isinstance(weights, WeightsFile) else read_weights(weights)
    arch = grconvnet_architecture(wf)
    check_grconvnet_matches(arch, wf.path, in_channels=in_channels, channel_size=channel_size)
    model = GRConvNet(arch.in_channels, arch.channel_size, arch.dropout, rngs=nnx.Rngs(seed))
    load_grconvnet_weights(model, wf)
    model.eval()
    return model, arch


def model_from_weights(weights: str | Path, model: str = "grconvnet", **expect):
    """-> (network in eval mode, architecture) for ``--model`` and a weights file."""
    if model != "grconvnet":
        raise WeightsFileError(
            f"--model {model}: weights files hold GR-ConvNet (grconvnet3) only; our own "
            "networks are restored from their run folders (--checkpoint)"
        )
    return grconvnet_from_weights(weights, **expect)


def weights_config(arch: GRConvNetArch, **overrides):
    """The run ``Config`` a weights file is evaluated or exported with: GR-ConvNet of the
    file's channels, the modality its input channels mean, input side 224 (what the
    released networks were trained at), then ``overrides`` (Config fields; None ignored;
    ``dataset`` picks that dataset's defaults)."""
    from hmt_jax.config import Config

    modality = channels_modality(arch.in_channels)
    given = overrides.get("modality")
    if given is not None and given != modality:
        raise WeightsFileError(
            f"--modality {given}: the weights take {arch.in_channels} input channels ({modality})"
        )
    values = {k: v for k, v in overrides.items() if v is not None and k != "dataset"}
    values.update(
        model="grconvnet", modality=modality, channel_size=arch.channel_size, dropout=arch.dropout
    )
    values.setdefault("image_size", 224)
    # A released network's grasps rank as its reference ranks them, whatever the dataset's
    # default (the embedded sets rank by slack: hmt_jax.config.Config.eval.rank).
    values.setdefault("rank", "quality")
    try:
        return Config.for_dataset(overrides.get("dataset") or "synthetic_grasp", **values)
    except ValueError as e:
        raise WeightsFileError(f"weights of {arch.to_dict()}: {e}") from None


def load_weights_model(weights: str | Path, model: str = "grconvnet", **overrides):
    """-> (network in eval mode, its run ``Config`` (:func:`weights_config`), architecture)."""
    from hmt_jax.models.common import check_finite_model

    net, arch = model_from_weights(weights, model)
    check_finite_model(net, f"weights file {weights}")
    return net, weights_config(arch, **overrides), arch


def resolve_init_weights(config):
    """``Config`` with ``init_weights`` -> the same with GR-ConvNet's ``channel_size`` and
    ``dropout`` taken from the file (a ``dropout`` already set is kept), so that the run's
    saved config rebuilds the network without the file. Raises :class:`WeightsFileError`
    when the file's input channels are not those of ``--modality`` or its channel size not
    an explicit ``--channel-size``."""
    wf = read_weights(config.optim.init_weights)
    arch = grconvnet_architecture(wf)
    try:
        check_grconvnet_matches(
            arch,
            wf.path,
            in_channels=config.model.in_channels,
            channel_size=config.model.channel_size,
        )
    except WeightsFileError as e:
        raise WeightsFileError(
            f"--init-weights {e} (--modality {config.model.modality}, --channel-size "
            f"{config.model.channel_size or 'from the file'})"
        ) from None
    return config.replace(
        channel_size=arch.channel_size,
        dropout=arch.dropout if config.model.dropout is None else config.model.dropout,
        init_weights=str(Path(config.optim.init_weights).expanduser().resolve()),
    )


def init_from_weights(graphdef, state, weights: str | Path):
    """The nnx state of a fresh (model, optimiser) pair -> the same with the model's weights
    (and BatchNorm statistics) from a weights file; the optimiser state is untouched."""
    from flax import nnx

    model, optimizer = nnx.merge(graphdef, state)
    load_grconvnet_weights(model, weights)
    return nnx.state((model, optimizer))


__all__ = [
    "GRConvNetArch",
    "WeightsFile",
    "WeightsFileError",
    "channels_modality",
    "check_grconvnet_matches",
    "grconvnet_architecture",
    "grconvnet_from_weights",
    "init_from_weights",
    "load_weights_model",
    "load_grconvnet_weights",
    "model_from_weights",
    "read_weights",
    "resolve_init_weights",
    "weights_config",
    "write_weights",
]
