"""The inference function the exports trace, and the meta that describes it to a loader.

``network_input`` makes the network's input from images (the normalisation the exports'
meta describe, ``normalisation_info``; training, evaluation and the predictor share it).
``inference_fn(model)`` is image -> {"q", "angle", "width", "grasps", "corners"} (network,
then ``hmt_jax.grasp.decode_jax``'s post-processing and top-k), traced by the ``.hmt`` export
(``hmt_jax.deploy.export``), the ONNX export (``hmt_jax.deploy.export_onnx``) and
``hmt_jax.deploy.predictor.GraspPredictor``. ``model_meta`` is the part of the exports' meta they
share. Both export modules import it (and not each other); flax and the post-processing are
imported only when ``inference_fn`` is called, so importing this costs numpy only.
"""

from __future__ import annotations

import numpy as np

from hmt_jax.config import MODALITY_CHANNELS, WIDTH_SCALE

FORMAT_VERSION = 1


def normalise_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) metres -> depth minus its mean, clipped to [-1, 1] (GR-ConvNet)."""
    d = depth.astype(np.float32)
    return np.clip(d - d.mean(), -1.0, 1.0)


def normalise_rgb(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> float32 / 255 minus its mean over all pixels and channels."""
    x = rgb.astype(np.float32) / 255.0
    return x - x.mean()


def network_input(rgb: np.ndarray, depth: np.ndarray, modality: str) -> np.ndarray:
    """Warped rgb (S, S, 3) uint8 and depth (S, S) -> (S, S, C) float32, channels depth, R, G, B
    (what ``normalisation_info`` describes; training, evaluation and the predictor share it)."""
    if modality not in MODALITY_CHANNELS:
        raise ValueError(f"modality {modality!r}: choose from {tuple(MODALITY_CHANNELS)}")
    parts = []
    if "d" in modality:
        parts.append(normalise_depth(depth)[..., None])
    if "rgb" in modality:
        parts.append(normalise_rgb(rgb))
    return np.concatenate(parts, axis=-1)


def normalisation_info(modality: str) -> dict:
    """How to build the network input, for users of an export without hmt_jax."""
    return {
        "channels": {"rgbd": ["depth", "R", "G", "B"], "rgb": ["R", "G", "B"], "d": ["depth"]}[
            modality
        ],
        "depth": "metres; minus its mean over the image, clipped to [-1, 1]",
        "rgb": "uint8 / 255, minus its mean over all pixels and channels",
        "crop": "centred square crop of side min(H, W), resized to image_size",
    }


def inference_fn(
    model,
    num_grasps: int = 1,
    scan_impl: str | None = None,
    width_scale: float = WIDTH_SCALE,
    rank: str = "quality",
):
    """model (eval mode) -> pure function image -> dict of maps and grasps (see module doc).

    ``width_scale``: the factor the network's width output is multiplied by to give the
    opening in px (``Config.data.width_scale``: the scale it was trained with). ``rank``: what
    orders the grasps (``Config.eval.rank``; ``hmt_jax.grasp.decode_reference.rerank``).

    ``scan_impl`` (a ``hmt_jax.ops.IMPLS`` name) replaces the model's selective-scan
    implementation in the traced copy only; every impl computes the same recurrence, and the
    ONNX export needs one that converts (``hmt_jax.deploy.export_onnx``).
    """
    from flax import nnx

    from hmt_jax.grasp import decode_jax
    from hmt_jax.grasp.decode_reference import candidates, peak_quality, rerank

    k = candidates(rank, num_grasps)  # a bad name fails here, not at the first trace
    graphdef, state = nnx.split(model)

    def infer(image):
        m = nnx.merge(graphdef, state)
        if scan_impl is not None:
            for _, module in nnx.iter_modules(m):
                if hasattr(module, "scan_impl"):
                    module.scan_impl = scan_impl
        pred = m(image)  # (B, S, S, 4)
        q, angle, width = decode_jax.post_process(pred, width_scale)
        grasps = decode_jax.detect_grasps(q, angle, width, num_peaks=k)  # (B, k, 5)
        if rank != "quality":
            grasps = rerank(grasps, peak_quality(q, grasps), rank, num_grasps, width_scale)
        return {
            "q": q,
            "angle": angle,
            "width": width,
            "grasps": grasps,
            "corners": decode_jax.grasp_corners(grasps),
        }

    return infer


def model_meta(config, num_grasps: int, batch: str) -> dict:
    """What a loader needs besides the program, shared by the .hmt and .onnx exports: input
    size, channels and their normalisation, top-k, model, and the outputs' layouts with
    ``batch`` naming the leading axis."""
    return {
        "format_version": FORMAT_VERSION,
        "image_size": config.model.image_size,
        "in_channels": config.model.in_channels,
        "modality": config.model.modality,
        "num_grasps": num_grasps,
        "model": config.model.name,
        "preset": config.model.preset,
        "width_scale": config.data.width_scale,
        "rank": config.eval.rank,
        "normalisation": normalisation_info(config.model.modality),
        "outputs": {
            "q": f"({batch},S,S)",
            "angle": f"({batch},S,S) rad",
            "width": f"({batch},S,S) px",
            "grasps": f"({batch},k,5) row,col,angle,length,width",
            "corners": f"({batch},k,4,2)",
        },
    }
