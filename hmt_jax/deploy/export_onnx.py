"""ONNX export of the inference function (jax2onnx), and a runner that needs only onnxruntime.

    python -m hmt_jax.deploy.export --checkpoint runs/synthetic_grasp/best --out model.onnx

The ``.onnx`` file holds the same program (``hmt_jax.deploy.inference``) as the ``.hmt`` export
(``hmt_jax.deploy.export``)::

    image (batch, S, S, C) float32, already normalised
      -> q, angle, width (batch, S, S) smoothed maps, grasps (batch, k, 5) NaN-padded,
         corners (batch, k, 4, 2)

with the weights as initializers and the ``.hmt`` meta (input size, modality, channel order,
normalisation, top-k) as JSON in the model's ``metadata_props["hmt_meta"]``.
:func:`load_onnx` uses only numpy, onnxruntime and the standard library.

What jax2onnx 0.17.1 does not convert as it stands, and what is done about it (docs/deploy.md,
"## ONNX", has the error texts):

- ``jnp.pad(mode="edge")`` (the Gaussian smoothing in ``grasp.decode_jax``): JAX builds it from
  zero-size pieces when an axis has no padding, and jax2onnx emits ``Reshape`` to a shape with
  a 0 without ``allowzero``, which ONNX reads as "copy that dimension": wrong values or a
  rejected graph. During conversion only, :func:`edge_pad` (the same values, built from the
  edge slices with no zero-size piece) stands in for it.
- The intermediate shape annotations (``value_info``) jax2onnx writes for the top-k step
  are wrong for k > 1 (onnxruntime refuses the graph); they are optional, so they are dropped
  and onnxruntime infers the shapes itself.
- A symbolic batch dimension fails twice ("Symbolic dimension 'B' used in a context that
  requires a constant"): in the network's bilinear upsampling (jax2onnx's ``jax.image.resize``
  plugin) and in the top-k step (integer ``rem`` on a ``(B,)`` value inside ``lax.scan``), so
  the batch is fixed at export time (``batch``, default 1).
- ``lax.associative_scan`` (scan impl ``associative``/``chunked``) uses ``lax.pad`` with
  interior padding, which jax2onnx rejects; the graph is exported with the ``reference`` scan
  (a plain ``lax.scan`` -> ONNX ``Loop``), which is the oracle the other impls are tested
  against. ``fused`` converts too (its custom_vjp only changes the gradient).
"""

from __future__ import annotations

import contextlib
import json
import logging
import warnings
from pathlib import Path

import numpy as np

from hmt_jax.deploy.inference import inference_fn, model_meta
from hmt_jax.files import atomic_write_bytes

OUTPUTS = ("q", "angle", "width", "grasps", "corners")
META_KEY = "hmt_meta"
ONNX_SCAN_IMPLS = ("reference", "fused")
DEFAULT_SCAN_IMPL = "reference"


def edge_pad(x, pad_width):
    """x (any shape), pad_width ((lo, hi),) per axis -> ``jnp.pad(x, pad_width, mode="edge")``.

    Built from the first/last slice of each padded axis repeated by concatenation, so no
    array in the graph has a zero-size dimension (see the module docstring).
    """
    import jax
    import jax.numpy as jnp

    widths = np.broadcast_to(np.asarray(pad_width, dtype=int).reshape(-1, 2), (x.ndim, 2))
    for axis, (lo, hi) in enumerate(widths):
        if lo < 0 or hi < 0:
            raise ValueError(f"edge_pad: pad widths must be >= 0, got {pad_width}")
        n = x.shape[axis]
        first = jax.lax.slice_in_dim(x, 0, 1, axis=axis)
        last = jax.lax.slice_in_dim(x, n - 1, n, axis=axis)
        parts = [first] * int(lo) + [x] + [last] * int(hi)
        if len(parts) > 1:
            x = jnp.concatenate(parts, axis=axis)
    return x


