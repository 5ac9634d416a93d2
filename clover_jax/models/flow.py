"""Optical-flow regulariser for the video-diffusion UNet (training only).

CLOVER regularises the UNet's decoder features of consecutive predicted frames with optical flow:

    L_reg = mean_k || O_{k+1} - W(O_k, F_{k->k+1}) ||

where F_{k->k+1} is predicted from the UNet features of frames k+1 (target) and k (source) by a small
RAFT-style head (`FlowHead`), and the warp `W` is applied to the ground-truth frames O_k. The loss is a
masked Charbonnier penalty (`flow_warp_loss`); the head's gradients reach the UNet features.

Flow convention (used everywhere in this module)
-------------------------------------------------
A flow field f [N, H, W, 2] is in full-resolution pixels, channels (dx, dy) = (along W, along H), and is a
*backward* flow from the target frame into the source frame:

    warp(source, f)[n, i, j] = bilinear sample of source[n] at (i + f[n, i, j, 1], j + f[n, i, j, 0])
                             ~= target[n, i, j].

So if target = source translated by +t (content moves right/down by t), the flow is -t; equivalently
target[i, j] = source[i + dy, j + dx] gives f = (dx, dy). Pixel (i, j) is the centre of row i, column j.

Convolutions are written as im2col + Dense (no conv op), as in `clover_jax.models.vit`, because XLA:CPU runs
convolutions inside a scanned train step orders of magnitude slower.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


# ----------------------------------------------------------------------------------------------------------------------
# Sampling, warping and the loss (pure functions)
# ----------------------------------------------------------------------------------------------------------------------


def _bilinear_gather(img: jax.Array, y: jax.Array, x: jax.Array) -> jax.Array:
    """Bilinear samples with zero padding.

    img [B, H, W, C]; y, x [B, P] float (row, column in pixel units) -> [B, P, C].
    A corner outside the image contributes zero, so a point more than one pixel outside reads 0.
    Differentiable in img and in (y, x) (through the bilinear weights).
    """
    b, h, w, c = img.shape
    flat = img.reshape(b, h * w, c)
    y0 = jnp.floor(y)
    x0 = jnp.floor(x)
    fy = y - y0
    fx = x - x0
    out = jnp.zeros(y.shape + (c,), img.dtype)
    for oy, wy in ((0, 1.0 - fy), (1, fy)):
        for ox, wx in ((0, 1.0 - fx), (1, fx)):
            yi = y0 + oy
            xi = x0 + ox
            inside = (yi >= 0) & (yi <= h - 1) & (xi >= 0) & (xi <= w - 1)
            idx = (jnp.clip(yi, 0, h - 1) * w + jnp.clip(xi, 0, w - 1)).astype(jnp.int32)
            vals = jnp.take_along_axis(flat, idx[..., None], axis=1)
            weight = jnp.where(inside, wy * wx, 0.0).astype(img.dtype)
            out = out + vals * weight[..., None]
    return out


def _check_flow(flow: jax.Array, name: str = "flow") -> None:
    if flow.ndim != 4 or flow.shape[-1] != 2:
        raise ValueError(f"{name} must be [N, H, W, 2] (dx, dy), got shape {tuple(flow.shape)}")


def warp(image: jax.Array, flow: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Bilinear backward warp (see the module docstring for the convention).

    image [N, H, W, C], flow [N, H, W, 2] (dx, dy) in pixels ->
      warped [N, H, W, C] (image's dtype): warped[n, i, j] = image[n] sampled at (i + dy, j + dx),
      valid  [N, H, W] bool: the sampling point lies inside the image, 0 <= i + dy <= H-1 and 0 <= j + dx <= W-1.
    Out-of-view samples are zero-padded at the border; mask them with `valid`.
    """
    if image.ndim != 4:
        raise ValueError(f"image must be [N, H, W, C], got shape {tuple(image.shape)}")
    _check_flow(flow)
    if flow.shape[:3] != image.shape[:3]:
        raise ValueError(
            f"image and flow disagree on [N, H, W]: image {tuple(image.shape)}, flow {tuple(flow.shape)}"
        )
    n, h, w, c = image.shape
    flow = flow.astype(jnp.float32)
    ii, jj = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    y = ii[None] + flow[..., 1]
    x = jj[None] + flow[..., 0]
    valid = (y >= 0) & (y <= h - 1) & (x >= 0) & (x <= w - 1)
    warped = _bilinear_gather(image, y.reshape(n, h * w), x.reshape(n, h * w)).reshape(n, h, w, c)
    return warped, valid


