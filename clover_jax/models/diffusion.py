"""Gaussian diffusion for the visual planner: cosine schedule, v-prediction, min-SNR weights,
condition dropout, and a batched DDIM sampler with classifier-free guidance.

Schedule: T discrete steps (T = 100 by default), alpha_bar(t) = cos^2(((t/T + s) / (1 + s)) pi / 2)
normalised so alpha_bar(0) = 1, s = 0.008; the model sees the continuous time t/T in [0, 1].
    x_t = sqrt(ab) x_0 + sqrt(1 - ab) eps,      v = sqrt(ab) eps - sqrt(1 - ab) x_0
    x_0 = sqrt(ab) x_t - sqrt(1 - ab) v,        eps = sqrt(1 - ab) x_t + sqrt(ab) v
Loss: mean over pixels of (v_pred - v)^2 times the min-SNR-gamma weight for v-prediction,
min(SNR, gamma) / (SNR + 1), SNR = ab / (1 - ab). RGB and depth noise are drawn separately.

The diffusion variable x_0 is either the future frames themselves or, with `residual=True`, their
change relative to the conditioning frame, residual_scale * (frames - cond) / 2, which lies in
[-residual_scale, residual_scale] and is mostly zero (most of the scene is static); `to_frames` maps
a sample back. Why the scale: the noise schedule assumes data of roughly unit spread (images in
[-1, 1] have std ~0.6), but the halved change of the demonstration clips has std ~0.14, so its
effective signal-to-noise ratio is ~0.02 of the schedule's nominal one and the signal only
emerges in the last ~10% of the trajectory: a 5-10-step DDIM sampler then decides the whole plan in
its last step, from near-pure noise, and returns the blurred conditional mean. Scaling the change
by ~4 (std ~0.56) restores the image regime (as latent diffusion scales its latents to unit
variance); 1 is the unscaled target.

Skip blend (beyond the paper; `skip_sigma_data` sigma_d > 0, 0 = off): the clean estimate is
    x0_hat = g x_t / sqrt(ab) + (1 - g) F,   g = sigma_d^2 / (sigma^2 + sigma_d^2),  sigma^2 = (1 - ab) / ab,
with F the network's output (EDM's c_skip, Karras et al., "Elucidating the Design Space of
Diffusion-Based Generative Models", arXiv 2206.00364, with c_out = 1 - c_skip so that a network
trained without it keeps its meaning at high noise). At low noise the estimate passes x_t's detail
through instead of rebuilding it from the network's patch tokens.
Classifier-free guidance: training drops the text condition (tokens zeroed, mask all true) with
probability `cond_drop`; sampling runs the conditional and the null branch in one batched call and
uses v = (1 + w) v_cond - w v_uncond.

DDIM (eta = 0): `num_steps` <= T evenly spaced times; each step predicts x_0 (clipped to its range),
the implied eps, and moves to the previous time. The loop is selectable: "unroll" (a Python loop
traced into one program), "scan" (lax.scan), or "python" (one jitted step called from Python; not
traceable inside another jit). benchmarks/planner_speed.py measures them.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

SAMPLER_LOOPS = ("unroll", "scan", "python")


def cosine_alpha_bar(num_timesteps: int, s: float = 0.008) -> np.ndarray:
    """alpha_bar at t = 0..T (float64 [T + 1]), alpha_bar[0] = 1, strictly decreasing, > 0."""
    t = np.arange(num_timesteps + 1, dtype=np.float64) / num_timesteps
    f = np.cos((t + s) / (1 + s) * np.pi / 2) ** 2
    ab = f / f[0]
    return np.clip(ab, 1e-5, 1.0)


def min_snr_weight(alpha_bar: jax.Array, gamma: float) -> jax.Array:
    """min-SNR-gamma loss weight for v-prediction: min(SNR, gamma) / (SNR + 1)."""
    snr = alpha_bar / (1.0 - alpha_bar)
    return jnp.minimum(snr, gamma) / (snr + 1.0)


def _bcast(a: jax.Array, x: jax.Array) -> jax.Array:
    return a.reshape(a.shape + (1,) * (x.ndim - a.ndim))


def per_episode_keys(rng: jax.Array, b: int) -> bool:
    """Whether `rng` holds one key per episode ([B, 2] raw keys or [B] typed keys) rather than one
    key for the batch; per-episode keys of another length than B are a ValueError."""
    per_episode = rng.ndim == 2 or (jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) and rng.ndim == 1)
    if per_episode and rng.shape[0] != b:
        raise ValueError(f"per-episode keys must be [B={b}, 2], got {tuple(rng.shape)}")
    return per_episode


class Diffusion:
    """Schedule + losses + sampler around a denoiser `apply(params, x_t, cond, t, text, mask)`.

    The denoiser predicts v for x_t [B, K, H, W, C]; cond [B, H, W, C]; t float [B] in [0, 1];
    text [B, L, D]; mask [B, L].
    """

    def __init__(self, num_timesteps: int = 100, min_snr_gamma: float = 5.0, cond_drop: float = 0.1,
                 residual: bool = True, rgb_channels: int = 3, residual_scale: float = 1.0,
                 skip_sigma_data: float = 0.0):
        if num_timesteps < 2:
            raise ValueError(f"num_timesteps must be >= 2, got {num_timesteps}")
        if not 0.0 <= cond_drop < 1.0:
            raise ValueError(f"cond_drop must be in [0, 1), got {cond_drop}")
        if min_snr_gamma <= 0:
            raise ValueError(f"min_snr_gamma must be > 0, got {min_snr_gamma}")
        if not (np.isfinite(residual_scale) and residual_scale > 0):
            raise ValueError(f"residual_scale must be finite and > 0, got {residual_scale}")
        if not (np.isfinite(skip_sigma_data) and skip_sigma_data >= 0):
            raise ValueError(f"skip_sigma_data must be finite and >= 0 (0: no skip blend), got {skip_sigma_data}")
        self.skip_sigma_data = float(skip_sigma_data)
        self.T = int(num_timesteps)
        self.alpha_bar = jnp.asarray(cosine_alpha_bar(self.T), jnp.float32)
        self.gamma = float(min_snr_gamma)
        self.cond_drop = float(cond_drop)
        self.residual = bool(residual)
        self.rgb_channels = int(rgb_channels)
        self.residual_scale = float(residual_scale) if self.residual else 1.0
        self.x0_bound = self.residual_scale  # |x_0| <= this: the sampler clips its x_0 estimates to it

    # ------------------------------------------------------------------ data <-> diffusion variable
    def to_x0(self, frames: jax.Array, cond: jax.Array) -> jax.Array:
        """frames [B,K,H,W,C] in [-1,1], cond [B,H,W,C] -> diffusion variable x_0."""
        return (0.5 * self.residual_scale) * (frames - cond[:, None]) if self.residual else frames

    def to_frames(self, x0: jax.Array, cond: jax.Array) -> jax.Array:
        if self.residual:
            return jnp.clip((2.0 / self.residual_scale) * x0 + cond[:, None], -1.0, 1.0)
        return jnp.clip(x0, -1.0, 1.0)

    def skip_blend(self, x_t: jax.Array, t: jax.Array, net_out: jax.Array) -> jax.Array:
        """The clean estimate from the network's output F [B, K, H, W, C] at continuous times t [B]
        (the module docstring's skip blend; F itself when skip_sigma_data is 0)."""
        if self.skip_sigma_data == 0.0:
            return net_out
        ab = _bcast(self.alpha_bar[jnp.round(t * self.T).astype(jnp.int32)], x_t)
        sd2 = self.skip_sigma_data ** 2
        g = sd2 / ((1.0 - ab) / ab + sd2)
        return g * x_t / jnp.sqrt(ab) + (1.0 - g) * net_out

    # ------------------------------------------------------------------ training
    def noise(self, rng: jax.Array, shape) -> jax.Array:
        """Gaussian noise for [..., C]: RGB channels and depth channel from separate draws."""
        k_rgb, k_depth = jax.random.split(rng)
        c = self.rgb_channels
        return jnp.concatenate([jax.random.normal(k_rgb, tuple(shape[:-1]) + (c,)),
                                jax.random.normal(k_depth, tuple(shape[:-1]) + (shape[-1] - c,))], axis=-1)

    def q_sample(self, x0: jax.Array, t_idx: jax.Array, eps: jax.Array) -> jax.Array:
        ab = _bcast(self.alpha_bar[t_idx], x0)
        return jnp.sqrt(ab) * x0 + jnp.sqrt(1.0 - ab) * eps

    def v_target(self, x0: jax.Array, t_idx: jax.Array, eps: jax.Array) -> jax.Array:
        ab = _bcast(self.alpha_bar[t_idx], x0)
        return jnp.sqrt(ab) * eps - jnp.sqrt(1.0 - ab) * x0

    def drop_condition(self, rng: jax.Array, text: jax.Array, mask: jax.Array):
        """Per sample, with probability cond_drop: text -> zeros, mask -> all true. Returns
        (text, mask, dropped bool [B])."""
        dropped = jax.random.uniform(rng, (text.shape[0],)) < self.cond_drop
        text = jnp.where(dropped[:, None, None], 0.0, text)
        mask = jnp.where(dropped[:, None], True, mask.astype(bool))
        return text, mask, dropped

    def training_terms(self, rng: jax.Array, frames: jax.Array, cond: jax.Array, text, mask):
        """Everything a loss needs except the model call: dict with x_t, t (continuous), t_idx,
        v (target), weight [B], text, mask (after dropout), x0, eps."""
        k_t, k_eps, k_drop = jax.random.split(rng, 3)
        b = frames.shape[0]
        x0 = self.to_x0(frames, cond)
        t_idx = jax.random.randint(k_t, (b,), 1, self.T + 1)
        eps = self.noise(k_eps, x0.shape)
        text, mask, dropped = self.drop_condition(k_drop, text, mask)
        return {"x_t": self.q_sample(x0, t_idx, eps), "t": t_idx.astype(jnp.float32) / self.T, "t_idx": t_idx,
                "v": self.v_target(x0, t_idx, eps), "weight": min_snr_weight(self.alpha_bar[t_idx], self.gamma),
                "text": text, "mask": mask, "x0": x0, "eps": eps, "dropped": dropped}

    def predict_x0(self, x_t: jax.Array, t_idx: jax.Array, v: jax.Array) -> jax.Array:
        ab = _bcast(self.alpha_bar[t_idx], x_t)
        return jnp.sqrt(ab) * x_t - jnp.sqrt(1.0 - ab) * v

    # ------------------------------------------------------------------ sampling
    def start_time(self, strength: float) -> int:
        """The integer time a sampler started at `strength` (a fraction of the schedule, in (0, 1])
        begins from: round(strength * T), at least 1."""
        if isinstance(strength, bool) or not np.isfinite(strength) or not 0.0 < strength <= 1.0:
            raise ValueError(f"init strength must be in (0, 1] (the fraction of the schedule to run), got {strength}")
        return max(1, int(round(float(strength) * self.T)))

    def timesteps(self, num_steps: int, t_start: int | None = None) -> np.ndarray:
        """DDIM times, descending from t_start (default T), num_steps of them, plus the final 0:
        int [num_steps + 1]."""
        t_start = self.T if t_start is None else int(t_start)
        if not 1 <= t_start <= self.T:
            raise ValueError(f"the sampler's start time must be in [1, {self.T}], got {t_start}")
        if not 1 <= num_steps <= t_start:
            what = "the schedule's length" if t_start == self.T else "the start time of an initialised sampler"
            raise ValueError(f"num_steps must be in [1, {t_start}] ({what}), got {num_steps}")
        return np.round(np.linspace(t_start, 0, num_steps + 1)).astype(np.int32)

    def ddim_step(self, denoise: Callable, x: jax.Array, t_now: int | jax.Array, t_prev: int | jax.Array,
                  cond: jax.Array, text, mask, null_text, null_mask, guidance: float) -> jax.Array:
        """One guided DDIM (eta 0) step from integer time t_now to t_prev < t_now."""
        b = x.shape[0]
        t_now = jnp.asarray(t_now, jnp.int32)
        t_prev = jnp.asarray(t_prev, jnp.int32)
        t_vec = jnp.full((b,), t_now)
        t_cont = t_vec.astype(jnp.float32) / self.T
        if guidance != 0.0:
            v2 = denoise(jnp.concatenate([x, x]), jnp.concatenate([cond, cond]), jnp.concatenate([t_cont, t_cont]),
                         jnp.concatenate([text, null_text]), jnp.concatenate([mask, null_mask]))
            v_c, v_u = v2[:b], v2[b:]
            v = (1.0 + guidance) * v_c - guidance * v_u
        else:
            v = denoise(x, cond, t_cont, text, mask)
        ab = self.alpha_bar[t_now]
        ab_prev = self.alpha_bar[t_prev]
        x0 = jnp.clip(jnp.sqrt(ab) * x - jnp.sqrt(1.0 - ab) * v, -self.x0_bound, self.x0_bound)
        eps = (x - jnp.sqrt(ab) * x0) / jnp.sqrt(1.0 - ab)
        return jnp.sqrt(ab_prev) * x0 + jnp.sqrt(1.0 - ab_prev) * eps

    def sample(self, denoise: Callable, rng: jax.Array, cond: jax.Array, text: jax.Array, mask: jax.Array,
               num_frames: int, *, num_steps: int = 20, guidance: float = 4.0, loop: str = "unroll",
               step_fn: Callable | None = None, x0_init: jax.Array | None = None,
               strength: float = 1.0) -> jax.Array:
        """DDIM sample of the diffusion variable x_0 [B, K, H, W, C].

        denoise(x_t, cond, t, text, mask) -> v. rng: one key [2] or per-episode keys [B, 2] (then
        each episode's noise depends only on its own key, not on its batch-mates).
        loop "python" needs `step_fn`, a jitted `ddim_step` closure (see make_python_step).

        x0_init [B, K, H, W, C] with strength s < 1 (beyond the paper; SDEdit, Meng et al.,
        arXiv 2108.01073): the sampler starts at time round(s * T) from x0_init noised to that
        time, instead of from pure noise at T, and its num_steps DDIM steps run from there to 0.
        s = 1 is the plain sampler (x0_init is then ignored)."""
        if guidance < 0 or not np.isfinite(guidance):
            raise ValueError(f"guidance weight must be finite and >= 0, got {guidance}")
        if loop not in SAMPLER_LOOPS:
            raise ValueError(f"unknown sampler loop {loop!r}; choose one of {SAMPLER_LOOPS}")
        t_start = self.start_time(strength)
        ts = self.timesteps(num_steps, t_start)
        b = cond.shape[0]
        shape = (num_frames,) + cond.shape[1:]
        rng = jnp.asarray(rng)
        if per_episode_keys(rng, b):
            x = jax.vmap(lambda k: self.noise(k, shape))(rng)
        else:
            x = self.noise(rng, (b,) + shape)
        if t_start < self.T:
            if x0_init is None or tuple(x0_init.shape) != (b,) + shape:
                raise ValueError(f"a sampler started at strength {strength} needs x0_init [B, K, H, W, C] = "
                                 f"{(b,) + shape}, got {None if x0_init is None else tuple(x0_init.shape)}")
            x = self.q_sample(x0_init, jnp.full((b,), t_start), x)
        null_text, null_mask = jnp.zeros_like(text), jnp.ones(mask.shape, bool)
        mask = mask.astype(bool)
        if loop == "unroll":
            for t_now, t_prev in zip(ts[:-1], ts[1:]):
                x = self.ddim_step(denoise, x, int(t_now), int(t_prev), cond, text, mask, null_text, null_mask, guidance)
        elif loop == "scan":
            def body(x, tt):
                return self.ddim_step(denoise, x, tt[0], tt[1], cond, text, mask, null_text, null_mask, guidance), None
            x, _ = jax.lax.scan(body, x, jnp.stack([jnp.asarray(ts[:-1]), jnp.asarray(ts[1:])], axis=1))
        else:
            if step_fn is None:
                raise ValueError("loop='python' needs step_fn (Diffusion.make_python_step)")
            for t_now, t_prev in zip(ts[:-1], ts[1:]):
                x = step_fn(x, jnp.int32(t_now), jnp.int32(t_prev), cond, text, mask)
        return x

    def make_python_step(self, denoise: Callable, guidance: float) -> Callable:
        """A jitted single DDIM step for loop="python": step(params, x, t_now, t_prev, cond, text,
        mask, **extra), with denoise(params, x_t, cond, t, text, mask, **extra) -> v (extra: keyword
        inputs such as the planner's hint). The parameters are an argument,
        not a closure constant, so one compiled step serves every checkpoint of the same shapes
        (bind them with functools.partial to get sample()'s step_fn)."""
        def step(params, x, t_now, t_prev, cond, text, mask, **extra):
            mask = mask.astype(bool)
            den = lambda *a: denoise(params, *a, **extra)
            return self.ddim_step(den, x, t_now, t_prev, cond, text, mask, jnp.zeros_like(text),
                                  jnp.ones(mask.shape, bool), guidance)
        return jax.jit(step)
