"""GR-ConvNet (grconvnet3, Kumra et al. 2020) and GG-CNN2 (Morrison et al. 2020) in NNX.

The two baselines of the paper's tables, written to the layer lists of their public
references (skumra/robotic-grasping ``inference/models/grconvnet3.py`` and dougsm/ggcnn
``models/ggcnn2.py``), with the same inputs, outputs and loss as HMT so that a comparison
differs only in the network: ``model(x)`` with x (B, H, W, C_in) -> (B, H, W, 4)
[pos, cos 2a, sin 2a, width]. BatchNorm is our torch-equivalent one (momentum 0.1 in torch
terms); weights are Xavier-uniform as both references initialise them.

torch ``ConvTranspose2d(k, stride s, padding p, output_padding op)`` is a transposed
convolution with explicit padding ``(k - 1 - p, k - 1 - p + op)`` on each spatial axis and a
flipped kernel, which ``nnx.ConvTranspose(transpose_kernel=True)`` expresses exactly
(``conv_transpose_reference``). Our ``ConvTranspose`` keeps that layer's parameters but
computes it as ``conv_transpose``: s*s ordinary stride-1 convolutions whose outputs are
interleaved, because XLA on the CPU takes the kernel gradient of the input-dilated convolution
``lax.conv_transpose`` emits ~60x slower than torch (jax-ml/jax#31662).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

from hmt_jax.models.common import TorchStateDict, assign, load_conv, sample_uniform
from hmt_jax.models.conv import BatchNorm, load_torch_batch_norm
from hmt_jax.ops.conv import conv2d


def xavier(key, shape, dtype=jnp.float32):
    """Xavier-uniform, U(+-sqrt(6 / (fan_in + fan_out))) as torch's ``xavier_uniform_`` and
    ``nnx.initializers.xavier_uniform()`` for kernels (kh, kw, a, b), fans a*kh*kw and
    b*kh*kw. Drawn on the host (``hmt_jax.models.common``: jax.random would compile once per
    kernel shape, ~25 s for this network on a loaded 2-core machine)."""
    rf = math.prod(shape[:-2])
    bound = math.sqrt(6.0 / (rf * (shape[-2] + shape[-1])))
    return jnp.asarray(sample_uniform(key, shape, -bound, bound), dtype)


def _conv(cin, cout, k, *, stride=1, padding=0, dilation=1, rngs):
    return nnx.Conv(
        cin,
        cout,
        (k, k),
        strides=(stride, stride),
        padding=((padding, padding),) * 2,
        kernel_dilation=(dilation, dilation),
        kernel_init=xavier,
        conv_general_dilated=conv2d,
        rngs=rngs,
    )


_DN = ("NHWC", "HWIO", "NHWC")


def conv_transpose_reference(x: jax.Array, kernel: jax.Array, stride: int, padding) -> jax.Array:
    """Transposed convolution as ``nnx.ConvTranspose(transpose_kernel=True)`` computes it.

    x: (B, H, W, C_in); kernel: (k, k, C_out, C_in), the kernel of the forward convolution this
    transposes; padding: ((lo, hi), (lo, hi)) applied to the stride-dilated input.
    Returns (B, (H - 1) s + 1 + lo + hi - k + 1, same for W, C_out)."""
    return lax.conv_transpose(
        x, kernel, (stride, stride), padding, transpose_kernel=True, dimension_numbers=_DN
    )


def _phases(n: int, k: int, s: int, lo: int, hi: int):
    """Per output phase r (outputs o = s q + r) of one axis: (first tap j0, input offset d).

    The dilated, padded input is nonzero at m = lo + s i only, so output o = s q + r sees taps
    j = j0 + s t with j0 = (lo - r) mod s, reading x[q + d + t] with d = (r + j0 - lo) / s."""
    out = (n - 1) * s + 1 + lo + hi - k + 1
    return out, [((lo - r) % s, (r + (lo - r) % s - lo) // s) for r in range(s)]


def conv_transpose(x: jax.Array, kernel: jax.Array, stride: int, padding) -> jax.Array:
    """``conv_transpose_reference`` as s*s stride-1 convolutions, one per output phase.

    Same shapes as the reference. Each phase convolves x (zero-padded so that every phase
    yields ceil(out / s) rows and columns) with its taps of the flipped kernel; interleaving by
    reshape and cropping gives the output. No multiplication by inserted zeros and no dilated
    convolution, so the kernel gradient is an ordinary one; the padding is a separate lax.pad
    because XLA's CPU kernel gradient of a convolution with asymmetric padding is slow too."""
    s = stride
    b, h, w, _ = x.shape
    k = kernel.shape[0]
    fwd = jnp.flip(kernel, (0, 1)).swapaxes(2, 3)  # (k, k, C_in, C_out)
    oh, ph_h = _phases(h, k, s, *padding[0])
    ow, ph_w = _phases(w, k, s, *padding[1])
    nh, nw = -(-oh // s), -(-ow // s)
    rows = []
    for j0h, dh in ph_h:
        kh = len(range(j0h, k, s))
        cols = []
        for j0w, dw in ph_w:
            kw = len(range(j0w, k, s))
            pad_h = (-dh, nh + kh - 1 - h + dh, 0)  # lax.pad crops where negative
            pad_w = (-dw, nw + kw - 1 - w + dw, 0)
            xp = lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), pad_h, pad_w, (0, 0, 0)))
            taps = fwd[j0h::s, j0w::s]  # (kh, kw, C_in, C_out)
            cols.append(conv2d(xp, taps, (1, 1), ((0, 0), (0, 0)), dimension_numbers=_DN))
        rows.append(jnp.stack(cols, axis=3))  # (B, nh, nw, s, C_out)
    y = jnp.stack(rows, axis=2).reshape(b, nh * s, nw * s, -1)  # (B, nh, s, nw, s, C_out) flat
    return y[:, :oh, :ow]


