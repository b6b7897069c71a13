"""Export a trained model as a self-contained ``jax.export`` artifact (or ONNX).

    python -m hmt_jax.deploy.export --checkpoint runs/synthetic_grasp/best --out model.hmt
    python -m hmt_jax.deploy.export --checkpoint runs/synthetic_grasp/best --out model.onnx
    python -m hmt_jax.deploy.export --weights grconvnet3_cornell_rgbd_ch16.npz --width-scale 112 \
        --out grconvnet_cornell.hmt

The format follows the suffix of ``--out`` (``.onnx``: ONNX through jax2onnx, see
``hmt_jax.deploy.export_onnx``; anything else: ``.hmt``), or ``--format``.

The ``.hmt`` file is a zip of ``meta.json`` (input size, modality, channel order,
normalisation, top-k) and ``model.jaxexport``: the serialized StableHLO of

    image (B, S, S, C) float32, already normalised
      -> {"q", "angle", "width": (B, S, S) smoothed maps, "grasps": (B, k, 5) NaN-padded,
          "corners": (B, k, 4, 2)}

with the weights baked in as constants. Loading it needs only ``jax`` and ``numpy``
(``load_exported`` below uses nothing from hmt_jax's model code), so it runs on a robot
without this package's network definitions. The batch dimension is symbolic.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import struct
import sys
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmt_jax import cli
from hmt_jax.config import RANKINGS

# Re-exported: the traced function and its meta, shared with the ONNX export.
from hmt_jax.deploy.inference import FORMAT_VERSION, inference_fn, model_meta, normalisation_info
from hmt_jax.files import atomic_output

# What jax.export lowers for; it records any other name (e.g. a misspelt "tpuu") unchecked.
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


def check_platforms(platforms) -> tuple[str, ...]:
    """-> ``platforms`` as a tuple, or ValueError naming the one that is not a platform."""
    platforms = tuple(platforms)
    text = ",".join(platforms)
    if not platforms:
        raise ValueError(f"--platforms {text!r}: name at least one of {', '.join(PLATFORMS)}")
    for name in platforms:
        if name not in PLATFORMS:
            hint = " (a GPU: cuda or rocm)" if name == "gpu" else ""
            raise ValueError(
                f"--platforms {text}: {name!r} is not one of {', '.join(PLATFORMS)}{hint}"
            )
    if len(set(platforms)) < len(platforms):
        raise ValueError(f"--platforms {text}: a platform is named twice")
    return platforms


def exportable_scan_impl(model) -> str | None:
    """The scan impl a default export traces instead of the model's, or None to keep it.

    ``native`` is a C++ custom call with no ``jax.export`` compatibility promise that exists
    only where it was compiled, so a portable export turns "auto" and "native" into what
    "auto" picks among the serialisable impls here (``fused`` on CPU): the same recurrence,
    the same outputs. ``export_model(..., scan_impl="native")`` keeps the kernel on request.
    """
    from hmt_jax.ops import EXPORTABLE, auto_impl

    if _scan_impls(model) & {"auto", *EXPORTABLE}:
        return auto_impl(exportable=True)
    return None


def _scan_impls(model) -> set[str]:
    from flax import nnx

    return {m.scan_impl for _, m in nnx.iter_modules(model) if hasattr(m, "scan_impl")}


def export_model(
    model,
    config,
    out: str | Path,
    num_grasps: int = 1,
    platforms=("cpu", "cuda"),
    scan_impl: str | None = None,
) -> Path:
    """Serializes ``inference_fn(model)`` for ``platforms`` into the ``.hmt`` file ``out``.

    ``scan_impl``: None keeps the model's selective scan where it serialises and traces what
    ``auto`` picks among the serialisable ones (``fused`` on CPU) in place of ``auto`` and
    ``native``; an ``hmt_jax.ops.IMPLS`` name traces that one. ``"native"`` embeds the C++
    CPU kernel as a custom call (faster on CPU; docs/deploy.md has the timings): CPU only, so
    ``platforms`` must be ``("cpu",)``, and the loading process builds the kernel with its
    C++ compiler (``load_exported`` does).
    """
    from hmt_jax.models.common import check_finite_model
    from hmt_jax.ops import IMPLS

    check_finite_model(model, f"cannot export {out}: the model")
    platforms = check_platforms(platforms)
    impl = exportable_scan_impl(model) if scan_impl is None else scan_impl
    if impl is not None and impl not in IMPLS:
        raise ValueError(f"scan_impl={impl!r} is not one of {sorted(IMPLS)}")
    checks, meta_scan = [], {"scan_impl": impl or ",".join(sorted(_scan_impls(model)))}
    if impl == "native":
        from hmt_jax.ops import scan_native

        if platforms != ("cpu",):
            raise ValueError(
                f"scan_impl='native' is a CPU kernel: export it with platforms=('cpu',), not "
                f"{platforms} (or leave scan_impl unset for a portable export)"
            )
        # a custom call with no compatibility promise from jax: the artifact records the
        # kernel interface it was made with, and load_exported checks it
        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in scan_native.TARGETS]
        meta_scan["native_kernel_abi"] = scan_native.KERNEL_ABI
    model.eval()
    width_scale = config.data.width_scale
    rank = config.eval.rank
    fn = jax.jit(inference_fn(model, num_grasps, impl, width_scale, rank))
    (b,) = jax.export.symbolic_shape("b")
    spec = jax.ShapeDtypeStruct(
        (b, config.model.image_size, config.model.image_size, config.model.in_channels), jnp.float32
    )
    exported = jax.export.export(fn, platforms=platforms, disabled_checks=checks)(spec)
    blob = bytes(exported.serialize())
    meta = {**model_meta(config, num_grasps, "B"), "platforms": list(platforms), **meta_scan}
    meta["payload_sha256"] = hashlib.sha256(blob).hexdigest()
    out = Path(out)
    # Written whole or not at all: a full disk leaves no truncated .hmt under the final name.
    with atomic_output(out) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("meta.json", json.dumps(meta, indent=2))
        z.writestr("model.jaxexport", blob)
    return out


def _load_native_kernel(path: Path, meta: dict) -> None:
    """Registers the C++ scan kernel an export made with scan_impl='native' calls."""
    from hmt_jax.ops import scan_native

    if meta.get("native_kernel_abi") != scan_native.KERNEL_ABI:
        raise ValueError(
            f"{path}: holds the native scan kernel of interface "
            f"{meta.get('native_kernel_abi')}, this hmt_jax has {scan_native.KERNEL_ABI}: "
            "export it again with this version"
        )
    if jax.default_backend() != "cpu":
        raise ValueError(
            f"{path}: holds the native CPU scan kernel; this process runs on "
            f"{jax.default_backend()!r} (export without --scan-impl native for other devices)"
        )
    try:
        scan_native.register_kernel()
    except scan_native.KernelBuildError as e:
        raise ValueError(
            f"{path}: holds the native CPU scan kernel, which cannot be built here: {e}\n"
            "export without --scan-impl native for a machine with no C++ compiler"
        ) from None


def load_exported(path: str | Path):
    """-> (call, meta): ``call(image (B, S, S, C) float32)`` returns the output dict.

    Uses only jax, numpy and the standard library, except for an export made with
    ``scan_impl="native"``: that one builds and registers the C++ scan kernel first
    (``hmt_jax.ops.scan_native``, a C++ compiler).
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            meta = json.loads(z.read("meta.json"))
            blob = z.read("model.jaxexport")
    except (zipfile.BadZipFile, KeyError, FileNotFoundError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not an hmt export ({e})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: export format {meta.get('format_version')} is not {FORMAT_VERSION}"
        )
    # Exports older than the checksum have none; a zip's CRC only covers what was written.
    digest = meta.get("payload_sha256")
    if digest is not None and hashlib.sha256(blob).hexdigest() != digest:
        raise ValueError(
            f"{path}: damaged export: model.jaxexport ({len(blob)} bytes) does not match the "
            "checksum in meta.json (written only in part?); export the model again"
        )
    if meta.get("scan_impl") == "native":
        _load_native_kernel(path, meta)
    try:
        exported = jax.export.deserialize(bytearray(blob))
    except (struct.error, ValueError, IndexError, TypeError) as e:  # a cut-off flatbuffer
        raise ValueError(
            f"{path}: damaged export: model.jaxexport ({len(blob)} bytes) does not deserialize "
            f"({type(e).__name__}: {e}); export the model again"
        ) from None

    def call(image):
        image = np.asarray(image, np.float32)
        want = (meta["image_size"], meta["image_size"], meta["in_channels"])
        if image.ndim != 4 or image.shape[1:] != want:
            raise ValueError(
                f"image must be (B, {want[0]}, {want[1]}, {want[2]}), got {image.shape}"
            )
        out = {k: np.asarray(v) for k, v in exported.call(image).items()}
        # Exports made before export_model refused non-finite models: the weights are baked
        # in, so their output is where a diverged model shows.
        if np.isfinite(image).all() and not np.isfinite(out["q"]).all():
            raise ValueError(
                f"{path}: the exported network's output is non-finite for a finite input: its "
                "model diverged in training; export a finite checkpoint"
            )
        return out

    return call, meta


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="checkpoint folder, e.g. RUN/best")
    src.add_argument("--weights", help="a pretrained weights file (.npz, hmt_jax.models.weights)")
    p.add_argument("--model", default="grconvnet", help="--weights: the network it holds")
    p.add_argument(
        "--width-scale",
        type=float,
        help="opening px = width output x this, the scale the network was trained with "
        "(ours 150; the authors' released GR-ConvNets 112); recorded in the export",
    )
    p.add_argument(
        "--rank",
        choices=RANKINGS,
        help="what the exported detector's peaks rank (default: the run's; quality for "
        "--weights); recorded in the export",
    )
    p.add_argument("--out", required=True, help="output file: .hmt (jax.export) or .onnx")
    p.add_argument(
        "--format", choices=("hmt", "onnx"), help="default: onnx for a .onnx --out, else hmt"
    )
    p.add_argument("--num-grasps", type=int, default=1)
    p.add_argument(
        "--platforms",
        default=None,
        help="hmt: comma-separated lowering targets (default cpu,cuda; --scan-impl native: cpu)",
    )
    p.add_argument("--batch", type=int, default=1, help="onnx: the (fixed) batch size")
    cli.add_debug_flag(p)
    p.add_argument(
        "--scan-impl",
        default=None,
        help="selective scan in the export. onnx: reference (default) or fused. hmt: default "
        "the model's, with fused for auto/native; native embeds the C++ CPU kernel (CPU only; "
        "the loading machine needs a C++ compiler; docs/deploy.md)",
    )
    return p