@contextlib.contextmanager
def _edge_pad_for_conversion():
    """Routes ``jnp.pad(..., mode="edge")`` to :func:`edge_pad` while jax2onnx traces."""
    import jax.numpy as jnp

    original = jnp.pad

    def pad(array, pad_width, mode="constant", **kwargs):
        if mode == "edge" and not kwargs:
            return edge_pad(array, pad_width)
        return original(array, pad_width, mode=mode, **kwargs)

    jnp.pad = pad
    try:
        yield
    finally:
        jnp.pad = original


@contextlib.contextmanager
def _quiet_plugin_imports():
    # jax2onnx imports example plugins for equinox / dm_pix, which it does not need here and
    # we do not install; each missing one logs a full traceback. onnx_ir warns once per
    # untyped placeholder of a Loop body, which onnxruntime types itself.
    logs = [logging.getLogger(n) for n in ("jax2onnx.plugins.plugin_system", "onnx_ir.serde")]
    levels = [log.level for log in logs]
    for log in logs:
        log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for log, level in zip(logs, levels, strict=True):
            log.setLevel(level)


def convert(model, config, num_grasps: int = 1, batch: int = 1, scan_impl=DEFAULT_SCAN_IMPL):
    """model (eval mode) -> onnx.ModelProto of ``inference_fn(model)`` for a (batch, S, S, C)
    float32 input."""
    from jax2onnx import to_onnx

    if scan_impl not in ONNX_SCAN_IMPLS:
        raise ValueError(
            f"scan_impl {scan_impl!r} does not convert to ONNX; choose from {ONNX_SCAN_IMPLS}"
        )
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    model.eval()
    width_scale = config.data.width_scale
    rank = config.eval.rank
    infer = inference_fn(model, num_grasps, scan_impl, width_scale, rank)

    def fn(image):
        out = infer(image)
        return tuple(out[k] for k in OUTPUTS)

    shape = (batch, config.model.image_size, config.model.image_size, config.model.in_channels)
    with _quiet_plugin_imports(), _edge_pad_for_conversion(), warnings.catch_warnings():
        # jax2onnx's flax plugins still read ``Variable.value``; nothing for us to act on.
        warnings.simplefilter("ignore", DeprecationWarning)
        proto = to_onnx(
            fn, [shape], model_name="hmt_grasp", input_names=["image"], output_names=OUTPUTS
        )
    # Drop jax2onnx's intermediate shape annotations (wrong in the top-k step, see above);
    # the graph's inputs and outputs keep theirs.
    del proto.graph.value_info[:]
    return proto


def export_onnx(
    model,
    config,
    out: str | Path,
    num_grasps: int = 1,
    batch: int = 1,
    scan_impl: str = DEFAULT_SCAN_IMPL,
) -> Path:
    """Writes ``inference_fn(model)`` as the ONNX file ``out`` (see the module docstring)."""
    proto = convert(model, config, num_grasps, batch, scan_impl)
    meta = {**model_meta(config, num_grasps, "batch"), "batch": batch, "scan_impl": scan_impl}
    entry = proto.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, proto.SerializeToString())
    return out


def load_onnx(path: str | Path, threads: int | None = None):
    """-> (call, meta): ``call(image (batch, S, S, C) float32)`` returns the output dict.

    Uses only numpy, onnxruntime and the standard library. ``threads``: onnxruntime's
    intra-op threads (default: its own choice).
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such ONNX file")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # not one warning per unused initializer jax2onnx leaves
    if threads is not None:
        options.intra_op_num_threads = threads
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf types
        raise ValueError(f"{path}: not an ONNX model onnxruntime can load ({e})") from None
    props = session.get_modelmeta().custom_metadata_map
    if META_KEY not in props:
        raise ValueError(f"{path}: an ONNX model, but not an hmt export (no {META_KEY!r})")
    meta = json.loads(props[META_KEY])
    input_name = session.get_inputs()[0].name
    names = [o.name for o in session.get_outputs()]
    want = (meta["batch"], meta["image_size"], meta["image_size"], meta["in_channels"])

    def call(image):
        image = np.asarray(image, np.float32)
        if image.shape != want:
            raise ValueError(f"image must be {want} (batch fixed at export), got {image.shape}")
        return dict(zip(names, session.run(names, {input_name: image}), strict=True))

    return call, meta


__all__ = ["convert", "edge_pad", "export_onnx", "load_onnx"]