def charbonnier(x: jax.Array, eps: float = 1e-3, alpha: float = 0.5) -> jax.Array:
    """Generalised Charbonnier penalty (x**2 + eps**2) ** alpha, elementwise (a smooth, robust |x| at alpha=0.5)."""
    return (jnp.square(x) + eps * eps) ** alpha


def flow_warp_loss(
    flow: jax.Array, source: jax.Array, target: jax.Array, eps: float = 1e-3, alpha: float = 0.5
) -> jax.Array:
    """Masked photometric warp loss, a float32 scalar.

    flow [N, H, W, 2], source / target [N, H, W, C]. Mean over valid pixels and channels of
    charbonnier(target - warp(source, flow)); pixels whose sample falls outside the source are excluded.
    Returns 0 when no pixel is valid (no NaN).

    Caveat: a flow that sends every sampling point out of view scores 0, and out-of-view pixels get no
    gradient, so a head that jumps there stays there. `FlowHead` starts from ~zero flow to stay clear of it;
    an over-large learning rate can still reach it (seen at Adam lr >= 5e-3 in the synthetic test set-up).
    """
    if source.shape != target.shape:
        raise ValueError(f"source and target must have the same shape, got {tuple(source.shape)} and {tuple(target.shape)}")
    warped, valid = warp(source, flow)
    per_pixel = jnp.mean(charbonnier(target.astype(jnp.float32) - warped.astype(jnp.float32), eps, alpha), axis=-1)
    mask = valid.astype(jnp.float32)
    return jnp.sum(per_pixel * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def count_params(params: Any) -> int:
    """Total number of scalars in a parameter pytree (arrays or jax.ShapeDtypeStruct leaves)."""
    return int(sum(np.prod(leaf.shape, dtype=np.int64) for leaf in jax.tree_util.tree_leaves(params)))


# ----------------------------------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------------------------------


class _Conv(nn.Module):
    """k x k 'SAME' convolution, stride 1, zero padding, as im2col + Dense. x [B, h, w, C] -> [B, h, w, features]."""

    features: int
    kernel: int = 3
    dtype: Any = jnp.float32
    kernel_init: Any = nn.linear.default_kernel_init

    @nn.compact
    def __call__(self, x):
        k = self.kernel
        if k % 2 != 1:
            raise ValueError(f"kernel size must be odd, got {k}")
        if k > 1:
            _, h, w, _ = x.shape
            p = k // 2
            xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
            x = jnp.concatenate([xp[:, i:i + h, j:j + w, :] for i in range(k) for j in range(k)], axis=-1)
        return nn.Dense(self.features, dtype=self.dtype, kernel_init=self.kernel_init, name="proj")(x)


def _pool2(x: jax.Array) -> jax.Array:
    """2x2 average pool, stride 2, over axes 1-2 of [B, h, w, C]; an odd trailing row/column is dropped."""
    b, h, w, c = x.shape
    h2, w2 = h // 2, w // 2
    x = x[:, : 2 * h2, : 2 * w2]
    return x.reshape(b, h2, 2, w2, 2, c).mean(axis=(2, 4))


def correlation_pyramid(f_target: jax.Array, f_source: jax.Array, levels: int) -> list[jax.Array]:
    """All-pairs correlation, pooled over the source axes.

    f_target, f_source [N, h, w, D] -> `levels` arrays, level l of shape [N*h*w, h >> l, w >> l] (float32):
    level 0 is <f_target[n, i, j], f_source[n, u, v]> / sqrt(D) laid out per target pixel (n, i, j).
    """
    n, h, w, d = f_target.shape
    corr = jnp.einsum("nijd,nuvd->nijuv", f_target.astype(jnp.float32), f_source.astype(jnp.float32))
    corr = (corr / np.sqrt(d)).reshape(n * h * w, h, w, 1)
    pyramid = [corr]
    for _ in range(levels - 1):
        pyramid.append(_pool2(pyramid[-1]))
    return [c[..., 0] for c in pyramid]


def _tent(centres: jax.Array, size: int) -> jax.Array:
    """1-D bilinear weights: centres [Q, K] -> [Q, K, size], weight max(0, 1 - |c - u|) on grid point u."""
    grid = jnp.arange(size, dtype=jnp.float32)
    return nn.relu(1.0 - jnp.abs(centres[..., None] - grid))


def lookup_correlation(pyramid: list[jax.Array], flow: jax.Array, radius: int) -> jax.Array:
    """Bilinear (2r+1)^2 windows of each pyramid level around target pixel + flow.

    pyramid from `correlation_pyramid`; flow [N, h, w, 2] (dx, dy) in feature pixels ->
    [N, h, w, levels * (2r+1)^2] float32, window index = (dy + r) * (2r+1) + (dx + r); zero padding outside
    the source map. Bilinear sampling is separable, so a window is Wy @ corr @ Wx^T with tent-weight matrices:
    dense contractions instead of gathers (cheaper to compile and differentiate than take_along_axis).
    """
    n, h, w, _ = flow.shape
    ii, jj = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    y = (ii[None] + flow[..., 1]).reshape(n * h * w, 1)
    x = (jj[None] + flow[..., 0]).reshape(n * h * w, 1)
    offs = jnp.arange(-radius, radius + 1, dtype=jnp.float32)[None]
    feats = []
    for level, corr in enumerate(pyramid):
        s = float(2 ** level)
        # Pooled cell u covers fine pixels [s*u, s*u + s - 1], so its centre is at fine coordinate s*u + (s-1)/2.
        wy = _tent((y + 0.5) / s - 0.5 + offs, corr.shape[1])
        wx = _tent((x + 0.5) / s - 0.5 + offs, corr.shape[2])
        win = jnp.einsum("qau,quv,qbv->qab", wy, corr, wx)
        feats.append(win.reshape(n, h, w, -1))
    return jnp.concatenate(feats, axis=-1)


class MotionEncoder(nn.Module):
    """(correlation features [N,h,w,K], flow [N,h,w,2]) -> motion features [N, h, w, hidden] (last 2 = the flow)."""

    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, corr, flow):
        flow_in = flow.astype(self.dtype)
        c = nn.relu(_Conv(3 * self.hidden // 2, 1, self.dtype, name="corr")(corr.astype(self.dtype)))
        f = nn.relu(_Conv(self.hidden // 2, 3, self.dtype, name="flow")(flow_in))
        m = nn.relu(_Conv(self.hidden - 2, 3, self.dtype, name="fuse")(jnp.concatenate([c, f], axis=-1)))
        return jnp.concatenate([m, flow_in], axis=-1)


class ConvGRU(nn.Module):
    """3x3 convolutional GRU cell. (h [N,h,w,hidden], x [N,h,w,K]) -> new h [N,h,w,hidden].

    z and r come from one convolution with 2 * hidden outputs (the same as two separate convolutions).
    """

    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, h, x):
        zr = nn.sigmoid(_Conv(2 * self.hidden, 3, self.dtype, name="zr")(jnp.concatenate([h, x], axis=-1)))
        z, r = zr[..., : self.hidden], zr[..., self.hidden:]
        q = jnp.tanh(_Conv(self.hidden, 3, self.dtype, name="q")(jnp.concatenate([r * h, x], axis=-1)))
        return (1.0 - z) * h + z * q


class UpdateBlock(nn.Module):
    """One refinement step: (h, context input, corr features, flow) -> (new h, delta flow [N,h,w,2] float32)."""

    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, h, ctx, corr, flow):
        motion = MotionEncoder(self.hidden, self.dtype, name="motion")(corr, flow)
        h = ConvGRU(self.hidden, self.dtype, name="gru")(h, jnp.concatenate([ctx, motion], axis=-1))
        d = nn.relu(_Conv(2 * self.hidden, 3, self.dtype, name="delta1")(h))
        # Tiny init (1/100 of the default std): the untrained head predicts ~zero flow (near-identity warp) instead
        # of a random field of several pixels that pushes sampling points out of view, where the masked warp loss
        # is zero and has no gradient (measured: training collapsed there). Not exactly zero, so that gradients
        # reach the input features from the first step.
        small = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")
        delta = _Conv(2, 3, self.dtype, small, name="delta2")(d)
        return h, delta.astype(jnp.float32)


class _Refine(nn.Module):
    """One scanned iteration: carry (h, flow) -> (h, flow + delta), using the (broadcast) context and pyramid."""

    hidden: int
    radius: int
    stop_flow_grad: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, carry, ctx_in, pyramid):
        state, flow = carry
        if self.stop_flow_grad:
            flow = jax.lax.stop_gradient(flow)
        corr = lookup_correlation(pyramid, flow, self.radius)
        state, delta = UpdateBlock(self.hidden, self.dtype, name="update")(state, ctx_in, corr, flow)
        return (state, flow + delta), None


def convex_upsample(flow: jax.Array, mask_logits: jax.Array, factor: tuple[int, int]) -> jax.Array:
    """RAFT's convex upsampling.

    flow [N, h, w, 2] in feature pixels; mask_logits [N, h, w, 9 * fh * fw]; factor (fh, fw) ->
    [N, h*fh, w*fw, 2] in full-resolution pixels: every fine pixel is a softmax-weighted combination of the
    3x3 coarse neighbourhood of its cell (flow scaled by (fw, fh) for (dx, dy)).
    """
    n, h, w, _ = flow.shape
    fh, fw = factor
    scaled = flow * jnp.asarray([fw, fh], flow.dtype)
    # Edge padding (RAFT pads with zeros): a border pixel's missing neighbours repeat it rather than pulling to 0.
    fp = jnp.pad(scaled, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    neigh = jnp.stack([fp[:, i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=3)  # [N,h,w,9,2]
    weights = jax.nn.softmax(mask_logits.astype(jnp.float32).reshape(n, h, w, fh, fw, 9), axis=-1)
    up = jnp.einsum("nhwabk,nhwkc->nhawbc", weights, neigh)
    return up.reshape(n, h * fh, w * fw, 2)


# ----------------------------------------------------------------------------------------------------------------------
# The flow head
# ----------------------------------------------------------------------------------------------------------------------


class FlowHead(nn.Module):
    """RAFT-style flow from the features of two frames.

    __call__(feat_target [N, h, w, C], feat_source [N, h, w, C], out_size (H, W)) -> flow [N, H, W, 2] float32.

    The flow is in full-resolution pixels, channels (dx, dy) = (along W, along H), and is a backward flow:
    `warp(source_image, flow)(p) ~= target_image(p)`, i.e. warp(x, f)[n, i, j] = bilinear sample of x at
    (i + f[n, i, j, 1], j + f[n, i, j, 0]).

    Inside: a shared feature encoder (LayerNorm, 3x3 conv, ReLU, 1x1 conv) on both maps; the all-pairs
    correlation between target and source (dot product / sqrt(D)) at h x w, pooled `corr_levels - 1` times over
    the source axes; a context encoder on the target features split into the GRU's initial state (tanh) and a
    per-iteration context input (ReLU); `iters` ConvGRU updates from zero flow, each looking up a
    (2r+1)^2 bilinear window per level around the current estimate and predicting a delta flow; then
    upsampling to (H, W), either RAFT's convex upsampling ("convex", needs H % h == W % w == 0) or a bilinear
    resize with the flow scaled by (W/w, H/h) ("bilinear").

    Gradients flow into both input feature maps (it is a regulariser on them). With `stop_flow_grad`
    (RAFT's choice) the estimate used for the next lookup is detached; the hidden state and correlation
    values still carry gradients through every iteration. The last layer of the delta predictor starts at
    1/100 of the usual scale, so the untrained head predicts ~zero flow; the convex mask starts uniform.

    Convolutions run in `dtype`; the correlation volume, the flow and the output are float32. Parameter count
    at the defaults on C = 64 features and a 4x upsampling factor: 628,176 (the convex mask's last layer grows
    with the factor: 129 * 9 * fh * fw).
    """

    hidden: int = 64
    context: int = 32
    corr_levels: int = 3
    corr_radius: int = 3
    iters: int = 4
    feature_dim: int = 64
    upsample: str = "convex"
    stop_flow_grad: bool = True
    dtype: Any = jnp.float32

    def _check(self, feat_target, feat_source, out_size) -> tuple[int, int]:
        if feat_target.ndim != 4 or feat_source.ndim != 4:
            raise ValueError(
                f"feature maps must be [N, h, w, C], got {tuple(feat_target.shape)} and {tuple(feat_source.shape)}"
            )
        if feat_target.shape != feat_source.shape:
            raise ValueError(
                f"target and source feature maps must have the same shape, got {tuple(feat_target.shape)} "
                f"(target) and {tuple(feat_source.shape)} (source)"
            )
        if (
            not isinstance(out_size, (tuple, list))
            or len(out_size) != 2
            or not all(isinstance(s, (int, np.integer)) and s > 0 for s in out_size)
        ):
            raise ValueError(f"out_size must be two positive ints (H, W), got {out_size!r}")
        if self.corr_levels < 1 or self.corr_radius < 0 or self.iters < 1:
            raise ValueError(
                f"need corr_levels >= 1, corr_radius >= 0, iters >= 1; got {self.corr_levels}, "
                f"{self.corr_radius}, {self.iters}"
            )
        _, h, w, _ = feat_target.shape
        coarse = (h >> (self.corr_levels - 1), w >> (self.corr_levels - 1))
        if min(coarse) < 1:
            raise ValueError(
                f"corr_levels={self.corr_levels} pools the {h}x{w} correlation below 1x1; "
                f"use corr_levels <= {1 + int(np.floor(np.log2(min(h, w))))}"
            )
        big_h, big_w = int(out_size[0]), int(out_size[1])
        if self.upsample == "convex":
            if big_h % h or big_w % w:
                raise ValueError(
                    f"convex upsampling needs out_size {big_h}x{big_w} to be an integer multiple of the feature "
                    f"size {h}x{w}; use upsample='bilinear'"
                )
        elif self.upsample != "bilinear":
            raise ValueError(f"upsample must be 'convex' or 'bilinear', got {self.upsample!r}")
        return big_h, big_w

    @nn.compact
    def __call__(self, feat_target, feat_source, out_size):
        big_h, big_w = self._check(feat_target, feat_source, out_size)
        n, h, w, _ = feat_target.shape
        dt = self.dtype

        norm = nn.LayerNorm(dtype=dt, name="in_norm")
        enc1 = _Conv(self.feature_dim, 3, dt, name="fnet1")
        enc2 = _Conv(self.feature_dim, 1, dt, name="fnet2")

        def encode(f):
            return enc2(nn.relu(enc1(norm(f.astype(dt)))))

        pyramid = correlation_pyramid(encode(feat_target), encode(feat_source), self.corr_levels)

        ctx = _Conv(self.hidden + self.context, 3, dt, name="cnet")(norm(feat_target.astype(dt)))
        state = jnp.tanh(ctx[..., : self.hidden])
        ctx_in = nn.relu(ctx[..., self.hidden:])

        # A scan rather than a Python loop: one copy of the update block in the program (compile time on CPU
        # grows with every unrolled copy), with the weights broadcast to all iterations.
        refine = nn.scan(
            _Refine,
            variable_broadcast="params",  # one set of update weights shared by all iterations
            split_rngs={"params": False},
            in_axes=(nn.broadcast, nn.broadcast),
            length=self.iters,
        )(self.hidden, self.corr_radius, self.stop_flow_grad, dt, name="refine")
        (state, flow), _ = refine((state, jnp.zeros((n, h, w, 2), jnp.float32)), ctx_in, pyramid)

        if self.upsample == "convex":
            fh, fw = big_h // h, big_w // w
            m = nn.relu(_Conv(2 * self.hidden, 3, dt, name="mask1")(state))
            # RAFT scales the mask logits by 0.25 to keep the initial softmax soft.
            # Zero init: uniform weights (a smooth 3x3 average) at the start.
            m = 0.25 * _Conv(9 * fh * fw, 1, dt, nn.initializers.zeros, name="mask2")(m)
            return convex_upsample(flow, m, (fh, fw))
        scaled = flow * jnp.asarray([big_w / w, big_h / h], jnp.float32)
        return jax.image.resize(scaled, (n, big_h, big_w, 2), method="bilinear")