class ConvTranspose(nnx.Module):
    """torch ``ConvTranspose2d(cin, cout, k, stride, padding, output_padding)``, channels-last.

    Parameters as ``nnx.ConvTranspose(transpose_kernel=True)`` (``kernel`` (k, k, cout, cin),
    ``bias`` (cout,), drawn in the same order), so checkpoints and torch weight copies carry
    over. x (B, H, W, cin) -> (B, (H - 1) stride - 2 padding + k + output_padding, ..., cout)."""

    def __init__(self, cin, cout, k, *, stride, padding, output_padding=0, rngs: nnx.Rngs):
        if not 0 <= padding <= k - 1:
            raise ValueError(f"ConvTranspose: padding={padding} must be in [0, k - 1 = {k - 1}]")
        if not 0 <= output_padding < stride:
            raise ValueError(
                f"ConvTranspose: output_padding={output_padding} must be in [0, stride={stride})"
            )
        lo, hi = k - 1 - padding, k - 1 - padding + output_padding
        self.stride, self.padding = stride, ((lo, hi), (lo, hi))
        self.kernel = nnx.Param(xavier(rngs.params(), (k, k, cout, cin)))
        self.bias = nnx.Param(nnx.initializers.zeros(rngs.params(), (cout,)))

    def __call__(self, x: jax.Array) -> jax.Array:
        y = conv_transpose(x, self.kernel[...], self.stride, self.padding)
        return y + self.bias[...]


def _deconv(cin, cout, k, *, stride, padding, output_padding=0, rngs):
    return ConvTranspose(
        cin, cout, k, stride=stride, padding=padding, output_padding=output_padding, rngs=rngs
    )


