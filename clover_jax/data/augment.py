"""Image augmentation inside the jitted train steps: one random shift and one colour change per
training example, applied identically to every frame of that example.

The camera in the env is fixed, so a shift of a few pixels stands in for calibration / viewpoint
jitter (the random-shift augmentation of DrQ, Kostrikov et al. 2020), and a contrast / brightness
change for scene D's unseen colours. Giving every frame of an example the same transform keeps
what the label describes intact: the motion between a (current, goal) pair for the policy, the
motion from the conditioning frame through the K future frames for the planner.

    augment_policy_batch(batch, rng, shift=4, color_jitter=0.1) -> batch
      batch: rgb_cur, rgb_goal float32 [B, H, W, 3] in [-1, 1]; depth_cur, depth_goal [B, H, W, 1]
      (a BC batch without the goal frames is augmented the same way; rgb_prev / depth_prev, the
      earlier frame of a motion IDM, get the same transform when present)
    augment_clip_batch(batch, rng, shift=4, color_jitter=0.1) -> batch
      batch: cond_rgbd [B, H, W, 4] and frames_rgbd [B, K, H, W, 4], normalised RGB-D in [-1, 1]
      (channels 0-2 RGB, 3 depth: depth is shifted, never colour-changed)
    shift_examples(xs, rng, shift=4) -> xs
      arrays [B, ..., H, W, C] of one batch, each example shifted by one random (dy, dx) shared by
      all the arrays (the planner's embedding loss shifts predicted and true frames alike)
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

PAIR_KEYS = ("rgb_cur", "depth_cur", "rgb_goal", "depth_goal", "rgb_prev", "depth_prev")
CLIP_KEYS = ("cond_rgbd", "frames_rgbd")


def check_augment(shift: int, color_jitter: float) -> None:
    """A clear error for a negative shift or colour jitter (callers check before anything compiles)."""
    if shift < 0 or color_jitter < 0:
        raise ValueError(f"augment shift and color_jitter must be >= 0, got {shift}, {color_jitter}")


def _draw(rng: jax.Array, b: int, shift: int, color_jitter: float):
    """Per-example (offsets [B, 2] in [-shift, shift], contrast [B], brightness [B])."""
    k_shift, k_con, k_bri = jax.random.split(rng, 3)
    d = jax.random.randint(k_shift, (b, 2), -shift, shift + 1)
    con = jax.random.uniform(k_con, (b,), minval=1 - color_jitter, maxval=1 + color_jitter)
    bri = jax.random.uniform(k_bri, (b,), minval=-color_jitter, maxval=color_jitter)
    return d, con, bri


def _shift(x: jax.Array, d: jax.Array, pad: int) -> jax.Array:
    """x [B, ..., H, W, C], each example shifted by its (dy, dx) = d[b] in [-pad, pad] on the
    H, W axes, edge pixels repeated."""
    def one(xi, di):
        widths = [(0, 0)] * (xi.ndim - 3) + [(pad, pad), (pad, pad), (0, 0)]
        xp = jnp.pad(xi, widths, mode="edge")
        start = (0,) * (xi.ndim - 3) + (pad + di[0], pad + di[1], 0)
        return jax.lax.dynamic_slice(xp, start, xi.shape)
    return jax.vmap(one)(x, d)


def shift_examples(xs: tuple, rng: jax.Array, shift: int) -> tuple:
    """Arrays [B, ..., H, W, C] with the same leading B, example b of every array shifted by one
    random (dy, dx) in [-shift, shift] drawn from rng (edge pixels repeated); shift = 0 returns them."""
    check_augment(shift, 0.0)
    if not shift:
        return tuple(xs)
    b = xs[0].shape[0]
    if any(x.shape[0] != b for x in xs):
        raise ValueError(f"shift_examples: arrays of different batch sizes {[tuple(x.shape) for x in xs]}")
    d = jax.random.randint(rng, (b, 2), -shift, shift + 1)
    return tuple(_shift(x, d, shift) for x in xs)


def _recolour(rgbs: list, con: jax.Array, bri: jax.Array) -> list:
    """RGB arrays [B, ..., C] of one set of examples scaled around their joint per-example mean by
    con [B] and offset by bri [B], clipped to [-1, 1]."""
    per = lambda v, x: v.reshape((-1,) + (1,) * (x.ndim - 1))
    mean = sum(jnp.mean(x, axis=tuple(range(1, x.ndim)), keepdims=True) for x in rgbs) / len(rgbs)
    return [jnp.clip((x - mean) * per(con, x) + mean + per(bri, x), -1.0, 1.0) for x in rgbs]


def augment_policy_batch(batch: dict, rng: jax.Array, *, shift: int = 4, color_jitter: float = 0.0) -> dict:
    """The batch with every pair shifted by one random (dy, dx) in [-shift, shift] and, when
    color_jitter > 0, its RGB scaled around the pair's mean by a contrast in [1 - j, 1 + j] and
    offset by a brightness in [-j, j] (same for both frames; clipped to [-1, 1]). Other keys pass
    through. shift = 0 and color_jitter = 0 return the batch unchanged."""
    check_augment(shift, color_jitter)
    missing = [k for k in PAIR_KEYS[:2] if k not in batch]
    if missing:
        raise ValueError(f"augment_policy_batch needs at least rgb_cur and depth_cur, missing {missing}")
    keys = [k for k in PAIR_KEYS if k in batch]  # a BC batch has no goal frames
    rgb_keys = [k for k in ("rgb_cur", "rgb_goal", "rgb_prev") if k in batch]
    out = dict(batch)
    d, con, bri = _draw(rng, batch["rgb_cur"].shape[0], shift, color_jitter)
    if shift:
        for key in keys:
            out[key] = _shift(out[key], d, shift)
    if color_jitter:
        out.update(zip(rgb_keys, _recolour([out[k] for k in rgb_keys], con, bri)))
    return out


def augment_clip_batch(batch: dict, rng: jax.Array, *, shift: int = 4, color_jitter: float = 0.0) -> dict:
    """The planner batch with each clip (conditioning frame and its K future frames together)
    shifted by one random (dy, dx) in [-shift, shift] and, when color_jitter > 0, the clip's RGB
    channels scaled around the clip's mean by a contrast in [1 - j, 1 + j] and offset by a
    brightness in [-j, j] (clipped to [-1, 1]); depth is only shifted. Other keys (text) pass
    through. shift = 0 and color_jitter = 0 return the batch unchanged."""
    check_augment(shift, color_jitter)
    missing = [k for k in CLIP_KEYS if k not in batch]
    if missing:
        raise ValueError(f"augment_clip_batch needs cond_rgbd [B, H, W, 4] and frames_rgbd [B, K, H, W, 4], "
                         f"missing {missing}")
    cond, frames = batch["cond_rgbd"], batch["frames_rgbd"]
    if cond.ndim != 4 or frames.ndim != 5 or frames.shape[:1] + frames.shape[2:] != cond.shape or cond.shape[-1] != 4:
        raise ValueError(f"augment_clip_batch: cond_rgbd must be [B, H, W, 4] and frames_rgbd [B, K, H, W, 4] of the "
                         f"same B, H, W; got {tuple(cond.shape)} and {tuple(frames.shape)}")
    d, con, bri = _draw(rng, cond.shape[0], shift, color_jitter)
    if shift:
        cond, frames = _shift(cond, d, shift), _shift(frames, d, shift)
    if color_jitter:
        clip = jnp.concatenate([cond[:, None], frames], axis=1)  # [B, 1 + K, H, W, 4]
        (rgb,) = _recolour([clip[..., :3]], con, bri)
        clip = jnp.concatenate([rgb, clip[..., 3:]], axis=-1)
        cond, frames = clip[:, 0], clip[:, 1:]
    return dict(batch, cond_rgbd=cond, frames_rgbd=frames)
