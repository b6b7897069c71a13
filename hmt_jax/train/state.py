"""The network and its optimiser, built from a ``Config``: what training, checkpoints and the
workdir's settings check share (a layer below all three, so none imports another for it).

``build_model(config, rngs=...)`` -> the network; ``init_state(config)`` -> (graphdef, state)
of a fresh (model, optimiser) pair; ``parameter_shapes`` -> {path: shape}, traced only.
"""

from __future__ import annotations

import optax
from flax import nnx

from hmt_jax.config import Config


def build_model(config: Config, *, rngs: nnx.Rngs) -> nnx.Module:
    """The network named by ``config.model.name`` for ``config``'s input channels and size."""
    if config.model.name == "hmt":
        from hmt_jax.models.hmt import HMT, HMTConfig

        return HMT(HMTConfig.from_config(config.model), rngs=rngs)
    from hmt_jax.models.grconvnet import build_baseline

    return build_baseline(
        config.model.name,
        config.model.in_channels,
        channel_size=config.model.channel_size,
        dropout=config.model.dropout,
        rngs=rngs,
    )


def parameter_shapes(config: Config) -> dict[str, tuple]:
    """{path: shape} of the network ``config`` builds, traced without computing anything:
    what two settings must agree on for a checkpoint of one to resume as the other."""
    abstract = nnx.eval_shape(lambda: build_model(config, rngs=nnx.Rngs(0)))
    flat = nnx.to_flat_state(nnx.state(abstract, nnx.Param))
    return {"/".join(map(str, k)): tuple(v.shape) for k, v in flat}


def learning_rate(config: Config, total_steps: int | None = None):
    """Adam's step size: ``config.optim.lr`` throughout ("constant", the paper's protocol), or
    "cosine": a linear warm-up over the first 5% of ``total_steps`` to ``config.optim.lr``, then a
    cosine decay to 1% of it at ``total_steps``. Without ``total_steps`` (restoring a
    checkpoint, where only the optimiser state's structure matters) a one-step schedule."""
    if config.optim.lr_schedule == "constant":
        return config.optim.lr
    total = max(1, total_steps or 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=config.optim.lr,
        warmup_steps=max(1, total // 20),
        decay_steps=max(2, total),
        end_value=0.01 * config.optim.lr,
    )


def build_optimizer(
    model: nnx.Module, config: Config, total_steps: int | None = None
) -> nnx.Optimizer:
    return nnx.Optimizer(model, optax.adam(learning_rate(config, total_steps)), wrt=nnx.Param)


def init_state(config: Config, seed: int = 0, total_steps: int | None = None):
    """-> (graphdef, state) of a fresh (model, optimiser) pair for ``config``."""
    model = build_model(config, rngs=nnx.Rngs(seed))
    return nnx.split((model, build_optimizer(model, config, total_steps)))
