"""Image augmentation for (current, goal) policy pairs, inside the jitted train step.

Both frames of a pair get the SAME random shift and the SAME colour change, so the motion between
them, which the inverse-dynamics label describes, is untouched; the camera in the env is fixed,
so a shift of a few pixels stands in for calibration / viewpoint jitter (the random-shift
augmentation of DrQ, Kostrikov et al. 2020), and the colour change for scene D's unseen colours.

    augment_policy_batch(batch, rng, shift=4, color_jitter=0.1) -> batch
      batch: rgb_cur, rgb_goal float32 [B, H, W, 3] in [-1, 1]; depth_cur, depth_goal [B, H, W, 1]
      (a BC batch without the goal frames is augmented the same way)
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

PAIR_KEYS = ("rgb_cur", "depth_cur", "rgb_goal", "depth_goal")


def _shift(x: jax.Array, dy: jax.Array, dx: jax.Array, pad: int) -> jax.Array:
    """x [H, W, C] shifted by (dy, dx) in [-pad, pad], edge pixels repeated."""
    h, w, c = x.shape
    xp = jnp.pad(x, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    return jax.lax.dynamic_slice(xp, (pad + dy, pad + dx, 0), (h, w, c))


def augment_policy_batch(batch: dict, rng: jax.Array, *, shift: int = 4, color_jitter: float = 0.0) -> dict:
    """The batch with every pair shifted by one random (dy, dx) in [-shift, shift] and, when
    color_jitter > 0, its RGB scaled around the pair's mean by a contrast in [1 - j, 1 + j] and
    offset by a brightness in [-j, j] (same for both frames; clipped to [-1, 1]). Other keys pass
    through. shift = 0 and color_jitter = 0 return the batch unchanged."""
    if shift < 0 or color_jitter < 0:
        raise ValueError(f"shift and color_jitter must be >= 0, got {shift}, {color_jitter}")
    missing = [k for k in PAIR_KEYS[:2] if k not in batch]
    if missing:
        raise ValueError(f"augment_policy_batch needs at least rgb_cur and depth_cur, missing {missing}")
    keys = [k for k in PAIR_KEYS if k in batch]  # a BC batch has no goal frames
    rgb_keys = [k for k in ("rgb_cur", "rgb_goal") if k in batch]
    out = dict(batch)
    b = batch["rgb_cur"].shape[0]
    k_shift, k_con, k_bri = jax.random.split(rng, 3)
    if shift:
        d = jax.random.randint(k_shift, (b, 2), -shift, shift + 1)
        for key in keys:
            out[key] = jax.vmap(lambda x, o: _shift(x, o[0], o[1], shift))(out[key], d)
    if color_jitter:
        con = jax.random.uniform(k_con, (b, 1, 1, 1), minval=1 - color_jitter, maxval=1 + color_jitter)
        bri = jax.random.uniform(k_bri, (b, 1, 1, 1), minval=-color_jitter, maxval=color_jitter)
        mean = sum(jnp.mean(out[k], axis=(1, 2, 3), keepdims=True) for k in rgb_keys) / len(rgb_keys)
        for key in rgb_keys:
            out[key] = jnp.clip((out[key] - mean) * con + mean + bri, -1.0, 1.0)
    return out
