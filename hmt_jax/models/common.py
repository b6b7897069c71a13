"""Pieces shared by the model families: torch-equivalent initialisers, layer factories, and the
strict torch ``state_dict`` reader every block's importer uses.

Everything here is channels-last. Torch layouts appear only inside ``TorchStateDict``: Linear
weights are ``(out, in)``, Conv2d weights ``(out, in/groups, kh, kw)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hmt_jax.cli import UserError

# --- initialisers -------------------------------------------------------------------------
# Parameters are drawn on the host with numpy (from a generator seeded by the nnx key) when the
# key is concrete. Drawing them with jax.random instead costs one XLA compilation per distinct
# parameter shape eagerly (or one huge program under jit): ~20-40 s of CPU compile for the
# network, against well under a second here. Under a trace (nnx.eval_shape, nnx.jit) the key
# is abstract and the same distributions are drawn with jax.random.


def _host_generator(key) -> np.random.Generator | None:
    try:
        data = np.asarray(jax.random.key_data(key))
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None
    return np.random.default_rng(data.astype(np.uint64).ravel().tolist())


def sample_uniform(key, shape, low: float, high: float):
    """U(low, high) float32 of ``shape``: numpy on the host, jax.random under a trace."""
    g = _host_generator(key)
    if g is None:
        return jax.random.uniform(key, shape, jnp.float32, low, high)
    return g.uniform(low, high, shape).astype(np.float32)


def sample_normal(key, shape, std: float):
    g = _host_generator(key)
    if g is None:
        return std * jax.random.normal(key, shape, jnp.float32)
    return (std * g.standard_normal(shape)).astype(np.float32)


def uniform_init(bound: float):
    def init(key, shape, dtype=jnp.float32):
        return jnp.asarray(sample_uniform(key, shape, -bound, bound), dtype)

    return init


def normal_init(std: float):
    def init(key, shape, dtype=jnp.float32):
        return jnp.asarray(sample_normal(key, shape, std), dtype)

    return init


def torch_default_kernel_init(key, shape, dtype=jnp.float32):
    """torch's nn.Linear / nn.Conv2d default, kaiming_uniform_(a=sqrt(5)), i.e. U(+-1/sqrt(fan_in))
    with fan_in = prod(shape[:-1]) for nnx kernels (in, out) and (kh, kw, in/groups, out)."""
    return uniform_init(1.0 / math.sqrt(math.prod(shape[:-1])))(key, shape, dtype)


def torch_default_bias_init(fan_in: int):
    """torch's default bias init for Linear/Conv2d: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    return uniform_init(1.0 / math.sqrt(fan_in))


def zeros_init(key, shape, dtype=jnp.float32):
    del key
    return jnp.asarray(np.zeros(shape), dtype)


def ones_init(key, shape, dtype=jnp.float32):
    del key
    return jnp.asarray(np.ones(shape), dtype)


# timm's trunc_normal_(std=.02) truncates at +-2 in absolute terms, i.e. at +-100 sigma: it is a
# plain normal for every practical purpose, so we do not use jax's 2-sigma truncated normal.
trunc_normal_02 = normal_init(0.02)


def linear(
    d_in: int, d_out: int, *, use_bias: bool = True, kernel_init=trunc_normal_02, rngs: nnx.Rngs
) -> nnx.Linear:
    """nnx.Linear with host-drawn init (default N(0, 0.02), zero bias as timm/Swin/VM-UNet)."""
    return nnx.Linear(
        d_in, d_out, use_bias=use_bias, kernel_init=kernel_init, bias_init=zeros_init, rngs=rngs
    )


def layer_norm(dim: int, *, eps: float = 1e-5, rngs: nnx.Rngs) -> nnx.LayerNorm:
    """nn.LayerNorm(dim) as torch: eps 1e-5 (flax's default is 1e-6) and the two-pass variance
    E[(x - mean)^2] (flax's default E[x^2] - mean^2 cancels badly when |mean| >> std)."""
    return nnx.LayerNorm(
        dim,
        epsilon=eps,
        use_fast_variance=False,
        scale_init=ones_init,
        bias_init=zeros_init,
        rngs=rngs,
    )


def gelu(x: jax.Array) -> jax.Array:
    """torch nn.GELU(): the exact erf form, not jax's default tanh approximation."""
    return jax.nn.gelu(x, approximate=False)


def drop_path_layer(rate: float, rngs: nnx.Rngs) -> nnx.Dropout:
    """timm's DropPath for (B, H, W, C) maps: one keep/drop draw per sample, kept samples scaled
    by 1/(1 - rate); active in train mode only. At rate 0 it holds no rng stream, so the model
    state carries no dropout keys it never uses."""
    return nnx.Dropout(rate, broadcast_dims=(1, 2, 3), rngs=rngs if rate > 0 else None)


# --- torch state_dict import --------------------------------------------------------------


