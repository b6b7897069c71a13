"""The HMT-Grasp network (Xiong & Kasaei): a stem, four encoder stages of parallel CNN and Swin
branches fused by VSS (Mamba) blocks, and a U-Net style decoder to four grasp maps.

Shapes for image size S and base width C (paper preset S = 224, C = 48)::

    x (B, S, S, C_in) -> stem conv s2 + BN + SiLU       s0 (B, S/2, S/2, C/2)
                      -> conv s2 + BN + SiLU             x0 (B, S/4, S/4, C)
    stage i = 0..3 at S/4/2^i, width D_i = C * 2^i:
        [DoubleConv(x_i) | Swin blocks(x_i)]  concat     (B, r, r, 2 D_i)
        -> VSS blocks at 2 D_i -> Linear 2 D_i -> D_i    f_i
        -> PatchMerging (i < 3)                          x_{i+1} (B, r/2, r/2, D_{i+1})
    decoder from f_3, levels i = 2, 1, 0 then s0:
        up x2 (bilinear), concat avgpool3x3(skip), DoubleConv -> D_i (C for the s0 level)
    heads: 1x1 conv C -> 4 at S/2, bilinear up x2          (B, S, S, 4) [pos, cos, sin, width]

docs/architecture.md says which of these the paper states and which we chose.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from hmt_jax.config import ABLATIONS, PRESET_IMAGE_SIZE, PRESETS
from hmt_jax.models.common import linear, torch_default_bias_init, torch_default_kernel_init
from hmt_jax.models.conv import ConvBNAct, DoubleConv
from hmt_jax.models.swin import PatchMerging, SwinTransformerBlock
from hmt_jax.models.vmamba import VSSBlock
from hmt_jax.ops import IMPLS

OUTPUTS = ("pos", "cos", "sin", "width")
NUM_STAGES = 4
# stem /4, then three PatchMerging /2: every stage map is an integer size only if S % 32 == 0.
SIZE_MULTIPLE = 32


@dataclasses.dataclass(frozen=True)
class HMTConfig:
    """Everything that shapes the network. ``preset(name)`` gives paper / small / tiny."""

    in_channels: int = 4  # 1 depth, 3 RGB, 4 depth + RGB
    image_size: int = 224
    base_width: int = 48  # C: stage widths C, 2C, 4C, 8C
    swin_depths: tuple[int, ...] = (2, 2, 2, 2)  # blocks per stage, alternating W-/SW-MSA
    vss_depths: tuple[int, ...] = (2, 2, 2, 2)
    window_size: int = 7
    head_dim: int = 16  # heads per stage = D_i / head_dim (the D_i / 16)
    mlp_ratio: float = 4.0
    d_state: int = 16
    ssm_expand: int = 2
    drop_path: float = 0.0  # stochastic depth in Swin and VSS blocks (train mode only)
    use_cnn: bool = True
    use_transformer: bool = True
    use_mamba: bool = True
    use_skips: bool = True
    scan_impl: str = "auto"  # hmt_jax.ops.selective_scan implementation

    def __post_init__(self):
        def bad(msg):
            raise ValueError(f"HMTConfig: {msg}")

        if self.in_channels not in (1, 3, 4):
            bad(f"in_channels must be 1 (depth), 3 (RGB) or 4 (RGB-D), got {self.in_channels}")
        if self.image_size <= 0 or self.image_size % SIZE_MULTIPLE:
            bad(f"image_size must be a positive multiple of {SIZE_MULTIPLE}, got {self.image_size}")
        if not (self.use_cnn or self.use_transformer or self.use_mamba):
            bad("at least one of use_cnn, use_transformer, use_mamba must be True")
        c = self.base_width
        if c <= 0 or c % 2:
            bad(f"base_width must be even (the stem's first conv has C/2), got {c}")
        for name in ("swin_depths", "vss_depths"):
            depths = getattr(self, name)
            if len(depths) != NUM_STAGES or any(d < 1 for d in depths):
                bad(f"{name} must be {NUM_STAGES} positive ints, got {depths}")
        if self.scan_impl != "auto" and self.scan_impl not in IMPLS:
            bad(f"scan_impl {self.scan_impl!r} is not 'auto' or one of {sorted(IMPLS)}")
        if self.window_size < 1 or self.head_dim < 1:
            bad(
                f"window_size and head_dim must be positive, got {self.window_size}, "
                f"{self.head_dim}"
            )
        if self.use_transformer:
            if c % self.head_dim:
                bad(f"base_width {c} must be a multiple of head_dim {self.head_dim}")
            for i, r in enumerate(self.stage_sizes):
                if r > self.window_size and r % self.window_size:
                    bad(
                        f"stage {i} map {r}x{r} is larger than window {self.window_size} and not "
                        f"divisible by it; pick image_size / window_size to divide"
                    )

    @property
    def stage_sizes(self) -> tuple[int, ...]:
        return tuple(self.image_size // 4 // 2**i for i in range(NUM_STAGES))

    @property
    def stage_widths(self) -> tuple[int, ...]:
        return tuple(self.base_width * 2**i for i in range(NUM_STAGES))

    @property
    def input_shape(self) -> tuple[int, int, int]:
        return (self.image_size, self.image_size, self.in_channels)

    def replace(self, **changes) -> HMTConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def preset(cls, name: str, **overrides) -> HMTConfig:
        """``paper``: the issue's network (C = 48, 224 px). ``small``: C = 16 with one Swin pair
        and one VSS block per stage, trainable on a CPU. ``tiny``: 64 px, C = 16, window 4,
        for tests (its stage maps 16, 8, 4, 2 still exercise shifted windows and the
        small-map rule)."""
        presets = {
            "paper": {},
            "small": dict(base_width=16, vss_depths=(1, 1, 1, 1)),
            "tiny": dict(
                base_width=16,
                window_size=4,
                head_dim=8,
                swin_depths=(2, 1, 1, 1),
                vss_depths=(1, 1, 1, 1),
                d_state=4,
            ),
        }
        if name not in PRESETS:
            raise ValueError(f"unknown HMT preset {name!r}; choose from {sorted(PRESETS)}")
        # The input sizes are hmt_jax.config's, so a Config knows them without building a model.
        return cls(**{"image_size": PRESET_IMAGE_SIZE[name], **presets[name], **overrides})

    @classmethod
    def from_config(cls, model) -> HMTConfig:
        """From a run's network part (``hmt_jax.config.ModelConfig``, ``Config.model``): its
        preset, with the part's input, scan, SSM sizes (None: the preset's) and ablations."""
        preset = cls.preset(model.preset)
        return preset.replace(
            d_state=model.d_state or preset.d_state,
            ssm_expand=model.ssm_expand or preset.ssm_expand,
            in_channels=model.in_channels,
            image_size=model.image_size,
            scan_impl=model.scan_impl,
            **{f: getattr(model, f) for f in ABLATIONS},
        )


class HMTStage(nnx.Module):
    """One encoder stage at resolution r, width D: ``x (B, r, r, D)`` -> ``f (B, r, r, D)``.

    Branches present by the config's switches; with one of CNN/Swin the concatenation is that
    branch alone and no fusion Linear is needed; with neither, the VSS blocks take x itself.
    """

    def __init__(self, config: HMTConfig, index: int, *, rngs: nnx.Rngs):
        r, d = config.stage_sizes[index], config.stage_widths[index]
        self.dim = d
        self.cnn = DoubleConv(d, d, rngs=rngs) if config.use_cnn else None
        shift = config.window_size // 2
        self.swin = (
            nnx.List(
                [
                    SwinTransformerBlock(
                        d,
                        (r, r),
                        d // config.head_dim,
                        window_size=config.window_size,
                        shift_size=0 if j % 2 == 0 else shift,
                        mlp_ratio=config.mlp_ratio,
                        drop_path=config.drop_path,
                        rngs=rngs,
                    )
                    for j in range(config.swin_depths[index])
                ]
            )
            if config.use_transformer
            else None
        )
        width = d * (int(config.use_cnn) + int(config.use_transformer)) or d
        self.vss = (
            nnx.List(
                [
                    VSSBlock(
                        width,
                        d_state=config.d_state,
                        expand=config.ssm_expand,
                        drop_path=config.drop_path,
                        scan_impl=config.scan_impl,
                        rngs=rngs,
                    )
                    for _ in range(config.vss_depths[index])
                ]
            )
            if config.use_mamba
            else None
        )
        self.fuse = linear(width, d, rngs=rngs) if width != d else None

    def __call__(self, x: jax.Array) -> jax.Array:
        branches = []
        if self.cnn is not None:
            branches.append(self.cnn(x))
        if self.swin is not None:
            t = x
            for block in self.swin:
                t = block(t)
            branches.append(t)
        h = jnp.concatenate(branches, axis=-1) if branches else x  # (B, r, r, width)
        if self.vss is not None:
            for block in self.vss:
                h = block(h)
        return self.fuse(h) if self.fuse is not None else h


def avg_pool3x3(x: jax.Array) -> jax.Array:
    """torch AvgPool2d(3, stride=1, padding=1) (count_include_pad: border sums / 9).
    x: (B, H, W, C) -> (B, H, W, C)."""
    pad = ((0, 0), (1, 1), (1, 1), (0, 0))
    return jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 1, 1, 1), pad) / 9.0


def upsample2x(x: jax.Array) -> jax.Array:
    """Bilinear x2, torch Upsample(scale_factor=2, mode="bilinear", align_corners=False).
    x: (B, H, W, C) -> (B, 2H, 2W, C)."""
    b, h, w, c = x.shape
    return jax.image.resize(x, (b, 2 * h, 2 * w, c), method="bilinear", antialias=False)


class HMTEncoder(nnx.Module):
    """Stem and the four stages: x (B, S, S, C_in) -> (s0 (B, S/2, S/2, C/2), [f_0 .. f_3]),
    f_i (B, S/4/2^i, S/4/2^i, D_i). Holds no skip switch, so the encoders of a model with and
    without skips are the same graph (and share compiled code)."""

    def __init__(self, config: HMTConfig, *, rngs: nnx.Rngs):
        c, widths = config.base_width, config.stage_widths
        self.stem1 = ConvBNAct(config.in_channels, c // 2, stride=2, rngs=rngs)
        self.stem2 = ConvBNAct(c // 2, c, stride=2, rngs=rngs)
        self.stages = nnx.List([HMTStage(config, i, rngs=rngs) for i in range(NUM_STAGES)])
        self.merges = nnx.List([PatchMerging(widths[i], rngs=rngs) for i in range(NUM_STAGES - 1)])

    def stem(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """x (B, S, S, C_in) -> (s0 (B, S/2, S/2, C/2), x_0 (B, S/4, S/4, C))."""
        s0 = self.stem1(x)
        return s0, self.stem2(s0)

    def stage(self, i: int, h: jax.Array) -> tuple[jax.Array, jax.Array | None]:
        """Stage i and its PatchMerging: x_i -> (f_i, x_{i+1}), x_{i+1} None for the last."""
        f = self.stages[i](h)
        return f, (self.merges[i](f) if i < NUM_STAGES - 1 else None)

    def __call__(self, x: jax.Array) -> tuple[jax.Array, list[jax.Array]]:
        s0, h = self.stem(x)
        feats = []
        for i in range(NUM_STAGES):
            f, h = self.stage(i, h)
            feats.append(f)
        return s0, feats


class HMTDecoder(nnx.Module):
    """(s0, [f_0 .. f_3]) -> (B, S, S, 4). From f_3, each level upsamples x2, concatenates the
    3x3-average-pooled skip (f_2, f_1, f_0, then s0) when ``use_skips`` and applies a
    DoubleConv down to the level's width (C at the s0 level, S/2); then the 1x1 heads."""

    def __init__(self, base_width: int, use_skips: bool, *, rngs: nnx.Rngs):
        c = base_width
        widths = [c * 2**i for i in range(NUM_STAGES)]
        self.use_skips = use_skips
        levels = [
            DoubleConv(widths[i + 1] + (widths[i] if use_skips else 0), widths[i], rngs=rngs)
            for i in reversed(range(NUM_STAGES - 1))
        ]
        levels.append(DoubleConv(c + (c // 2 if use_skips else 0), c, rngs=rngs))
        self.levels = nnx.List(levels)
        # One 1x1 conv with 4 outputs == four 1x1 heads (one output column each).
        self.heads = nnx.Conv(
            c,
            len(OUTPUTS),
            (1, 1),
            kernel_init=torch_default_kernel_init,
            bias_init=torch_default_bias_init(c),
            rngs=rngs,
        )

    def level(self, j: int, h: jax.Array, skip: jax.Array) -> jax.Array:
        """Level j = 0..3: h (B, r, r, D) and skip (B, 2r, 2r, D') -> (B, 2r, 2r, D_out)."""
        h = upsample2x(h)
        if self.use_skips:
            h = jnp.concatenate([h, avg_pool3x3(skip)], axis=-1)
        return self.levels[j](h)

    def __call__(self, s0: jax.Array, feats: Sequence[jax.Array]) -> jax.Array:
        h = feats[-1]
        skips = [*reversed(feats[:-1]), s0]  # f_2, f_1, f_0, s0
        for j, skip in enumerate(skips):
            h = self.level(j, h, skip)
        return self.head(h)

    def head(self, h: jax.Array) -> jax.Array:
        """(B, S/2, S/2, C) -> (B, S, S, 4). The 1x1 heads run before the bilinear x2: both are
        linear and the bilinear weights sum to one, so this equals upsample-then-heads at a
        twelfth of the cost (4 channels upsampled instead of C = 48)."""
        return upsample2x(self.heads(h))


class HMT(nnx.Module):
    """HMT-Grasp. ``model(x)``: x (B, S, S, C_in) float -> (B, S, S, 4) float32, channels
    [pos, cos 2theta, sin 2theta, width]. BatchNorm and drop path follow ``model.train()`` /
    ``model.eval()``; the model is built in train mode, as nnx and torch modules are."""

    def __init__(self, config: HMTConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.encoder = HMTEncoder(config, rngs=rngs)
        self.decoder = HMTDecoder(config.base_width, config.use_skips, rngs=rngs)

    def check_input(self, x: jax.Array) -> None:
        """Raises ValueError naming the expected (B, S, S, C_in) for anything else."""
        want = self.config.input_shape
        if x.ndim != 4 or tuple(x.shape[1:]) != want:
            raise ValueError(
                f"HMT expects input of shape (B, {want[0]}, {want[1]}, {want[2]}) "
                f"(batch, image_size, image_size, in_channels), got {tuple(x.shape)}"
            )
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise ValueError(f"HMT expects a float input, got dtype {x.dtype}")

    def __call__(self, x: jax.Array) -> jax.Array:
        self.check_input(x)
        s0, feats = self.encoder(x.astype(jnp.float32))
        return self.decoder(s0, feats)