class ResidualBlock(nnx.Module):
    """conv3x3-BN-ReLU-conv3x3-BN plus the input (no ReLU after the sum, as the reference)."""

    def __init__(self, channels: int, *, rngs: nnx.Rngs):
        self.conv1 = _conv(channels, channels, 3, padding=1, rngs=rngs)
        self.bn1 = BatchNorm(channels)
        self.conv2 = _conv(channels, channels, 3, padding=1, rngs=rngs)
        self.bn2 = BatchNorm(channels)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self.conv1(x)))
        return self.bn2(self.conv2(y)) + x


class GRConvNet(nnx.Module):
    """grconvnet3: 9x9 conv, two stride-2 4x4 convs (BN+ReLU), five residual blocks, three
    transposed convs back to full size, and four 2x2 heads with dropout (p=0.1, the
    reference's training default; 0 turns it off). At 224 px: 224 -> 112 -> 56 -> 113 -> 225
    -> 224 (any H, W divisible by 4 keep their size).

    As the reference's four ``nn.Dropout`` layers, each head sees its own dropout mask in
    train mode. ``load_torch_grconvnet`` imports the reference's ``state_dict``."""

    def __init__(
        self, in_channels: int = 4, channel_size: int = 32, dropout: float = 0.1, *, rngs: nnx.Rngs
    ):
        c = channel_size
        self.in_channels = in_channels
        self.channel_size = channel_size
        self.conv1 = _conv(in_channels, c, 9, padding=4, rngs=rngs)
        self.bn1 = BatchNorm(c)
        self.conv2 = _conv(c, 2 * c, 4, stride=2, padding=1, rngs=rngs)
        self.bn2 = BatchNorm(2 * c)
        self.conv3 = _conv(2 * c, 4 * c, 4, stride=2, padding=1, rngs=rngs)
        self.bn3 = BatchNorm(4 * c)
        self.res = nnx.List([ResidualBlock(4 * c, rngs=rngs) for _ in range(5)])
        self.conv4 = _deconv(4 * c, 2 * c, 4, stride=2, padding=1, output_padding=1, rngs=rngs)
        self.bn4 = BatchNorm(2 * c)
        self.conv5 = _deconv(2 * c, c, 4, stride=2, padding=2, output_padding=1, rngs=rngs)
        self.bn5 = BatchNorm(c)
        self.conv6 = _deconv(c, c, 9, stride=1, padding=4, rngs=rngs)
        self.dropout = nnx.Dropout(dropout, rngs=rngs)
        # The four 1-channel heads of the reference, as one 4-channel conv (same function).
        self.heads = _conv(c, 4, 2, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(f"GRConvNet expects (B, H, W, {self.in_channels}), got {x.shape}")
        x = jax.nn.relu(self.bn1(self.conv1(x)))
        x = jax.nn.relu(self.bn2(self.conv2(x)))
        x = jax.nn.relu(self.bn3(self.conv3(x)))
        for block in self.res:
            x = block(x)
        x = jax.nn.relu(self.bn4(self.conv4(x)))
        x = jax.nn.relu(self.bn5(self.conv5(x)))
        x = self.conv6(x)
        return self._heads(x)

    def _heads(self, x: jax.Array) -> jax.Array:
        d = self.dropout
        if d.deterministic or d.rate == 0:
            return self.heads(x)
        # Four independent masks, head k reading only its own copy: the four copies stacked on
        # the batch axis through the one 4-channel head, and output k taken from copy k. The
        # 2x2 head is ~1% of the network's FLOPs, so computing it 4x costs little; a grouped
        # convolution instead (one group per head) made XLA's CPU train step ~2x slower.
        b = x.shape[0]
        y = self.heads(jnp.concatenate([d(x) for _ in range(4)], axis=0))  # (4B, H, W, 4)
        y = y.reshape((4, b) + y.shape[1:])
        return jnp.stack([y[k, ..., k] for k in range(4)], axis=-1)


class GGCNN2(nnx.Module):
    """GG-CNN2: 11x11 and 5x5 convs with two 2x2 max-pools, two dilated 5x5 convs (dilation
    2 and 4), two stride-2 transposed 3x3 convs, and four 1x1 heads. No BatchNorm."""

    def __init__(self, in_channels: int = 1, filters=(16, 16, 32, 16), *, rngs: nnx.Rngs):
        f0, f1, f2, f3 = filters
        self.in_channels = in_channels
        self.c1 = _conv(in_channels, f0, 11, padding=5, rngs=rngs)
        self.c2 = _conv(f0, f0, 5, padding=2, rngs=rngs)
        self.c3 = _conv(f0, f1, 5, padding=2, rngs=rngs)
        self.c4 = _conv(f1, f1, 5, padding=2, rngs=rngs)
        self.d1 = _conv(f1, f2, 5, padding=4, dilation=2, rngs=rngs)
        self.d2 = _conv(f2, f2, 5, padding=8, dilation=4, rngs=rngs)
        self.t1 = _deconv(f2, f3, 3, stride=2, padding=1, output_padding=1, rngs=rngs)
        self.t2 = _deconv(f3, f3, 3, stride=2, padding=1, output_padding=1, rngs=rngs)
        self.heads = _conv(f3, 4, 1, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 4 or x.shape[-1] != self.in_channels or x.shape[1] % 4 or x.shape[2] % 4:
            raise ValueError(
                f"GGCNN2 expects (B, H, W, {self.in_channels}) with H, W divisible by 4, "
                f"got {x.shape}"
            )
        relu = jax.nn.relu
        pool = lambda y: nnx.max_pool(y, (2, 2), strides=(2, 2))  # noqa: E731
        x = pool(relu(self.c2(relu(self.c1(x)))))
        x = pool(relu(self.c4(relu(self.c3(x)))))
        x = relu(self.d2(relu(self.d1(x))))
        x = relu(self.t2(relu(self.t1(x))))
        return self.heads(x)


def build_baseline(
    name: str,
    in_channels: int,
    *,
    channel_size: int | None = None,
    dropout: float | None = None,
    rngs: nnx.Rngs,
) -> nnx.Module:
    """``channel_size`` and ``dropout``: GR-ConvNet's (None: 32 and 0.1); not for GG-CNN2."""
    if name == "grconvnet":
        return GRConvNet(
            in_channels,
            32 if channel_size is None else channel_size,
            0.1 if dropout is None else dropout,
            rngs=rngs,
        )
    if channel_size is not None or dropout is not None:
        raise ValueError(f"channel_size and dropout apply to grconvnet only, not {name!r}")
    if name == "ggcnn2":
        return GGCNN2(in_channels, rngs=rngs)
    raise ValueError(f"unknown baseline {name!r}; choose grconvnet or ggcnn2")


# --- torch state_dict import --------------------------------------------------------------

HEADS = ("pos", "cos", "sin", "width")


def load_torch_conv_transpose(layer: ConvTranspose, sd: TorchStateDict, prefix: str) -> None:
    """torch ConvTranspose2d weight (in, out, kh, kw) -> our kernel (kh, kw, out, in), the
    forward convolution's kernel that ``transpose_kernel=True`` flips itself; bias (out,)."""
    k, _, cout, cin = layer.kernel[...].shape
    w = sd.take(prefix + "weight", (cin, cout, k, k))
    assign(layer.kernel, jnp.transpose(jnp.asarray(w), (2, 3, 1, 0)))
    assign(layer.bias, sd.take(prefix + "bias", (cout,)))


def load_torch_grconvnet(model: GRConvNet, state_dict, prefix: str = "") -> None:
    """Loads the reference's ``GenerativeResnet`` (``inference/models/grconvnet3.py``)
    ``state_dict``: conv1..conv3 / bn1..bn3, res1..res5 (conv1, bn1, conv2, bn2), conv4..conv6
    (ConvTranspose2d) / bn4, bn5, and the four heads ``{pos,cos,sin,width}_output`` (Conv2d
    C -> 1, 2x2), which become our one 4-channel head. Values: torch tensors or arrays.
    Missing or unexpected keys and shape mismatches raise, naming the key."""
    sd, owned = TorchStateDict.wrap(state_dict)
    p = prefix
    for i in (1, 2, 3):
        load_conv(getattr(model, f"conv{i}"), sd, f"{p}conv{i}.")
        load_torch_batch_norm(getattr(model, f"bn{i}"), sd, f"{p}bn{i}.")
    for i, block in enumerate(model.res, 1):
        load_conv(block.conv1, sd, f"{p}res{i}.conv1.")
        load_torch_batch_norm(block.bn1, sd, f"{p}res{i}.bn1.")
        load_conv(block.conv2, sd, f"{p}res{i}.conv2.")
        load_torch_batch_norm(block.bn2, sd, f"{p}res{i}.bn2.")
    for i in (4, 5, 6):
        load_torch_conv_transpose(getattr(model, f"conv{i}"), sd, f"{p}conv{i}.")
    load_torch_batch_norm(model.bn4, sd, f"{p}bn4.")
    load_torch_batch_norm(model.bn5, sd, f"{p}bn5.")
    c = model.channel_size
    w = [jnp.asarray(sd.take(f"{p}{h}_output.weight", (1, c, 2, 2))) for h in HEADS]
    b = [jnp.asarray(sd.take(f"{p}{h}_output.bias", (1,))) for h in HEADS]
    assign(model.heads.kernel, jnp.transpose(jnp.concatenate(w), (2, 3, 1, 0)))
    assign(model.heads.bias, jnp.concatenate(b))
    if owned:
        sd.finish()


def grconvnet_torch_state_dict(model: GRConvNet) -> dict[str, np.ndarray]:
    """The inverse of :func:`load_torch_grconvnet`: our weights as the reference's
    ``state_dict`` (numpy, torch layouts; ``num_batches_tracked`` 0), e.g. to write a fine-tuned
    network as a weights file (``hmt_jax.models.weights.write_weights``) or load it into torch."""

    def arr(v):
        return np.asarray(v[...], np.float32)

    sd: dict[str, np.ndarray] = {}

    def conv(prefix, layer):
        # Conv (kh, kw, in, out) -> (out, in, kh, kw); ConvTranspose (k, k, out, in) -> torch's
        # (in, out, k, k): the same axis permutation.
        sd[prefix + "weight"] = arr(layer.kernel).transpose(3, 2, 0, 1)
        sd[prefix + "bias"] = arr(layer.bias)

    def bn(prefix, layer):
        sd[prefix + "weight"], sd[prefix + "bias"] = arr(layer.scale), arr(layer.bias)
        sd[prefix + "running_mean"], sd[prefix + "running_var"] = arr(layer.mean), arr(layer.var)
        sd[prefix + "num_batches_tracked"] = np.zeros((), np.int64)

    for i in (1, 2, 3):
        conv(f"conv{i}.", getattr(model, f"conv{i}"))
        bn(f"bn{i}.", getattr(model, f"bn{i}"))
    for i, block in enumerate(model.res, 1):
        conv(f"res{i}.conv1.", block.conv1)
        bn(f"res{i}.bn1.", block.bn1)
        conv(f"res{i}.conv2.", block.conv2)
        bn(f"res{i}.bn2.", block.bn2)
    for i in (4, 5, 6):
        conv(f"conv{i}.", getattr(model, f"conv{i}"))
    bn("bn4.", model.bn4)
    bn("bn5.", model.bn5)
    kernel, bias = arr(model.heads.kernel), arr(model.heads.bias)  # (2, 2, C, 4), (4,)
    for k, h in enumerate(HEADS):
        sd[f"{h}_output.weight"] = kernel[..., k : k + 1].transpose(3, 2, 0, 1)
        sd[f"{h}_output.bias"] = bias[k : k + 1]
    return sd


def num_params(model: nnx.Module) -> int:
    return sum(int(jnp.size(p)) for p in jax.tree.leaves(nnx.state(model, nnx.Param)))
