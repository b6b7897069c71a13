"""Swin Transformer blocks (Liu et al. 2021), channels-last, equal to microsoft/Swin-Transformer
``models/swin_transformer.py`` (``WindowAttention``, ``SwinTransformerBlock``, ``PatchMerging``).

Shapes: feature maps are ``(B, H, W, C)``; the reference's token layout ``(B, H*W, C)`` is the
same memory in row-major order (``x.reshape(B, H, W, C)``), which is how the parity checks feed
the fixtures.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hmt_jax.models.common import (
    TorchStateDict,
    assign,
    drop_path_layer,
    gelu,
    layer_norm,
    linear,
    load_layer_norm,
    load_linear,
    trunc_normal_02,
)

# The reference fills cross-region pairs of the shifted-window mask with -100, not -inf: after
# softmax those weights are ~e^-100 (zero in float32) and a fully masked row cannot produce NaN.
MASK_VALUE = -100.0


def window_partition(x: jax.Array, window: int) -> jax.Array:
    """x: (B, H, W, C) -> (B, nW, window*window, C), windows in row-major order of the window
    grid and tokens row-major inside each window (the reference's order, batch kept apart)."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // window, window, w // window, window, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)  # (B, H/w, W/w, w, w, C)
    return x.reshape(b, (h // window) * (w // window), window * window, c)


def window_reverse(windows: jax.Array, window: int, height: int, width: int) -> jax.Array:
    """windows: (B, nW, window*window, C) -> (B, H, W, C); inverse of ``window_partition``."""
    b, _, _, c = windows.shape
    x = windows.reshape(b, height // window, width // window, window, window, c)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, height, width, c)


@functools.cache
def relative_position_index(window: int) -> np.ndarray:
    """(w*w, w*w) int index into the ((2w-1)^2, heads) bias table, as the reference's buffer:
    (dh + w - 1) * (2w - 1) + (dw + w - 1) for the offset (dh, dw) between two tokens."""
    coords = np.stack(np.meshgrid(np.arange(window), np.arange(window), indexing="ij"))
    flat = coords.reshape(2, -1)  # (2, N)
    rel = (flat[:, :, None] - flat[:, None, :]).transpose(1, 2, 0) + (window - 1)  # (N, N, 2)
    index = rel[..., 0] * (2 * window - 1) + rel[..., 1]
    index.setflags(write=False)
    return index


@functools.cache
def shifted_window_mask(height: int, width: int, window: int, shift: int) -> np.ndarray:
    """(nW, w*w, w*w) additive mask for SW-MSA: 0 between tokens of the same pre-shift region,
    -100 otherwise. Regions are the reference's three slices per axis of the shifted map."""
    img = np.zeros((1, height, width, 1), np.float32)
    bounds = (slice(0, -window), slice(-window, -shift), slice(-shift, None))
    for i, hs in enumerate(bounds):
        for j, ws in enumerate(bounds):
            img[:, hs, ws, :] = i * 3 + j
    regions = np.asarray(window_partition(img, window))[0, :, :, 0]  # (nW, N)
    mask = np.where(regions[:, None, :] != regions[:, :, None], MASK_VALUE, 0.0)
    mask = mask.astype(np.float32)
    mask.setflags(write=False)
    return mask


class WindowAttention(nnx.Module):
    """W-MSA with a learned relative position bias (table ((2w-1)^2, heads)), qkv bias, scale
    head_dim^-0.5. ``x: (B, nW, N, C)`` with N = w*w, ``mask: (nW, N, N)`` or None."""

    def __init__(
        self, dim: int, window: int, num_heads: int, *, qkv_bias: bool = True, rngs: nnx.Rngs
    ):
        if dim % num_heads:
            raise ValueError(
                f"WindowAttention: dim {dim} is not divisible by num_heads {num_heads}"
            )
        self.dim, self.window, self.num_heads = dim, window, num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.relative_position_bias_table = nnx.Param(
            trunc_normal_02(rngs.params(), ((2 * window - 1) ** 2, num_heads))
        )
        self.qkv = linear(dim, 3 * dim, use_bias=qkv_bias, rngs=rngs)
        self.proj = linear(dim, dim, rngs=rngs)

    def __call__(self, x: jax.Array, mask: np.ndarray | None = None) -> jax.Array:
        b, nw, n, c = x.shape
        heads, hd = self.num_heads, c // self.num_heads
        qkv = self.qkv(x).reshape(b, nw, n, 3, heads, hd)
        q, k, v = (qkv[:, :, :, i].transpose(0, 1, 3, 2, 4) for i in range(3))  # (B,nW,h,N,hd)
        attn = jnp.einsum("bwhnd,bwhmd->bwhnm", q * self.scale, k)  # (B, nW, h, N, N)
        index = relative_position_index(self.window).reshape(-1)
        bias = self.relative_position_bias_table[...][index].reshape(n, n, heads)
        attn = attn + bias.transpose(2, 0, 1)
        if mask is not None:
            attn = attn + jnp.asarray(mask)[None, :, None]
        attn = jax.nn.softmax(attn, axis=-1)
        out = jnp.einsum("bwhnm,bwhmd->bwnhd", attn, v).reshape(b, nw, n, c)
        return self.proj(out)


class Mlp(nnx.Module):
    """fc1 -> GELU (exact) -> fc2; ``x: (..., dim)``."""

    def __init__(self, dim: int, hidden: int, *, rngs: nnx.Rngs):
        self.fc1 = linear(dim, hidden, rngs=rngs)
        self.fc2 = linear(hidden, dim, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(gelu(self.fc1(x)))


class SwinTransformerBlock(nnx.Module):
    """LN -> (shifted) window attention -> residual, LN -> MLP -> residual; ``x: (B, H, W, C)``
    with (H, W) = ``input_resolution``.

    The reference's rule for small maps applies: if min(H, W) <= window, the window becomes
    min(H, W) and the shift 0 (one window, nothing to shift). ``drop_path`` is stochastic
    depth per sample, active only in ``train()`` mode (then it draws from ``rngs.dropout``).
    """

    def __init__(
        self,
        dim: int,
        input_resolution: tuple[int, int],
        num_heads: int,
        *,
        window_size: int = 7,
        shift_size: int = 0,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        drop_path: float = 0.0,
        rngs: nnx.Rngs,
    ):
        h, w = input_resolution
        if min(h, w) <= window_size:
            window_size, shift_size = min(h, w), 0
        if not 0 <= shift_size < window_size:
            raise ValueError(f"SwinTransformerBlock: shift {shift_size} not in [0, {window_size})")
        if h % window_size or w % window_size:
            raise ValueError(
                f"SwinTransformerBlock: input_resolution {(h, w)} is not divisible by the "
                f"window {window_size}"
            )
        self.dim, self.input_resolution = dim, (h, w)
        self.window_size, self.shift_size = window_size, shift_size
        self.norm1 = layer_norm(dim, rngs=rngs)
        self.attn = WindowAttention(dim, window_size, num_heads, qkv_bias=qkv_bias, rngs=rngs)
        self.norm2 = layer_norm(dim, rngs=rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), rngs=rngs)
        self.drop_path = drop_path_layer(drop_path, rngs)

    @property
    def attn_mask(self) -> np.ndarray | None:
        """(nW, N, N) buffer of the reference, or None for W-MSA."""
        if self.shift_size == 0:
            return None
        h, w = self.input_resolution
        return shifted_window_mask(h, w, self.window_size, self.shift_size)

    def __call__(self, x: jax.Array) -> jax.Array:
        h, w = self.input_resolution
        if x.ndim != 4 or x.shape[1:] != (h, w, self.dim):
            raise ValueError(
                f"SwinTransformerBlock expects x of shape (B, {h}, {w}, {self.dim}), got {x.shape}"
            )
        ws, s = self.window_size, self.shift_size
        y = self.norm1(x)
        if s:
            y = jnp.roll(y, (-s, -s), axis=(1, 2))
        y = self.attn(window_partition(y, ws), self.attn_mask)  # (B, nW, ws*ws, C)
        y = window_reverse(y, ws, h, w)
        if s:
            y = jnp.roll(y, (s, s), axis=(1, 2))
        x = x + self.drop_path(y)
        return x + self.drop_path(self.mlp(self.norm2(x)))


class PatchMerging(nnx.Module):
    """2x2 neighbourhood concat (order x[0::2,0::2], x[1::2,0::2], x[0::2,1::2], x[1::2,1::2]),
    LN(4C), Linear 4C -> 2C without bias. ``x: (B, H, W, C)`` -> ``(B, H/2, W/2, 2C)``."""

    def __init__(self, dim: int, *, rngs: nnx.Rngs):
        self.dim = dim
        self.norm = layer_norm(4 * dim, rngs=rngs)
        self.reduction = linear(4 * dim, 2 * dim, use_bias=False, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 4 or x.shape[-1] != self.dim or x.shape[1] % 2 or x.shape[2] % 2:
            raise ValueError(
                f"PatchMerging expects x of shape (B, H, W, {self.dim}) with even H and W, "
                f"got {x.shape}"
            )
        x = jnp.concatenate(
            [x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], axis=-1
        )
        return self.reduction(self.norm(x))


# --- torch state_dict import --------------------------------------------------------------


def load_torch_swin_block(block: SwinTransformerBlock, state_dict, prefix: str = "") -> None:
    """Loads a reference ``SwinTransformerBlock.state_dict()`` (keys ``norm1.weight``,
    ``attn.relative_position_bias_table``, ``attn.qkv.weight``, ..., ``mlp.fc2.bias``) into
    ``block`` in place. The buffers ``attn.relative_position_index`` and ``attn_mask`` are
    checked against ours when present (a mismatch means another window/shift/resolution)."""
    sd, owned = TorchStateDict.wrap(state_dict)
    load_layer_norm(block.norm1, sd, prefix + "norm1.")
    attn = block.attn
    table = attn.relative_position_bias_table
    assign(table, sd.take(prefix + "attn.relative_position_bias_table", table[...].shape))
    sd.check_buffer(
        prefix + "attn.relative_position_index", relative_position_index(block.window_size)
    )
    load_linear(attn.qkv, sd, prefix + "attn.qkv.")
    load_linear(attn.proj, sd, prefix + "attn.proj.")
    sd.check_buffer(prefix + "attn_mask", block.attn_mask)
    load_layer_norm(block.norm2, sd, prefix + "norm2.")
    load_linear(block.mlp.fc1, sd, prefix + "mlp.fc1.")
    load_linear(block.mlp.fc2, sd, prefix + "mlp.fc2.")
    if owned:
        sd.finish()


def load_torch_patch_merging(merge: PatchMerging, state_dict, prefix: str = "") -> None:
    """Loads a reference ``PatchMerging.state_dict()`` (``reduction.weight``, ``norm.*``)."""
    sd, owned = TorchStateDict.wrap(state_dict)
    load_layer_norm(merge.norm, sd, prefix + "norm.")
    load_linear(merge.reduction, sd, prefix + "reduction.")
    if owned:
        sd.finish()