def _load(p: argparse.ArgumentParser, args):
    """(model, config) from --weights or --checkpoint, with --width-scale and --rank applied."""
    from hmt_jax.train.checkpoints import load_model

    if args.weights:
        from hmt_jax.models.weights import WeightsFileError, load_weights_model

        try:
            model, config, _ = load_weights_model(
                args.weights, args.model, width_scale=args.width_scale, rank=args.rank
            )
        except WeightsFileError as e:
            p.error(str(e))
        return model, config
    model, config = load_model(args.checkpoint)
    if args.width_scale is not None:
        config = config.replace(width_scale=args.width_scale)
    if args.rank is not None:
        config = config.replace(rank=args.rank)
    return model, config


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    fmt = args.format or ("onnx" if Path(args.out).suffix.lower() == ".onnx" else "hmt")
    # Before the model is loaded: a bad value fails in a second, not after the restore.
    from hmt_jax.grasp.decode_reference import candidates

    candidates("quality", args.num_grasps)
    if args.batch < 1:
        raise ValueError(f"--batch {args.batch}: must be >= 1")
    if fmt == "hmt":
        default = "cpu" if args.scan_impl == "native" else "cpu,cuda"
        platforms = check_platforms((args.platforms or default).split(","))
    elif args.platforms is not None:
        raise ValueError("--platforms applies to .hmt exports, not onnx")
    model, config = _load(p, args)
    if fmt == "onnx":
        from hmt_jax.deploy.export_onnx import DEFAULT_SCAN_IMPL, export_onnx

        scan_impl = args.scan_impl or DEFAULT_SCAN_IMPL
        out = export_onnx(
            model, config, args.out, args.num_grasps, batch=args.batch, scan_impl=scan_impl
        )
    else:
        try:
            out = export_model(
                model, config, args.out, args.num_grasps, platforms, scan_impl=args.scan_impl
            )
        except ValueError as e:
            p.error(str(e))
    size = out.stat().st_size / 2**20
    print(
        f"wrote {out} ({fmt}, {size:.1f} MiB): {config.model.name}/{config.model.preset}, "
        f"{config.model.image_size}px x {config.model.in_channels}ch ({config.model.modality})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m hmt_jax.deploy.export"))


__all__ = [
    "FORMAT_VERSION",
    "PLATFORMS",
    "check_platforms",
    "export_model",
    "inference_fn",
    "load_exported",
    "model_meta",
    "normalisation_info",
]