def _to_array(value):
    """torch.Tensor -> numpy; numpy / jax arrays (and tracers, for gradient checks) unchanged."""
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    return value


class TorchStateDict:
    """A torch ``state_dict`` read strictly: every key must be used exactly as its expected
    shape, and ``finish()`` reports the keys nobody asked for.

    Values may be torch tensors, numpy arrays or JAX arrays (also tracers: the parity checks
    differentiate through an import to get gradients in torch layout).
    """

    def __init__(self, state_dict: Mapping, *, where: str = "state_dict"):
        self.arrays = {k: _to_array(v) for k, v in state_dict.items()}
        self.where = where
        self.used: set[str] = set()

    @classmethod
    def wrap(cls, state_dict) -> tuple[TorchStateDict, bool]:
        """(reader, owned): owned is True when the caller created it and must call finish()."""
        if isinstance(state_dict, TorchStateDict):
            return state_dict, False
        return cls(state_dict), True

    def take(self, key: str, shape: tuple[int, ...]):
        if key not in self.arrays:
            raise KeyError(f"{self.where}: missing key {key!r} (expected shape {shape})")
        value = self.arrays[key]
        if tuple(value.shape) != tuple(shape):
            raise ValueError(
                f"{self.where}: {key!r} has shape {tuple(value.shape)}, expected {tuple(shape)}"
            )
        self.used.add(key)
        return value

    def check_buffer(self, key: str, expected: np.ndarray | None) -> None:
        """A non-trainable buffer we recompute ourselves (e.g. Swin's relative_position_index):
        optional in the dict, but when present it must equal ours, or the weights were made
        for a different configuration."""
        if key not in self.arrays:
            return
        got = np.asarray(self.arrays[key])
        if expected is None or got.shape != expected.shape or not np.allclose(got, expected):
            want = None if expected is None else expected.shape
            raise ValueError(
                f"{self.where}: buffer {key!r} (shape {got.shape}) does not match the one this "
                f"module computes (shape {want}); built for another window/shift/resolution?"
            )
        self.used.add(key)

    def ignore(self, key: str) -> None:
        """Accept a key that carries no information for us (e.g. num_batches_tracked)."""
        if key in self.arrays:
            self.used.add(key)

    def finish(self) -> None:
        unused = sorted(set(self.arrays) - self.used)
        if unused:
            raise KeyError(f"{self.where}: unexpected keys {unused}")


def assign(variable: nnx.Variable, value) -> None:
    """Sets a Variable from an imported array, keeping the Variable's dtype."""
    variable.set_value(jnp.asarray(value, dtype=variable[...].dtype))


def load_linear(linear: nnx.Linear, sd: TorchStateDict, prefix: str) -> None:
    """torch Linear weight (out, in) -> nnx kernel (in, out); bias (out,)."""
    d_in, d_out = linear.kernel[...].shape
    assign(linear.kernel, jnp.asarray(sd.take(prefix + "weight", (d_out, d_in))).T)
    if linear.bias is not None:
        assign(linear.bias, sd.take(prefix + "bias", (d_out,)))


def load_conv(conv: nnx.Conv, sd: TorchStateDict, prefix: str) -> None:
    """torch Conv2d weight (out, in/g, kh, kw) -> nnx kernel (kh, kw, in/g, out); bias (out,)."""
    kh, kw, cin_g, cout = conv.kernel[...].shape
    w = sd.take(prefix + "weight", (cout, cin_g, kh, kw))
    assign(conv.kernel, jnp.transpose(jnp.asarray(w), (2, 3, 1, 0)))
    if conv.bias is not None:
        assign(conv.bias, sd.take(prefix + "bias", (cout,)))


def load_layer_norm(norm: nnx.LayerNorm, sd: TorchStateDict, prefix: str) -> None:
    (dim,) = norm.scale[...].shape
    assign(norm.scale, sd.take(prefix + "weight", (dim,)))
    assign(norm.bias, sd.take(prefix + "bias", (dim,)))


class NonFiniteModelError(UserError):
    pass


def check_finite_model(model, source: str) -> None:
    """Raises NonFiniteModelError if ``model`` has a NaN or infinite parameter or BatchNorm
    statistic: such a model (a diverged run's) predicts nothing, and evaluation, exports and
    the predictor would report that as no grasp found. ``source`` names where it came from."""
    leaves = [
        np.asarray(x)
        for x in jax.tree.leaves(nnx.state(model))
        if jax.numpy.issubdtype(x.dtype, np.inexact)
    ]
    bad = sum(int(np.size(x) - np.isfinite(x).sum()) for x in leaves)
    if bad:
        total = sum(int(np.size(x)) for x in leaves)
        raise NonFiniteModelError(
            f"{source}: {bad:,} of {total:,} parameters are non-finite (NaN or inf): the run "
            "that saved it diverged; train again with a lower --lr"
        )
