"""The grasp loss of GR-ConvNet (and HMT-Grasp): smooth L1 on each of the four maps
[pos, cos 2theta, sin 2theta, width], each averaged over its elements, summed with equal
weights.

``smooth_l1(d) = 0.5 d^2 / beta`` for ``|d| < beta`` else ``|d| - 0.5 beta``, with beta = 1 and
mean reduction: torch's ``F.smooth_l1_loss(pred, target)`` defaults.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hmt_jax.models.hmt import OUTPUTS


def smooth_l1(pred: jax.Array, target: jax.Array, beta: float = 1.0) -> jax.Array:
    """Mean smooth L1 over all elements of two equal-shaped arrays -> scalar float32."""
    d = jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32))
    return jnp.mean(jnp.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta))


def _check(pred, target):
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[-1] != len(OUTPUTS):
        raise ValueError(
            f"grasp loss expects pred and target of the same shape (B, H, W, {len(OUTPUTS)}) "
            f"[{', '.join(OUTPUTS)}], got pred {tuple(pred.shape)} and target "
            f"{tuple(target.shape)}"
        )


def grasp_loss_terms(pred: jax.Array, target: jax.Array) -> dict[str, jax.Array]:
    """pred, target: (B, H, W, 4) -> {"pos", "cos", "sin", "width"}: each map's mean smooth L1."""
    _check(pred, target)
    return {name: smooth_l1(pred[..., i], target[..., i]) for i, name in enumerate(OUTPUTS)}


def grasp_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """pred, target: (B, H, W, 4) -> scalar: the sum of the four per-map smooth L1 losses."""
    terms = grasp_loss_terms(pred, target)
    return sum(terms.values())
