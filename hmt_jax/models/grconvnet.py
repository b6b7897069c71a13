"""GR-ConvNet (grconvnet3, Kumra et al. 2020) and GG-CNN2 (Morrison et al. 2020) in NNX.

The two baselines of the paper's tables, written to the layer lists of their public
references (skumra/robotic-grasping ``inference/models/grconvnet3.py`` and dougsm/ggcnn
``models/ggcnn2.py``), with the same inputs, outputs and loss as HMT so that a comparison
differs only in the network: ``model(x)`` with x (B, H, W, C_in) -> (B, H, W, 4)
[pos, cos 2a, sin 2a, width]. BatchNorm is our torch-equivalent one (momentum 0.1 in torch
terms); weights are Xavier-uniform as both references initialise them.

torch ``ConvTranspose2d(k, stride s, padding p, output_padding op)`` is a transposed
convolution with explicit padding ``(k - 1 - p, k - 1 - p + op)`` on each spatial axis and a
flipped kernel, which ``nnx.ConvTranspose(transpose_kernel=True)`` expresses exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from hmt_jax.models.conv import BatchNorm

xavier = nnx.initializers.xavier_uniform()


def _conv(cin, cout, k, *, stride=1, padding=0, dilation=1, rngs):
    return nnx.Conv(
        cin,
        cout,
        (k, k),
        strides=(stride, stride),
        padding=((padding, padding),) * 2,
        kernel_dilation=(dilation, dilation),
        kernel_init=xavier,
        rngs=rngs,
    )


def _deconv(cin, cout, k, *, stride, padding, output_padding=0, rngs):
    lo, hi = k - 1 - padding, k - 1 - padding + output_padding
    return nnx.ConvTranspose(
        cin,
        cout,
        (k, k),
        strides=(stride, stride),
        padding=((lo, hi), (lo, hi)),
        transpose_kernel=True,
        kernel_init=xavier,
        rngs=rngs,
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
    reference's training default). At 224 px: 224 -> 112 -> 56 -> 113 -> 225 -> 224."""

    def __init__(
        self, in_channels: int = 4, channel_size: int = 32, dropout: float = 0.1, *, rngs: nnx.Rngs
    ):
        c = channel_size
        self.in_channels = in_channels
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
        return self.heads(self.dropout(x))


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


def build_baseline(name: str, in_channels: int, *, rngs: nnx.Rngs) -> nnx.Module:
    if name == "grconvnet":
        return GRConvNet(in_channels, rngs=rngs)
    if name == "ggcnn2":
        return GGCNN2(in_channels, rngs=rngs)
    raise ValueError(f"unknown baseline {name!r}; choose grconvnet or ggcnn2")


def num_params(model: nnx.Module) -> int:
    return sum(int(jnp.size(p)) for p in jax.tree.leaves(nnx.state(model, nnx.Param)))
