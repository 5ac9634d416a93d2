"""Configs for the visual planner (text-conditioned RGB-D video diffusion).

`get_config(preset)` returns an `ml_collections.ConfigDict`; presets:
  tiny   unit tests: 16 px, 2 frames, widths (8, 16), no space-to-depth; seconds per step
  cpu    the CPU default: 64 px (the policy's image size, so a plan feeds the policy directly),
         K = 8 frames every 5 steps, computed on a 16x16 grid (space-to-depth 4), widths
         (32, 64, 128) at 16/8/4, attention at 8x8, 4x4 and in the middle, residual (change)
         prediction, flow head on the 16x16 decoder features; sized by
         benchmarks/planner_speed.py to train in about an hour on a 2-core CPU (space-to-depth 2
         with widths (32, 64, 96) cost ~4x more per step)
  paper  accelerators: 128 px, base 64 with multipliers (1, 2, 3, 4, 5), 2 residual blocks per
         level, attention at 16x16 and 8x8, no space-to-depth, batch 32, 300k steps

Sections:
  model      UNet architecture (must match to resume or load a checkpoint) and image size; `hint`
             (beyond the paper, off): the network also reads the change of the most similar
             same-task training clip (a retrieval hint, clover_jax.models.planner); `full_res_width`
             (beyond the paper, 0 = off): a residual head at the image's own resolution
  diffusion  schedule length T, min-SNR gamma, condition dropout, residual target and its scale,
             motion weight
  flow       optical-flow regulariser: weight (0 disables it), RAFT-style head sizes, pairs per clip
  augment    beyond the paper, off: per-clip random shift (pixels) and colour jitter in training
  embed_loss beyond the paper, off: weight and IDM checkpoint of the goal-embedding loss; whether it
             also trains the unconditional branch; a random shift of both frames before the IDM
  sample     DDIM steps, guidance weight, sampler loop
  optim, ema, train  as for the policy (clover_jax.training)
  data       dataset path, frames K, frame stride
"""
from __future__ import annotations

import ml_collections

PRESETS = ("tiny", "cpu", "paper")


