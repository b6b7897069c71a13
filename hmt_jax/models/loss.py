"""The grasp loss of GR-ConvNet (and HMT-Grasp): smooth L1 on each of the four maps
[pos, cos 2theta, sin 2theta, width], each averaged over its elements, summed with equal
weights (``weighting="mean"``, the paper protocols' loss).

``smooth_l1(d) = 0.5 d^2 / beta`` for ``|d| < beta`` else ``|d| - 0.5 beta``, with beta = 1 and
mean reduction: torch's ``F.smooth_l1_loss(pred, target)`` defaults.

``weighting="positive"`` (ours, the embedded default's): the same four terms plus, for the
angle and width maps, their smooth L1 averaged over the target-positive (grasp) pixels only.
Only a few percent of the pixels carry a grasp; under the plain mean the background's
cos = 1, sin = 0, width = 0 dominates those three maps, and on the procedural scenes the
angle stayed at chance for the first ~300 steps (docs/results.md). The quality map keeps its
plain mean: its background is what it must learn.

``width_weight`` (ours, 5 in the embedded default, 1 elsewhere) multiplies the width map's
terms in the sum. Width targets are openings / 150, so their errors are small numbers in the
quadratic part of the smooth L1 and pulled the shared layers far less than the angle's; with
equal weights the predicted openings were the first failure cause (too wide by 1.6x median
where they failed, docs/results.md). The logged terms stay unweighted.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hmt_jax.models.hmt import OUTPUTS

LOSS_WEIGHTINGS = ("mean", "positive")
# The maps whose positive-pixel mean "positive" adds.
POSITIVE_TERMS = ("cos", "sin", "width")


def _smooth_l1(pred: jax.Array, target: jax.Array, beta: float) -> jax.Array:
    d = jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32))
    return jnp.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta)


def smooth_l1(pred: jax.Array, target: jax.Array, beta: float = 1.0) -> jax.Array:
    """Mean smooth L1 over all elements of two equal-shaped arrays -> scalar float32."""
    return jnp.mean(_smooth_l1(pred, target, beta))


def _check(pred, target):
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[-1] != len(OUTPUTS):
        raise ValueError(
            f"grasp loss expects pred and target of the same shape (B, H, W, {len(OUTPUTS)}) "
            f"[{', '.join(OUTPUTS)}], got pred {tuple(pred.shape)} and target "
            f"{tuple(target.shape)}"
        )


def grasp_loss_terms(
    pred: jax.Array, target: jax.Array, weighting: str = "mean"
) -> dict[str, jax.Array]:
    """pred, target: (B, H, W, 4) -> {"pos", "cos", "sin", "width"}: each map's mean smooth L1;
    with ``weighting="positive"`` also {"cos_pos", "sin_pos", "width_pos"}: that map's smooth
    L1 averaged over the pixels whose target quality is > 0 (0 in a batch with none)."""
    _check(pred, target)
    if weighting not in LOSS_WEIGHTINGS:
        raise ValueError(f"loss weighting {weighting!r}: choose from {LOSS_WEIGHTINGS}")
    terms = {name: smooth_l1(pred[..., i], target[..., i]) for i, name in enumerate(OUTPUTS)}
    if weighting == "positive":
        # > 0, not 0.5: the "opening" quality target draws grasps below 1 (grasp/targets.py).
        positive = (target[..., 0] > 0).astype(jnp.float32)  # (B, H, W)
        count = jnp.maximum(jnp.sum(positive), 1.0)
        for name in POSITIVE_TERMS:
            i = OUTPUTS.index(name)
            per_pixel = _smooth_l1(pred[..., i], target[..., i], 1.0)
            terms[f"{name}_pos"] = jnp.sum(per_pixel * positive) / count
    return terms


def total_loss(terms: dict[str, jax.Array], width_weight: float = 1.0) -> jax.Array:
    """The sum of :func:`grasp_loss_terms`' terms, the width map's ("width", "width_pos")
    multiplied by ``width_weight``."""
    return sum(v * width_weight if k.startswith("width") else v for k, v in terms.items())


def grasp_loss(
    pred: jax.Array, target: jax.Array, weighting: str = "mean", width_weight: float = 1.0
) -> jax.Array:
    """pred, target: (B, H, W, 4) -> scalar: the sum of :func:`grasp_loss_terms`, the width
    map's terms times ``width_weight`` (1: the reference's equal weights)."""
    return total_loss(grasp_loss_terms(pred, target, weighting), width_weight)
