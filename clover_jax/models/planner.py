"""The visual planner as one model: video UNet denoiser + training-only flow head + diffusion.

`build_planner(config)` -> `VisualPlanner` (the builder that checkpoints name), with pure functions:
  init(rng) -> params                      (UNet and flow head; the flow head only trains)
  denoise(params, x_t, cond, t, text, mask, hint=None) -> v [B, K, H, W, 4] (the network outputs x0; v derived)
  sample(params, rng, cond, text, mask, num_steps=, guidance=, loop=, chunk=, hint=None)
      -> frames [B, K, H, W, 4] in [-1, 1]
make_planner_loss(planner, config) -> loss_fn(params, batch, rng) for clover_jax.training.

Batches are those of clover_jax.data.loaders.PlannerClipLoader: cond_rgbd [B, H, W, 4],
frames_rgbd [B, K, H, W, 4] (RGB and depth in [-1, 1]), lang_tokens [B, L, 384], lang_mask [B, L],
and, for a planner built with model.hint, hint_rgbd [B, K, H, W, 4].

Retrieval hint (beyond the paper, model.hint, off in every preset): the planner is also given the
change (future minus conditioning frame, normalised units, [B, K, H, W, 4]) of the most similar
same-task training clip (clover_jax.control.retrieval_planner; in training the nearest clip of
another segment, so a clip never sees its own future). The hint is part of the observation: both
branches of classifier-free guidance see it and condition dropout drops only the text.

Flow regulariser (training only): the UNet's decoder features of consecutive predicted frames
(k, k+1) feed a RAFT-style flow head (clover_jax.models.flow) whose flow warps the *ground-truth*
frame k towards frame k+1; the masked Charbonnier warping error, times `flow.weight`, is added to
the diffusion loss, so the UNet's features must carry the motion between frames. With
`flow.pairs_per_clip` = P > 0, P random pairs per clip are used (a CPU saving).
"""
from __future__ import annotations

import functools
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.data.augment import augment_clip_batch, check_augment, shift_examples
from clover_jax.models.diffusion import Diffusion, per_episode_keys
from clover_jax.models.unet import VideoUNet


class PlannerNet(nn.Module):
    """UNet + flow head under one parameter tree ({"unet": ..., "flow": ...})."""

    unet: VideoUNet
    flow_kwargs: dict

    def setup(self):
        from clover_jax.models.flow import FlowHead

        self.flow = FlowHead(**self.flow_kwargs)

    def __call__(self, x_t, cond, t, text, mask, return_features: bool = False, hint=None):
        return self.unet(x_t, cond, t, text, mask, return_features=return_features, hint=hint)

    def flow_between(self, feat_target, feat_source, out_size):
        return self.flow(feat_target, feat_source, out_size)

    def init_all(self, x_t, cond, t, text, mask):
        hint = jnp.zeros_like(x_t) if self.unet.hint else None
        _, feats = self.unet(x_t, cond, t, text, mask, return_features=True, hint=hint)
        f = feats[:, 0]
        return self.flow(f, f, x_t.shape[2:4])


