"""Convert a torch GR-ConvNet checkpoint into a weights file (``hmt_jax.models.weights``).

    python -m hmt_jax.tools.convert_torch epoch_30_iou_0.97 --out grconvnet_cornell.npz \\
        --code-dir ~/src/robotic-grasping
    python -m hmt_jax.tools.convert_torch model_state.pt --out ours.npz --dropout 0.1

Reads what the reference's ``train_network.py`` saves (a whole pickled module,
``torch.save(net, path)``) or a plain ``state_dict`` file (also wrapped in a dict under
``state_dict`` / ``model_state_dict`` / ``model``, and with DataParallel's ``module.``
prefix), checks that it is a grconvnet3 ``GenerativeResnet`` (any input channels and
channel size), and writes every ``state_dict`` entry as ``param/KEY`` with a ``meta``
recording the source file, its sha256, the architecture and the torch version. Needs torch
(``pip install torch``); the result needs only numpy.

A pickled module names its class (``inference.models.grconvnet3.GenerativeResnet``), so
unpickling imports the reference's code: ``--code-dir`` puts its checkout on the path.
Unpickling runs code from the file: it is done only for a file named with
``--allow-pickle`` (a ``state_dict`` file is read with ``weights_only=True``). The dropout
comes from the module (``dropout``, ``dropout_pos.p``); a ``state_dict`` does not record it,
so ``--dropout`` gives it (default 0.1, the reference's training default).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from collections.abc import Mapping
from pathlib import Path

from hmt_jax.models.weights import (
    DEFAULT_DROPOUT,
    GRCONVNET_CLASS,
    WeightsFile,
    WeightsFileError,
    grconvnet_from_weights,
    write_weights,
)

WRAPPER_KEYS = ("state_dict", "model_state_dict", "model")


class ConvertError(Exception):
    """The checkpoint cannot be read or is not a GR-ConvNet (exit status 2)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_torch_checkpoint(path: Path, *, allow_pickle: bool, code_dir: str | None = None):
    """-> the unpickled object: a module (with ``allow_pickle``) or a mapping."""
    import pickle

    import torch

    if code_dir:
        sys.path.insert(0, str(Path(code_dir).expanduser().resolve()))
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if not allow_pickle:
            raise ConvertError(
                f"{path}: not a plain state_dict file (torch: {str(e).splitlines()[0]}); if it "
                "is a pickled module you trust, pass --allow-pickle (and --code-dir with the "
                "checkout that defines its class)"
            ) from None
    except Exception as e:  # noqa: BLE001 - torch raises many types for a corrupt file
        raise ConvertError(
            f"{path}: cannot read as a torch checkpoint ({type(e).__name__}: {e})"
        ) from None
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except (ModuleNotFoundError, AttributeError) as e:
        raise ConvertError(
            f"{path}: the pickled module's class cannot be imported ({e}); pass --code-dir "
            "with the checkout that defines it (e.g. skumra/robotic-grasping)"
        ) from None


def state_dict_of(obj, path: Path) -> tuple[dict, dict]:
    """Checkpoint object -> (state_dict as numpy arrays, what it says of the architecture)."""
    import torch

    arch: dict = {}
    if isinstance(obj, torch.nn.Module):
        cls = type(obj)
        arch["class"] = f"{cls.__module__}.{cls.__qualname__}"
        if hasattr(obj, "dropout"):
            arch["dropout"] = bool(obj.dropout)
            drop = getattr(obj, "dropout_pos", None)
            arch["prob"] = float(drop.p) if isinstance(drop, torch.nn.Dropout) else 0.0
        obj = obj.state_dict()
    if isinstance(obj, Mapping):
        for key in WRAPPER_KEYS:
            if key in obj and isinstance(obj[key], Mapping | torch.nn.Module):
                return state_dict_of(obj[key], path)
    if not isinstance(obj, Mapping) or not all(torch.is_tensor(v) for v in obj.values()):
        raise ConvertError(
            f"{path}: holds a {type(obj).__name__}, not a module or a state_dict of tensors"
        )
    sd = {}
    for k, v in obj.items():
        name = k[len("module.") :] if k.startswith("module.") else k
        sd[name] = v.detach().cpu().numpy()
    return sd, arch


def convert(
    src: str | Path,
    out: str | Path,
    *,
    dropout: float | None = None,
    allow_pickle: bool = False,
    code_dir: str | None = None,
) -> tuple[Path, dict]:
    """Converts ``src`` into the weights file ``out``; -> (out, meta)."""
    import torch

    src = Path(src)
    if not src.is_file():
        raise ConvertError(f"{src}: file not found")
    obj = load_torch_checkpoint(src, allow_pickle=allow_pickle, code_dir=code_dir)
    sd, arch = state_dict_of(obj, src)
    if dropout is not None:
        arch.update(dropout=dropout > 0, prob=float(dropout))
    elif "prob" not in arch:
        arch.update(dropout=True, prob=DEFAULT_DROPOUT)
    try:
        # A full import, so that every key and shape is checked before anything is written.
        _, found = grconvnet_from_weights(WeightsFile(str(src), sd, {"architecture": arch}))
    except WeightsFileError as e:
        raise ConvertError(str(e)) from None
    meta = {
        "source": str(src),
        "source_sha256": _sha256(src),
        "architecture": {
            "class": arch.get("class", f"{GRCONVNET_CLASS} (by its keys)"),
            "input_channels": found.in_channels,
            "channel_size": found.channel_size,
            "dropout": bool(arch["dropout"]),
            "prob": float(arch["prob"]),
        },
        "layout": "param/KEY: the torch state_dict in torch layouts (Conv2d (out, in, kh, kw), "
        "ConvTranspose2d (in, out, kh, kw))",
        "converted_by": "hmt_jax.tools.convert_torch",
        "torch": torch.__version__,
    }
    return write_weights(out, sd, meta), meta


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m hmt_jax.tools.convert_torch",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("checkpoint", help="torch file: a pickled GenerativeResnet or a state_dict")
    p.add_argument("--out", required=True, help="the weights file to write (.npz)")
    p.add_argument("--dropout", type=float, help="head dropout p (a state_dict has none)")
    p.add_argument("--allow-pickle", action="store_true", help="unpickle a whole module")
    p.add_argument("--code-dir", help="checkout defining the pickled module's class")
    args = p.parse_args(argv)
    try:
        import torch  # noqa: F401
    except ImportError:
        print("error: converting a torch checkpoint needs torch (pip install torch)")
        return 2
    try:
        out, meta = convert(
            args.checkpoint,
            args.out,
            dropout=args.dropout,
            allow_pickle=args.allow_pickle,
            code_dir=args.code_dir,
        )
    except ConvertError as e:
        print(f"error: {e}")
        return 2
    a = meta["architecture"]
    print(
        f"wrote {out}: {a['class']}, input_channels {a['input_channels']}, channel_size "
        f"{a['channel_size']}, dropout {a['prob'] if a['dropout'] else 0}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
