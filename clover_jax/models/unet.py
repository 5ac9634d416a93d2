"""Text-conditioned RGB-D video UNet: the denoiser of CLOVER's visual planner.

Input: K noisy future RGB-D frames x_t [B, K, H, W, 4], the clean conditioning frame cond
[B, H, W, 4] (concatenated channel-wise to every future frame, so each frame sees 8 channels), the
diffusion time t [B] in [0, 1], and the frozen sentence encoder's token states text [B, L, D_text]
with their mask [B, L]. Output: the model's prediction for every future frame [B, K, H, W, 4]
(v-prediction in clover_jax.models.diffusion).

Structure (Imagen-video-like, factorised space-time):
  * optional space-to-depth by `patch` (2 halves the internal resolution; pixel-shuffled back at
    the end): the CPU lever, a 64 px plan computed on a 32x32 grid;
  * levels of `num_res_blocks` residual blocks per width in `channels`, 2x spatial down/upsampling
    between levels (never in time), skip connections;
  * every residual block is pseudo-3-D: a 2-D 3x3 spatial conv on each frame followed by a causal
    1-D temporal conv (kernel 3, over frames j-2..j) initialised to the identity, so at init the
    block is an image block; the time (+ pooled text) embedding enters as scale/shift after the
    first norm;
  * at the levels listed in `attn_levels` and in the middle: spatial self-attention within each
    frame, cross-attention from every pixel to the text latents, and causal temporal attention of
    each pixel over the frames (frame j attends to frames <= j; learned frame positions);
  * text: token states -> a small perceiver resampler -> `text_latents` latents for the
    cross-attention; their mean, projected, is added to the time embedding.
Because every temporal operation is causal, future frame j depends only on noisy frames <= j (and
the conditioning frame); tests/test_planner.py checks it.

With `hint=True` (beyond the paper, off in every preset) the network also takes a hint
[B, K, H, W, C_out] in the units of its output (the change of the most similar training
demonstration, clover_jax.control.retrieval_planner): it enters after the input conv through its
own zero-initialised conv, and is added to the output times a learned per-channel gate
(HINT_GATE_SCALE times its parameter) that starts at zero, so a hinted network starts out
computing exactly what the same network without the hint computes, and can learn first to copy
the hint, then to correct it.

With `full_res_width > 0` (beyond the paper, off in every preset) a small head at the image's
own resolution corrects the output (FullResHead: why, and what it reads).

`return_features=True` also returns the decoder feature map at `feature_level` for every frame,
[B, K, h, w, C], on which the training-only optical-flow regulariser runs.
"""
from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


# The hint's output gate is this constant times its parameter: Adam moves a parameter by about
# the learning rate per step, so an unscaled gate starting at 0 took ~400 steps at lr 3e-4 to
# reach 0.05 (measured); scaled, it can reach 1 within a few hundred steps.
HINT_GATE_SCALE = 16.0


def _groups(channels: int, max_groups: int) -> int:
    g = min(max_groups, channels)
    while channels % g:
        g -= 1
    return g


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal embedding of t [B] (in [0, 1], scaled by 1000) -> [B, dim]."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = 1000.0 * t.astype(jnp.float32)[:, None] * freqs[None]
    emb = jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)
    if dim % 2:
        emb = jnp.pad(emb, ((0, 0), (0, 1)))
    return emb