class VisualPlanner:
    """See the module docstring."""

    def __init__(self, net: PlannerNet, diffusion: Diffusion, *, image_size: int, num_frames: int, lang_dim: int,
                 channels: int = 4):
        self.net, self.diffusion = net, diffusion
        self.image_size, self.num_frames, self.lang_dim, self.channels = image_size, num_frames, lang_dim, channels
        self._python_steps: dict = {}

    @property
    def uses_hint(self) -> bool:
        """Whether the network takes a retrieval hint (model.hint)."""
        return bool(self.net.unet.hint)

    def hint_x0(self, hint):
        """A hint in normalised change units [B, K, H, W, 4] -> the network's output units."""
        return (self.diffusion.residual_scale / 2.0) * hint

    def _python_step(self, guidance: float):
        """The jitted DDIM step of loop="python" for this guidance weight, built once per planner."""
        if guidance not in self._python_steps:
            self._python_steps[guidance] = self.diffusion.make_python_step(self.denoise, guidance)
        return self._python_steps[guidance]

    def _dummy(self, b: int = 1, length: int = 4):
        s, k, c = self.image_size, self.num_frames, self.channels
        return (jnp.zeros((b, k, s, s, c)), jnp.zeros((b, s, s, c)), jnp.zeros((b,)),
                jnp.zeros((b, length, self.lang_dim)), jnp.ones((b, length), bool))

    def init(self, rng: jax.Array):
        return jax.jit(lambda r: self.net.init(r, *self._dummy(), method=PlannerNet.init_all))(rng)

    def check_inputs(self, cond, text, mask, hint=None) -> None:
        """Clear errors for inputs of the wrong shape or range (before anything compiles)."""
        s, c = self.image_size, self.channels
        want = (cond.shape[0], self.num_frames, s, s, c)
        if self.uses_hint and (hint is None or tuple(hint.shape) != want):
            raise ValueError(f"this planner takes a retrieval hint [B, K, H, W, C] = {want} (model.hint), got "
                             f"{None if hint is None else tuple(hint.shape)}")
        if not self.uses_hint and hint is not None:
            raise ValueError("this planner was trained without a retrieval hint (model.hint = False), but got one")
        if hint is not None and not isinstance(hint, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(hint))):
            raise ValueError("the retrieval hint holds non-finite values")
        if cond.ndim != 4 or tuple(cond.shape[1:]) != (s, s, c):
            raise ValueError(f"conditioning frame must be [B, {s}, {s}, {c}] (the planner's image size), "
                             f"got {tuple(cond.shape)}")
        if text.ndim != 3 or text.shape[-1] != self.lang_dim or text.shape[0] != cond.shape[0]:
            raise ValueError(f"text tokens must be [B={cond.shape[0]}, L, {self.lang_dim}], got {tuple(text.shape)}")
        if tuple(mask.shape) != tuple(text.shape[:2]):
            raise ValueError(f"text mask must be [B, L] = {tuple(text.shape[:2])}, got {tuple(mask.shape)}")
        if not isinstance(cond, jax.core.Tracer):
            lo, hi = float(jnp.min(cond)), float(jnp.max(cond))
            if not (np.isfinite(lo) and np.isfinite(hi)) or lo < -1.0 - 1e-4 or hi > 1.0 + 1e-4:
                raise ValueError(f"conditioning frame values must lie in [-1, 1] (normalised RGB-D), got [{lo}, {hi}]")

    def check_init_strength(self, init_strength: float) -> bool:
        """Whether `init_strength` starts the sampler from an init (< 1); a strength outside (0, 1],
        or one < 1 for a planner without the residual target, is a clear error."""
        self.diffusion.start_time(init_strength)
        if init_strength < 1.0 and not self.diffusion.residual:
            raise ValueError("an initialised sampler (init_strength < 1) needs the residual target "
                             "(diffusion.residual): its init is a change against the conditioning frame")
        return init_strength < 1.0

    def check_init(self, b: int, init, init_strength: float) -> None:
        """Clear errors for a sampler initialisation (`sample`'s init / init_strength)."""
        if not self.check_init_strength(init_strength):
            if init is not None:
                raise ValueError("an init plan needs init_strength < 1 (at 1 the sampler starts from pure noise)")
            return
        want = (b, self.num_frames, self.image_size, self.image_size, self.channels)
        if init is None or tuple(init.shape) != want:
            raise ValueError(f"init_strength {init_strength} needs an init plan [B, K, H, W, C] = {want}, got "
                             f"{None if init is None else tuple(init.shape)}")
        if not isinstance(init, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(init))):
            raise ValueError("the init plan holds non-finite values")

    def v_from_x0(self, x_t, t, x0_pred):
        """v implied by a clean-sample prediction: v = (sqrt(ab) x_t - x0) / sqrt(1 - ab)."""
        ab = self.diffusion.alpha_bar[jnp.round(t * self.diffusion.T).astype(jnp.int32)]
        ab = ab.reshape(ab.shape + (1,) * (x_t.ndim - 1))
        return (jnp.sqrt(ab) * x_t - x0_pred) / jnp.sqrt(1.0 - ab)

    def denoise(self, params, x_t, cond, t, text, mask, hint=None):
        """v-prediction [B, K, H, W, 4]. The network itself outputs the clean sample x0 and v is
        derived from it: the space-to-depth input layer is narrower than the noise it would have
        to carry through to predict v (or eps) directly, while x0 (mostly zero in residual form)
        needs no noise in the output. Training minimises the min-SNR-weighted v error of this v,
        which equals the min(SNR, gamma)-weighted x0 error.

        hint: [B', K, H, W, 4] in the network's units (hint_x0), B' = B, or B / 2 for a guided
        call of both branches (the two halves see the same hint)."""
        if hint is not None and hint.shape[0] != x_t.shape[0]:
            hint = jnp.concatenate([hint] * (x_t.shape[0] // hint.shape[0]))
        out = self.net.apply(params, x_t, cond, t, text, mask, hint=hint)
        return self.v_from_x0(x_t, t, self.diffusion.skip_blend(x_t, t, out))

    def sample(self, params, rng, cond, text, mask, *, num_steps: int, guidance: float, loop: str = "unroll",
               chunk: int = 0, hint=None, init=None, init_strength: float = 1.0, change_threshold: float = 0.0):
        """Future frames [B, K, H, W, 4] in [-1, 1] (conditioning frame added back when residual).

        hint: the retrieval hint [B, K, H, W, 4] in normalised change units, for a planner built
        with model.hint (and only then).

        init [B, K, H, W, 4] in the same units, with init_strength s < 1 (beyond the paper, any
        residual planner): the sampler starts from that change noised to time s * T rather than
        from pure noise (`Diffusion.sample`), so the plan is `init` refined by the model; s = 1
        (default) is the paper's sampler and needs no init.

        change_threshold tau > 0 (beyond the paper): pixels whose change against the conditioning
        frame is at most tau in every channel are reset to it (`keep_large_changes`); 0 (default)
        keeps the sampler's frames as they are.

        chunk c > 0 (loops "unroll" / "scan" only) samples the episodes c at a time, one after the
        other inside the same program (`lax.map` over micro-batches; the batch is padded to a
        multiple of c and the padding dropped). With per-episode keys [B, 2] every episode's frames
        are the same function of its own key either way (up to float rounding); one key [2] is
        split into per-episode keys first, a different draw from the unchunked batch's. On a 2-core
        CPU chunks of 4 cost 0.70-0.85x the whole batch's time per episode at 5 DDIM steps and the
        same at 20 (benchmarks/planner_speed.py --chunks), so the evaluation leaves it 0."""
        self.check_inputs(cond, text, mask, hint)
        self.check_init(cond.shape[0], init, init_strength)
        check_change_threshold(change_threshold)
        chunk = check_chunk(chunk)
        b = cond.shape[0]
        if chunk and chunk < b:
            if loop == "python":
                raise ValueError("chunk > 0 needs a traced sampler loop ('unroll' or 'scan'), not 'python'")
            rng = jnp.asarray(rng)
            keys = rng if per_episode_keys(rng, b) else jax.random.split(rng, b)
            n = -(-b // chunk)
            pad = n * chunk - b
            split = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]).reshape((n, chunk) + x.shape[1:])
            extra = {name: x for name, x in (("hint", hint), ("init", init)) if x is not None}
            one = lambda a: self.sample(params, *a[0], num_steps=num_steps, guidance=guidance, loop=loop,
                                        init_strength=init_strength, change_threshold=change_threshold, **a[1])
            inputs = ((keys, cond, text, mask), extra)
            out = jax.lax.map(one, jax.tree_util.tree_map(split, inputs))
            return out.reshape((n * chunk,) + out.shape[2:])[:b]
        hint = None if hint is None else self.hint_x0(hint)
        den = lambda x, c, t, tx, m: self.denoise(params, x, c, t, tx, m, hint=hint)
        step_fn = (functools.partial(self._python_step(float(guidance)), params, hint=hint) if loop == "python"
                   else None)
        x0 = self.diffusion.sample(den, rng, cond, text, mask, self.num_frames, num_steps=num_steps,
                                   guidance=guidance, loop=loop, step_fn=step_fn,
                                   x0_init=None if init is None else self.hint_x0(init), strength=init_strength)
        return keep_large_changes(self.diffusion.to_frames(x0, cond), cond, change_threshold)


def check_change_threshold(threshold) -> float:
    """`keep_large_changes`' threshold as a float in [0, 2) (normalised units; 0: off)."""
    t = float(threshold)
    if not np.isfinite(t) or not 0.0 <= t < 2.0:
        raise ValueError(f"change threshold must be in [0, 2) (normalised [-1, 1] units; 0 keeps every change), "
                         f"got {threshold!r}")
    return t


def keep_large_changes(frames, cond, threshold: float):
    """frames [B, K, H, W, C] and cond [B, H, W, C] (normalised, [-1, 1]) -> frames with every pixel
    whose largest channel change against cond is <= threshold set back to cond.

    Beyond the paper: a sampler-side prior that most of the scene is static. A planner's frames
    carry a low-amplitude haze of change over the static scene that the true future has not (on
    16 scene-D validation clips, 42% of a refined plan's pixels change by more than 0.02, 12% of
    the truth's) and that a state can never reach. threshold 0 returns frames unchanged."""
    threshold = check_change_threshold(threshold)
    if threshold == 0.0:
        return frames
    xp = jnp if isinstance(frames, jax.Array) or isinstance(cond, jax.Array) else np
    base = cond[:, None]
    moved = xp.max(xp.abs(frames - base), axis=-1, keepdims=True) > threshold
    return xp.where(moved, frames, xp.broadcast_to(base, frames.shape))


def check_chunk(chunk) -> int:
    """The sampler's micro-batch size as an int >= 0 (0: the whole batch in one call)."""
    if isinstance(chunk, bool) or int(chunk) != chunk or int(chunk) < 0:
        raise ValueError(f"sampler chunk must be an integer >= 0 (0: one call for the whole batch), got {chunk!r}")
    return int(chunk)


def build_planner(config) -> VisualPlanner:
    """The planner described by `config` (a ConfigDict from clover_jax.configs.planner)."""
    m, d = config.model, config.diffusion
    unet = VideoUNet(channels=tuple(m.channels), num_res_blocks=int(m.num_res_blocks), attn_levels=tuple(m.attn_levels),
                     heads=int(m.heads), groups=int(m.groups), patch=int(m.patch), out_channels=4,
                     text_latents=int(m.text_latents), text_dim=int(m.text_dim), text_depth=int(m.text_depth),
                     max_frames=max(16, int(m.num_frames)), feature_level=int(m.feature_level),
                     hint=bool(m.get("hint", False)), full_res_width=int(m.get("full_res_width", 0)))
    if unet.full_res_width < 0:
        raise ValueError(f"model.full_res_width must be >= 0 (0: no full-resolution head), got {unet.full_res_width}")
    if unet.hint and not bool(d.residual):
        raise ValueError("model.hint (a retrieval hint in change units) needs the residual target (diffusion.residual)")
    if not 0 <= int(m.feature_level) < len(m.channels):
        raise ValueError(f"model.feature_level must index one of the {len(m.channels)} levels, got {m.feature_level}")
    flow_kwargs = dict(hidden=int(m.flow_hidden), context=int(m.flow_context), corr_levels=int(m.flow_corr_levels),
                       corr_radius=int(m.flow_corr_radius), iters=int(m.flow_iters))
    diffusion = Diffusion(num_timesteps=int(d.num_timesteps), min_snr_gamma=float(d.min_snr_gamma),
                          cond_drop=float(d.cond_drop), residual=bool(d.residual),
                          residual_scale=float(d.get("residual_scale", 1.0)),
                          skip_sigma_data=float(d.get("skip_sigma_data", 0.0)))
    return VisualPlanner(PlannerNet(unet=unet, flow_kwargs=flow_kwargs), diffusion, image_size=int(m.image_size),
                         num_frames=int(m.num_frames), lang_dim=int(m.lang_dim))


def make_goal_embedder(policy, policy_params, policy_norm: dict, planner_norm: dict) -> Callable[[jax.Array], jax.Array]:
    """embed(rgbd [N, H, W, 4] planner-normalised) -> [N, E]: a frozen IDM's goal-query embedding
    (clover_jax.models.policy.Policy), differentiable in the frames, for the planner's embedding loss."""
    from clover_jax.data.loaders import planner_to_policy_frames

    if getattr(policy, "kind", None) != "idm":
        raise ValueError("the planner's embedding loss needs an inverse-dynamics policy (a model with a goal query)")

    def embed(rgbd):  # policy_params are closed-over constants: the loss's gradient never reaches them
        rgb, depth = planner_to_policy_frames(rgbd, planner_norm, policy_norm)
        return policy.embed(policy_params, rgb, depth, "goal")

    return embed


def goal_embedder_from_checkpoint(path: str, planner_norm: dict, image_size: int) -> Callable[[jax.Array], jax.Array]:
    """make_goal_embedder for the IDM checkpoint folder `path`; its image size must be the planner's."""
    from clover_jax.models.policy import Policy
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir

    policy, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(path, "embed_loss.policy_ckpt"))
    if not isinstance(policy, Policy):
        raise ValueError(f"embed_loss.policy_ckpt {path!r} holds a {type(policy).__name__}; the goal-embedding "
                         "loss takes one IDM (its cosine distance)")
    if int(policy.image_size) != int(image_size):
        raise ValueError(f"embed_loss.policy_ckpt {path!r} takes {policy.image_size} px frames, the planner makes "
                         f"{image_size} px ones")
    return make_goal_embedder(policy, params, meta["dataset_stats"], planner_norm)