def _base() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.preset = "cpu"

    c.model = ml_collections.ConfigDict()
    c.model.image_size = 64
    c.model.num_frames = 8
    c.model.channels = (32, 64, 128)
    c.model.num_res_blocks = 1
    c.model.attn_levels = (1, 2)
    c.model.heads = 4
    c.model.groups = 8
    c.model.patch = 4
    c.model.text_dim = 128
    c.model.text_latents = 8
    c.model.text_depth = 1
    c.model.lang_dim = 384
    c.model.feature_level = 0  # decoder level whose features the flow head reads (16x16 at 64 px, patch 4)
    c.model.flow_hidden = 48
    c.model.flow_context = 32
    c.model.flow_corr_levels = 3
    c.model.flow_corr_radius = 3
    c.model.flow_iters = 4
    c.model.hint = False  # beyond the paper: a retrieval hint input (the nearest training clip's change)
    # beyond the paper: width of a residual head at the image's own resolution (clover_jax.models.unet.FullResHead),
    # which the space-to-depth grid's single output conv cannot replace; 0 = off
    c.model.full_res_width = 0

    c.diffusion = ml_collections.ConfigDict()
    c.diffusion.num_timesteps = 100
    c.diffusion.min_snr_gamma = 5.0
    c.diffusion.cond_drop = 0.1
    c.diffusion.residual = True
    # x_0 = residual_scale * (frames - cond) / 2: the halved change has std ~0.14 on the demonstration
    # clips, x4 brings it to ~0.56, the spread the cosine schedule is built for (1 = unscaled;
    # clover_jax.models.diffusion says why)
    c.diffusion.residual_scale = 4.0
    # beyond the paper: sigma_d of the skip blend (clover_jax.models.diffusion): at low noise the clean
    # estimate takes x_t's own detail, which the network's coarse output layer cannot rebuild. 0 = off
    c.diffusion.skip_sigma_data = 0.0
    c.diffusion.motion_weight = 0.0  # beyond the paper: extra loss weight on pixels that change (0 = off)
    c.diffusion.motion_threshold = 0.1  # |future - cond| (normalised [-1, 1] units) above which a pixel "changes"

    c.flow = ml_collections.ConfigDict()
    c.flow.weight = 0.1  # lambda of the warping loss; 0 trains without the regulariser
    c.flow.pairs_per_clip = 1  # consecutive-frame pairs per clip the flow head runs on (0: all K - 1)

    # beyond the paper, off by default: one random shift / contrast-brightness change per clip, the
    # same for its conditioning and future frames (training only)
    c.augment = ml_collections.ConfigDict()
    c.augment.shift = 0
    c.augment.color_jitter = 0.0

    # beyond the paper, off: cosine distance between a frozen IDM's goal-query embeddings of the
    # predicted clean frames and of the true ones, added with this weight (the planner learns what
    # steers that IDM); the IDM is a policy checkpoint folder whose image size matches the planner's
    c.embed_loss = ml_collections.ConfigDict()
    c.embed_loss.weight = 0.0
    c.embed_loss.policy_ckpt = ""
    c.embed_loss.uncond = False  # True: the term also on clips whose text was dropped (the unconditional branch)
    c.embed_loss.shift = 0  # > 0: predicted and true frames shifted alike by a random (dy, dx) before the IDM

    c.sample = ml_collections.ConfigDict()
    c.sample.num_steps = 10
    c.sample.guidance = 4.0
    c.sample.loop = "unroll"

    c.optim = ml_collections.ConfigDict()
    c.optim.lr = 5e-4
    c.optim.weight_decay = 0.0
    c.optim.b1 = 0.9
    c.optim.b2 = 0.99
    c.optim.warmup_steps = 200
    c.optim.decay_at = 0.8
    c.optim.decay_factor = 0.3
    c.optim.grad_clip = 1.0

    c.ema = ml_collections.ConfigDict()
    c.ema.decay = 0.995
    c.ema.every = 1
    c.ema.warmup = True

    c.train = ml_collections.ConfigDict()
    c.train.seed = 0
    c.train.num_steps = 1600
    c.train.batch_size = 8
    c.train.steps_per_call = 1
    c.train.log_every = 50
    c.train.eval_every = 200
    c.train.eval_batches = 2
    c.train.ckpt_every = 200
    c.train.max_to_keep = 2
    c.train.sample_every = 400  # sample grid PNG + plan GIF under <workdir>/samples (0: never)
    c.train.init_from = ""  # a checkpoint of the same architecture to fine-tune from (its EMA params); "" = scratch
    # init_from a checkpoint whose architecture differs in a few parameters (model.hint on a planner
    # trained without it): take every parameter whose path and shape it holds, the rest fresh
    c.train.init_partial = False

    c.data = ml_collections.ConfigDict()
    c.data.path = ""
    c.data.stride = 5
    # beyond the paper, off: clips also start in a segment's last K * stride frames, their futures
    # ending on its final frame repeated (clover_jax.data.loaders.planner_clip_anchors)
    c.data.tail_clips = False
    return c


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    """The named preset as a ConfigDict (see the module docstring). Unknown names raise ValueError."""
    if preset not in PRESETS:
        raise ValueError(f"unknown planner preset {preset!r}; choose one of {PRESETS}")
    c = _base()
    c.preset = preset
    if preset == "tiny":
        c.model.update(dict(image_size=16, num_frames=2, channels=(8, 16), attn_levels=(1,), heads=2, groups=4,
                            patch=1, text_dim=16, text_latents=2, feature_level=0, flow_hidden=16,
                            flow_context=8, flow_corr_levels=2, flow_corr_radius=1, flow_iters=2))
        c.diffusion.num_timesteps = 20
        c.sample.num_steps = 4
        c.optim.update(dict(lr=2e-3, warmup_steps=5))
        c.ema.decay = 0.9
        c.train.update(dict(num_steps=20, batch_size=4, log_every=5, eval_every=10, eval_batches=1, ckpt_every=10,
                            sample_every=0))
        c.data.stride = 2
    elif preset == "paper":
        c.model.update(dict(image_size=128, channels=(64, 128, 192, 256, 320), num_res_blocks=2, attn_levels=(3, 4),
                            heads=8, groups=32, patch=1, text_dim=256, text_latents=32, text_depth=2,
                            feature_level=3, flow_hidden=96, flow_context=64, flow_corr_levels=4,
                            flow_iters=12))
        c.sample.num_steps = 20
        c.ema.decay = 0.999
        c.optim.update(dict(lr=1e-4, warmup_steps=1000, grad_clip=0.1, decay_at=1.0, decay_factor=1.0))
        c.ema.every = 10
        c.flow.pairs_per_clip = 0
        c.train.update(dict(num_steps=300_000, batch_size=32, log_every=200, eval_every=5000, ckpt_every=5000,
                            sample_every=10_000))
    return c