def space_to_depth(x: jax.Array, p: int) -> jax.Array:
    """[B, K, H, W, C] -> [B, K, H/p, W/p, p * p * C] (each p x p block becomes one position's channels)."""
    if p == 1:
        return x
    b, k, h, w, c = x.shape
    x = x.reshape(b, k, h // p, p, w // p, p, c).transpose(0, 1, 2, 4, 3, 5, 6)
    return x.reshape(b, k, h // p, w // p, p * p * c)


def depth_to_space(y: jax.Array, p: int) -> jax.Array:
    """[B, K, h, w, p * p * C] -> [B, K, p h, p w, C], the inverse of space_to_depth."""
    if p == 1:
        return y
    b, k, h, w, c = y.shape
    c //= p * p
    y = y.reshape(b, k, h, w, p, p, c).transpose(0, 1, 2, 4, 3, 5, 6)
    return y.reshape(b, k, h * p, w * p, c)


def _identity_temporal_init(key, shape, dtype=jnp.float32):
    """Causal temporal conv kernel [3 C, C] (taps j-2, j-1, j stacked) that passes frame j through."""
    del key
    c = shape[1]
    return jnp.zeros(shape, dtype).at[-c:].set(jnp.eye(c, dtype=dtype))


class CausalTemporalConv(nn.Module):
    """1-D conv over the frame axis, causal (frame j sees j-2..j), identity-initialised.

    x [B, K, h, w, C] -> [B, K, h, w, C]. Written as shifted copies + Dense (no conv op), like
    FrameConv."""

    kernel: int = 3

    @nn.compact
    def __call__(self, x):
        k = x.shape[1]
        xp = jnp.pad(x, ((0, 0), (self.kernel - 1, 0), (0, 0), (0, 0), (0, 0)))
        cols = jnp.concatenate([xp[:, i:i + k] for i in range(self.kernel)], axis=-1)
        return nn.Dense(x.shape[-1], kernel_init=_identity_temporal_init, name="conv")(cols)


class FrameConv(nn.Module):
    """2-D 'SAME' conv applied to every frame: [B, K, h, w, C] -> [B, K, h/stride, w/stride, features].

    Written as im2col + Dense, without a conv op: XLA:CPU runs convolutions inside a loop body
    (the scanned train step, the closed loop's while loop) orders of magnitude slower than
    outside one (jax-ml/jax#12868), and this UNet runs inside both."""

    features: int
    kernel: int = 3
    stride: int = 1
    zero_init: bool = False

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.zeros if self.zero_init else nn.initializers.lecun_normal()
        if self.kernel == 1 and self.stride == 1:
            return nn.Dense(self.features, kernel_init=init, name="conv")(x)
        b, k, h, w, c = x.shape
        s, r = self.stride, self.kernel // 2
        if h % s or w % s:
            raise ValueError(f"frame size {h}x{w} is not divisible by the stride {s}")
        xp = jnp.pad(x, ((0, 0), (0, 0), (r, r), (r, r), (0, 0)))
        cols = jnp.concatenate([xp[:, :, i:i + h:s, j:j + w:s] for i in range(self.kernel) for j in range(self.kernel)],
                               axis=-1)
        return nn.Dense(self.features, kernel_init=init, name="conv")(cols)


class FrameGroupNorm(nn.Module):
    """GroupNorm with statistics per frame (never across frames, which would break causality).

    x [B, K, h, w, C] -> same."""

    groups: int = 8

    @nn.compact
    def __call__(self, x):
        b, k = x.shape[:2]
        y = nn.GroupNorm(_groups(x.shape[-1], self.groups), name="gn")(x.reshape((b * k,) + x.shape[2:]))
        return y.reshape(x.shape)


class ResBlock3D(nn.Module):
    """Pseudo-3-D residual block with time-embedding scale/shift. x [B,K,h,w,C], emb [B,E]."""

    features: int
    groups: int = 8

    @nn.compact
    def __call__(self, x, emb):
        h = FrameGroupNorm(self.groups, name="norm1")(x)
        h = nn.silu(h)
        h = FrameConv(self.features, name="spatial1")(h)
        h = CausalTemporalConv(name="temporal1")(h)
        ss = nn.Dense(2 * self.features, name="emb")(nn.silu(emb))[:, None, None, None, :]
        scale, shift = jnp.split(ss, 2, axis=-1)
        h = FrameGroupNorm(self.groups, name="norm2")(h) * (1.0 + scale) + shift
        h = nn.silu(h)
        h = FrameConv(self.features, zero_init=True, name="spatial2")(h)
        h = CausalTemporalConv(name="temporal2")(h)
        if x.shape[-1] != self.features:
            x = FrameConv(self.features, kernel=1, name="skip")(x)
        return x + h


class SpaceTimeAttention(nn.Module):
    """Spatial self-attention, text cross-attention and causal temporal attention (all residual).

    x [B, K, h, w, C]; text [B, N, D] latents (or None: no cross-attention)."""

    heads: int = 4
    groups: int = 8
    max_frames: int = 16

    @nn.compact
    def __call__(self, x, text):
        b, k, h, w, c = x.shape
        heads = max(1, min(self.heads, c // 8))
        norm = lambda name: FrameGroupNorm(self.groups, name=name)
        mha = lambda name: nn.MultiHeadDotProductAttention(num_heads=heads, qkv_features=c, out_features=c,
                                                           out_kernel_init=nn.initializers.zeros, name=name)
        # spatial: tokens of one frame
        y = norm("norm_spatial")(x).reshape(b * k, h * w, c)
        x = x + mha("spatial")(y, y).reshape(x.shape)
        if text is not None:
            q = norm("norm_cross")(x).reshape(b, k * h * w, c)
            x = x + mha("cross")(q, text).reshape(x.shape)
        # temporal: each pixel over frames, causal
        if k > self.max_frames:
            raise ValueError(f"{k} frames exceed the temporal attention's max_frames={self.max_frames}")
        pos = self.param("frame_pos", nn.initializers.normal(0.02), (self.max_frames, c))[:k]
        y = (norm("norm_temporal")(x) + pos[None, :, None, None]).transpose(0, 2, 3, 1, 4).reshape(b * h * w, k, c)
        causal = nn.make_causal_mask(jnp.ones((1, k), bool))
        y = mha("temporal")(y, y, mask=causal)
        return x + y.reshape(b, h, w, k, c).transpose(0, 3, 1, 2, 4)


class PerceiverResampler(nn.Module):
    """Token states [B, L, D_in] (+ mask [B, L]) -> `num_latents` latents [B, N, dim]."""

    num_latents: int = 8
    dim: int = 128
    depth: int = 1
    heads: int = 4

    @nn.compact
    def __call__(self, tokens, mask):
        b = tokens.shape[0]
        x = nn.Dense(self.dim, name="proj_in")(tokens)
        lat = jnp.broadcast_to(self.param("latents", nn.initializers.normal(0.02), (self.num_latents, self.dim)),
                               (b, self.num_latents, self.dim))
        # latents attend to [tokens; latents]; padding tokens are masked out
        kv_mask = jnp.concatenate([mask.astype(bool), jnp.ones((b, self.num_latents), bool)], axis=1)
        att_mask = kv_mask[:, None, None, :]
        for i in range(self.depth):
            kv = nn.LayerNorm(name=f"ln_kv{i}")(jnp.concatenate([x, lat], axis=1))
            q = nn.LayerNorm(name=f"ln_q{i}")(lat)
            lat = lat + nn.MultiHeadDotProductAttention(num_heads=self.heads, name=f"attn{i}")(q, kv, mask=att_mask)
            y = nn.LayerNorm(name=f"ln_mlp{i}")(lat)
            y = nn.Dense(4 * self.dim, name=f"mlp{i}_fc1")(y)
            lat = lat + nn.Dense(self.dim, name=f"mlp{i}_fc2")(nn.gelu(y))
        return nn.LayerNorm(name="ln_out")(lat)


class FullResHead(nn.Module):
    """Beyond the paper (model.full_res_width > 0): a residual head at the image's own resolution.

    With space-to-depth p the UNet's last feature map lies on an (H/p) x (W/p) grid, and one conv
    rebuilds every p x p block of output pixels from it, too few values to pass a detailed frame
    through (at 64 px with p = 4: 32 channels on 16 x 16 for 16384 output values). This head reads,
    per pixel, the coarse output, the noisy frames x_t, the conditioning frame (whose edges say
    where the arm is now, which the change must erase) and a depth-to-space of the last features,
    applies two 3x3 convs of `width` channels per frame, and adds a correction through a third,
    zero-initialised 3x3 conv, so a network warm-started from one without the head computes what
    it computed.

    Shapes: out, x_t [B, K, H, W, C_out]; feats [B, K, H/p, W/p, C]; cond [B, H, W, C_out] -> [B, K, H, W, C_out]."""

    width: int
    out_channels: int
    patch: int
    feat_channels: int = 8

    @nn.compact
    def __call__(self, out, feats, x_t, cond):
        p = self.patch
        f = depth_to_space(nn.Dense(p * p * self.feat_channels, name="feat_proj")(feats), p)
        z = jnp.concatenate([out, x_t, jnp.broadcast_to(cond[:, None], x_t.shape), f], axis=-1)
        z = nn.silu(FrameConv(self.width, name="conv1")(z))
        z = nn.silu(FrameConv(self.width, name="conv2")(z))
        return FrameConv(self.out_channels, zero_init=True, name="conv_out")(z)


class VideoUNet(nn.Module):
    """See the module docstring. Shapes: x_t [B,K,H,W,C_out], cond [B,H,W,C_out], t [B],
    text [B,L,D_text], text_mask [B,L] -> [B,K,H,W,C_out] (and features [B,K,h,w,C])."""

    channels: Sequence[int] = (32, 64, 96)
    num_res_blocks: int = 1
    attn_levels: Sequence[int] = (2,)
    heads: int = 4
    groups: int = 8
    patch: int = 2
    out_channels: int = 4
    text_latents: int = 8
    text_dim: int = 128
    text_depth: int = 1
    max_frames: int = 16
    feature_level: int = 1
    hint: bool = False
    full_res_width: int = 0

    @nn.compact
    def __call__(self, x_t, cond, t, text, text_mask, return_features: bool = False, hint=None):
        b, k, hh, ww, c_in = x_t.shape
        if cond.shape != (b, hh, ww, c_in):
            raise ValueError(f"cond must be [B, H, W, C] = {(b, hh, ww, c_in)}, got {tuple(cond.shape)}")
        if self.hint and (hint is None or tuple(hint.shape) != tuple(x_t.shape)):
            raise ValueError(f"this UNet takes a hint [B, K, H, W, C] = {tuple(x_t.shape)}, got "
                             f"{None if hint is None else tuple(hint.shape)}")
        if not self.hint and hint is not None:
            raise ValueError("this UNet was built without a hint input (model.hint = False), but got one")
        p = self.patch
        n_levels = len(self.channels)
        if hh % (p * 2 ** (n_levels - 1)) or ww % (p * 2 ** (n_levels - 1)):
            raise ValueError(f"image size {hh}x{ww} must be divisible by patch * 2^(levels-1) = "
                             f"{p * 2 ** (n_levels - 1)}")
        base = self.channels[0]
        emb_dim = 4 * base
        emb = timestep_embedding(t, base)
        emb = nn.Dense(emb_dim, name="time_fc2")(nn.silu(nn.Dense(emb_dim, name="time_fc1")(emb)))
        latents = PerceiverResampler(self.text_latents, self.text_dim, self.text_depth, name="resampler")(text, text_mask)
        emb = emb + nn.Dense(emb_dim, name="text_pool")(jnp.mean(latents, axis=1))

        x = space_to_depth(jnp.concatenate([x_t, jnp.broadcast_to(cond[:, None], x_t.shape)], axis=-1), p)
        h = FrameConv(base, name="conv_in")(x)
        if self.hint:
            h = h + FrameConv(base, zero_init=True, name="hint_in")(space_to_depth(hint, p))
        attn = lambda level, name: SpaceTimeAttention(self.heads, self.groups, self.max_frames, name=name)
        skips = [h]
        for level, ch in enumerate(self.channels):
            for i in range(self.num_res_blocks):
                h = ResBlock3D(ch, self.groups, name=f"down{level}_res{i}")(h, emb)
                if level in self.attn_levels:
                    h = attn(level, f"down{level}_attn{i}")(h, latents)
                skips.append(h)
            if level < n_levels - 1:
                h = FrameConv(ch, stride=2, name=f"down{level}_pool")(h)
                skips.append(h)
        h = ResBlock3D(self.channels[-1], self.groups, name="mid_res0")(h, emb)
        h = attn(n_levels, "mid_attn")(h, latents)
        h = ResBlock3D(self.channels[-1], self.groups, name="mid_res1")(h, emb)
        features = None
        for level in reversed(range(n_levels)):
            ch = self.channels[level]
            for i in range(self.num_res_blocks + 1):
                h = ResBlock3D(ch, self.groups, name=f"up{level}_res{i}")(jnp.concatenate([h, skips.pop()], -1), emb)
                if level in self.attn_levels:
                    h = attn(level, f"up{level}_attn{i}")(h, latents)
            if level == self.feature_level:
                features = h
            if level > 0:
                bb, kk, lh, lw, lc = h.shape
                h = jax.image.resize(h, (bb, kk, 2 * lh, 2 * lw, lc), "nearest")
                h = FrameConv(ch, name=f"up{level}_upsample")(h)
        h = nn.silu(FrameGroupNorm(self.groups, name="norm_out")(h))
        out = FrameConv(p * p * self.out_channels, zero_init=True, name="conv_out")(h)
        out = depth_to_space(out, p)
        if self.full_res_width:
            out = out + FullResHead(self.full_res_width, self.out_channels, p, name="full_res_head")(
                out, h, x_t, cond)
        if self.hint:
            gate = HINT_GATE_SCALE * self.param("hint_gate", nn.initializers.zeros, (self.out_channels,))
            out = out + gate * hint
        if return_features:
            return out, features
        return out
