"""A plain Vision Transformer encoder (Flax linen) that returns its patch-token grid.

Patchify (a stride-p convolution, written as reshape + Dense), add fixed 2-D sin-cos positions, run pre-LN transformer
blocks, finish with a LayerNorm. No CLS token: the output keeps the spatial token grid so that
an RGB and a depth encoder with the same grid can be fused token by token.
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import numpy as np


def sincos_2d_positions(grid_h: int, grid_w: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """Fixed 2-D sin-cos position table, [grid_h * grid_w, dim] float32 (row-major tokens).

    A quarter of the channels each holds sin(y), cos(y), sin(x), cos(x) at geometric frequencies.
    `dim` must be divisible by 4.
    """
    if dim % 4:
        raise ValueError(f"sin-cos positions need dim divisible by 4, got {dim}")
    quarter = dim // 4
    omega = 1.0 / temperature ** (np.arange(quarter, dtype=np.float64) / quarter)
    ys, xs = np.meshgrid(np.arange(grid_h, dtype=np.float64), np.arange(grid_w, dtype=np.float64), indexing="ij")
    ay = ys.reshape(-1, 1) * omega[None]
    ax = xs.reshape(-1, 1) * omega[None]
    table = np.concatenate([np.sin(ay), np.cos(ay), np.sin(ax), np.cos(ax)], axis=1)
    return table.astype(np.float32)


class PatchEmbed(nn.Module):
    """Patchify: a stride-p, p x p convolution written as reshape + Dense (identical math).

    x [B, H, W, C] -> [B, H/p, W/p, dim]. Written without a conv op because XLA:CPU runs
    convolutions inside a loop body (the scanned train step) orders of magnitude slower
    (jax-ml/jax#12868; measured here: 0.05 s -> 6 s for this layer).
    """

    patch_size: int
    dim: int

    @nn.compact
    def __call__(self, x):
        b, h, w, c = x.shape
        p = self.patch_size
        x = x.reshape(b, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, h // p, w // p, p * p * c)
        return nn.Dense(self.dim, name="proj")(x)


class Conv3x3(nn.Module):
    """3x3 'SAME' convolution as im2col + Dense (no conv op; see PatchEmbed for why).

    x [B, h, w, C] -> [B, h, w, features]; zero padding at the border.
    """

    features: int

    @nn.compact
    def __call__(self, x):
        b, h, w, c = x.shape
        xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        cols = jnp.concatenate([xp[:, i:i + h, j:j + w, :] for i in range(3) for j in range(3)], axis=-1)
        return nn.Dense(self.features, name="proj")(cols)


class ConvStem(nn.Module):
    """Early convolutions before the patchify (Xiao et al. 2021, "Early convolutions help
    transformers see better"): per entry of `channels`, a 3x3 stride-2 convolution (im2col +
    Dense, no conv op) and GELU. x [B, H, W, C] -> [B, H / 2^n, W / 2^n, channels[-1]]; it lets
    the token grid see motions smaller than a patch at little cost."""

    channels: tuple

    @nn.compact
    def __call__(self, x):
        for i, c in enumerate(self.channels):
            b, h, w, _ = x.shape
            if h % 2 or w % 2:
                raise ValueError(f"conv stem: feature map {h}x{w} is not divisible by 2")
            xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
            cols = jnp.concatenate([xp[:, a:a + h:2, d:d + w:2, :] for a in range(3) for d in range(3)], axis=-1)
            x = nn.gelu(nn.Dense(int(c), name=f"conv{i}")(cols))
        return x


class MlpBlock(nn.Module):
    """Dense(hidden) -> GELU -> Dense(out). x: [..., D] -> [..., out_dim or D]."""

    hidden_dim: int
    out_dim: int | None = None

    @nn.compact
    def __call__(self, x):
        out_dim = self.out_dim or x.shape[-1]
        x = nn.Dense(self.hidden_dim, name="fc1")(x)
        x = nn.gelu(x)
        return nn.Dense(out_dim, name="fc2")(x)


class EncoderBlock(nn.Module):
    """Pre-LN transformer block: x + MHSA(LN(x)), then x + MLP(LN(x)). x: [B, L, D]."""

    num_heads: int
    mlp_ratio: float = 4.0

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        h = nn.LayerNorm(name="ln_attn")(x)
        h = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, name="attn")(h, h)
        x = x + h
        h = nn.LayerNorm(name="ln_mlp")(x)
        h = MlpBlock(int(d * self.mlp_ratio), name="mlp")(h)
        return x + h


class ViT(nn.Module):
    """ViT encoder returning the token grid.

    Input  x: [B, H, W, C] float32, H and W divisible by `patch_size`.
    Output   : [B, H // patch_size, W // patch_size, dim] float32 (final LayerNorm applied).
    stem: optional conv-stem channels (ConvStem); the patchify after it covers patch_size / 2^len(stem)
    of its pixels, so the token grid is the same with or without it.
    """

    patch_size: int
    dim: int
    num_layers: int
    num_heads: int
    mlp_ratio: float = 4.0
    stem: tuple = ()

    @nn.compact
    def __call__(self, x):
        b, h, w, _ = x.shape
        p = self.patch_size
        if h % p or w % p:
            raise ValueError(f"image {h}x{w} is not divisible by patch size {p}")
        gh, gw = h // p, w // p
        if self.stem:
            down = 2 ** len(self.stem)
            if p % down:
                raise ValueError(f"patch size {p} is not divisible by the conv stem's stride {down}")
            x = ConvStem(tuple(self.stem), name="stem")(x)
            p //= down
        x = PatchEmbed(p, self.dim, name="patchify")(x)
        x = x.reshape(b, gh * gw, self.dim)
        x = x + jnp.asarray(sincos_2d_positions(gh, gw, self.dim))[None]
        for i in range(self.num_layers):
            x = EncoderBlock(self.num_heads, self.mlp_ratio, name=f"block{i}")(x)
        x = nn.LayerNorm(name="ln_out")(x)
        return x.reshape(b, gh, gw, self.dim)