def make_planner_loss(planner: VisualPlanner, config, augment_config=None,
                      goal_embedder: Callable[[jax.Array], jax.Array] | None = None) -> Callable[[Any, dict, jax.Array], tuple]:
    """loss_fn(params, batch, rng) -> (loss, metrics): min-SNR-weighted v-MSE + flow.weight * warp loss
    (+ embed_loss.weight * embedding loss, beyond the paper, off by default).

    augment_config (training only; None for evaluation; beyond the paper, off in every preset):
    `shift` pixels and `color_jitter`, applied with `rng` to each clip as a whole, the same
    transform for its conditioning and future frames (clover_jax.data.augment.augment_clip_batch).

    With diffusion.motion_weight = a > 0 (beyond the paper; 0 is its recipe) each pixel's squared
    error is weighted 1 + a on "changed" pixels, those whose true future frame differs from the
    conditioning frame by more than diffusion.motion_threshold (normalised units, any channel):
    the arm and the moved objects are a few percent of the image, so an unweighted loss is
    dominated by the static scene and a planner that copies its conditioning frame scores well.

    With embed_loss.weight = w > 0 (beyond the paper) `goal_embedder` (make_goal_embedder: a frozen
    IDM's goal query) embeds the predicted clean frames and the true ones, and w times their mean
    cosine distance is added, over all K frames of the clips whose text was not dropped (the
    unconditional branch keeps the paper's loss), or of every clip with embed_loss.uncond = True
    (classifier-free guidance scales cond minus uncond, so a texture only the conditional branch
    learned is amplified by the guidance weight). Uniform over noise levels: at high noise the
    prediction is the conditional mean of the future, and this term asks that mean to point the
    IDM where the true future does. With embed_loss.shift = s > 0 the predicted and the true
    frames of a clip are shifted alike by one random (dy, dx) in [-s, s] before the IDM sees them:
    a texture tuned to the ViT's fixed patch grid should not survive the shift, motion does.

    Metrics: loss, diffusion_loss, v_mse (unweighted), x0_mse (implied clean-sample error),
    x0_mse_changed (the same on changed pixels only), changed_fraction, flow_loss (0 when the
    regulariser is off), embed_loss (0 when off).
    """
    from clover_jax.models.policy import cosine_distance

    embed_config = config.get("embed_loss", {})
    w_embed = float(embed_config.get("weight", 0.0))
    if not (np.isfinite(w_embed) and w_embed >= 0):
        raise ValueError(f"embed_loss.weight must be finite and >= 0, got {w_embed}")
    embed_uncond = bool(embed_config.get("uncond", False))
    embed_shift = int(embed_config.get("shift", 0))
    if embed_shift < 0:
        raise ValueError(f"embed_loss.shift must be >= 0 pixels, got {embed_shift}")
    if w_embed > 0 and goal_embedder is None:
        raise ValueError("embed_loss.weight > 0 needs a goal_embedder (an IDM checkpoint in embed_loss.policy_ckpt)")
    diff = planner.diffusion
    w_flow = float(config.flow.weight)
    motion_w = float(config.diffusion.get("motion_weight", 0.0))
    motion_tau = float(config.diffusion.get("motion_threshold", 0.1))
    if motion_w < 0 or not 0.0 < motion_tau < 2.0:
        raise ValueError(f"diffusion.motion_weight must be >= 0 and motion_threshold in (0, 2), got "
                         f"{motion_w} and {motion_tau}")
    pairs = int(config.flow.pairs_per_clip)
    k = planner.num_frames
    shift = int(augment_config.shift) if augment_config is not None else 0
    jitter = float(augment_config.color_jitter) if augment_config is not None else 0.0
    check_augment(shift, jitter)
    if planner.uses_hint and (shift or jitter):
        raise ValueError("clip augmentation does not transform the retrieval hint: use augment.shift = 0 and "
                         "augment.color_jitter = 0 with model.hint")

    def loss_fn(params, batch, rng):
        if shift or jitter:  # the paper recipe's random streams stay as they were when this is off
            rng, k_aug = jax.random.split(rng)
            batch = augment_clip_batch(batch, k_aug, shift=shift, color_jitter=jitter)
        k_terms, k_pairs = jax.random.split(rng)
        cond, frames = batch["cond_rgbd"], batch["frames_rgbd"]
        terms = diff.training_terms(k_terms, frames, cond, batch["lang_tokens"], batch["lang_mask"])
        use_flow = w_flow > 0 and k > 1
        hint = None
        if planner.uses_hint:
            if "hint_rgbd" not in batch:
                raise ValueError("a planner with model.hint trains on batches with hint_rgbd [B, K, H, W, 4] "
                                 "(PlannerClipLoader(hints=...))")
            hint = planner.hint_x0(batch["hint_rgbd"])
        out = planner.net.apply(params, terms["x_t"], cond, terms["t"], terms["text"], terms["mask"],
                                return_features=use_flow, hint=hint)
        x0_out, feats = out if use_flow else (out, None)
        x0_out = diff.skip_blend(terms["x_t"], terms["t"], x0_out)
        v_pred = planner.v_from_x0(terms["x_t"], terms["t"], x0_out)
        sq = (v_pred - terms["v"]) ** 2
        # pixels whose RGB-D changes against the conditioning frame (the arm, moved objects) [B,K,H,W,1]
        changed = (jnp.max(jnp.abs(frames - cond[:, None]), axis=-1, keepdims=True) > motion_tau).astype(sq.dtype)
        per = jnp.mean(sq * (1.0 + motion_w * changed), axis=(1, 2, 3, 4))
        diffusion_loss = jnp.mean(per * terms["weight"])
        x0_pred = diff.predict_x0(terms["x_t"], terms["t_idx"], v_pred)
        x0_err = (x0_pred - terms["x0"]) ** 2
        x0_err = x0_err / diff.residual_scale ** 2  # in units of the halved change, whatever the scale
        metrics = {"diffusion_loss": diffusion_loss, "v_mse": jnp.mean(sq), "x0_mse": jnp.mean(x0_err),
                   "x0_mse_changed": jnp.sum(x0_err * changed) / jnp.maximum(jnp.sum(changed) * x0_err.shape[-1], 1.0),
                   "changed_fraction": jnp.mean(changed)}
        loss = diffusion_loss
        if use_flow:
            from clover_jax.models.flow import flow_warp_loss

            b = frames.shape[0]
            n_pairs = k - 1 if pairs <= 0 else min(pairs, k - 1)
            # n_pairs distinct source indices j in [0, K-2] per clip
            j = jnp.argsort(jax.random.uniform(k_pairs, (b, k - 1)), axis=1)[:, :n_pairs]
            take = lambda x, idx: jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)
            f_src, f_tgt = take(feats, j), take(feats, j + 1)
            g_src, g_tgt = take(frames, j), take(frames, j + 1)
            flat = lambda x: x.reshape((b * n_pairs,) + x.shape[2:])
            flow = planner.net.apply(params, flat(f_tgt), flat(f_src), frames.shape[2:4],
                                     method=PlannerNet.flow_between)
            flow_loss = flow_warp_loss(flow, flat(g_src), flat(g_tgt))
            loss = loss + w_flow * flow_loss
            metrics["flow_loss"] = flow_loss
        else:
            metrics["flow_loss"] = jnp.zeros(())
        if w_embed > 0:
            b, kk = frames.shape[:2]
            flat = lambda x: x.reshape((b * kk,) + x.shape[2:])
            pred_frames, true_frames = diff.to_frames(x0_out, cond), frames
            if embed_shift:  # its own stream, so the other draws stay as they are without it
                pred_frames, true_frames = shift_examples((pred_frames, true_frames), jax.random.fold_in(rng, 7),
                                                          embed_shift)
            e_hat = goal_embedder(flat(pred_frames))
            e_true = jax.lax.stop_gradient(goal_embedder(flat(true_frames)))
            dist = jnp.mean(cosine_distance(e_hat, e_true).reshape(b, kk), axis=1)
            keep = jnp.ones_like(dist) if embed_uncond else (~terms["dropped"]).astype(dist.dtype)
            embed_loss = jnp.sum(dist * keep) / jnp.maximum(jnp.sum(keep), 1.0)
            loss = loss + w_embed * embed_loss
            metrics["embed_loss"] = embed_loss
        else:
            metrics["embed_loss"] = jnp.zeros(())
        metrics["loss"] = loss
        return loss, metrics

    return loss_fn
