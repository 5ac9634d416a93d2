"""Configs for the feedback-driven policy (inverse dynamics) and its behaviour-cloning baseline.

`get_config(preset)` returns an `ml_collections.ConfigDict`; presets:
  tiny   unit tests: 16 px, 1 layer, dim 32, a few seconds per test
  cpu    the CPU default: 64 px, patch 16 (4x4 tokens), RGB ViT dim 128 x 4 layers x 4 heads,
         depth ViT dim 64 x 2 layers (1.6M params); 6k steps (the default) at batch 64 take
         20-36 min on a 2-core machine (see benchmarks/policy_train_speed.py: patch 8 at
         the same widths cost ~4x the CPU time per step)
  paper  accelerators: 128 px, ViT-S-like (dim 384, 6 layers, 6 heads), batch 128

Sections:
  model   architecture (everything here must match to resume or load a checkpoint)
  loss    action loss ("huber" | "mse"), Huber delta, gripper BCE weight, and the optional
          distance-calibration loss (distance_weight, distance_per_step; off by default), and
          the optional gripper-state probe loss (gripper_probe_weight with model.gripper_probe)
          and tool-pose probe loss (pose_probe_weight with model.pose_probe)
  optim   AdamW with linear warm-up, step decay x decay_factor at decay_at * num_steps, clipping
  ema     EMA of params: decay, update every `every` steps, warm-up
  train   steps, batch size, steps per jit call (lax.scan), logging/eval/checkpoint intervals
  augment training-time augmentation of (current, goal) pairs: random shift, colour jitter
  data    data source ("synthetic" when `path` is empty), goal interval k_max
  control test-time gripper threshold
"""
from __future__ import annotations

import ml_collections

PRESETS = ("tiny", "cpu", "paper")


def _base() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.preset = "cpu"

    c.model = ml_collections.ConfigDict()
    c.model.kind = "idm"  # "idm" (feedback-driven, current + goal) or "bc" (current + instruction)
    c.model.image_size = 64
    c.model.patch_size = 16  # 4x4 token grid at 64 px; patch 8 (8x8) measured ~4x slower per step
    c.model.rgb_dim = 128
    c.model.rgb_layers = 4
    c.model.rgb_heads = 4
    c.model.depth_dim = 64
    c.model.depth_layers = 2
    c.model.depth_heads = 2
    c.model.mlp_ratio = 4.0
    c.model.se_reduction = 4
    c.model.agg_heads = 4
    c.model.agg_mlp_ratio = 4.0
    c.model.embed_dim = 128
    c.model.head_hidden = (256, 128)
    c.model.rgb_stem = ()  # conv-stem channels before the RGB patchify, e.g. (32, 64); () = plain ViT
    c.model.depth_stem = ()
    c.model.lang_dim = 384
    # IDM only, beyond the paper: linear probes of e_cur / e_goal onto the recorded gripper
    # opening, trained with loss.gripper_probe_weight (training-only target; see make_policy_loss)
    c.model.gripper_probe = False
    # IDM only, beyond the paper: the heads also read e_cur - e_prev, e_prev the "cur" embedding of
    # the frame this many steps earlier (clamped to the subtask's first frame); 0 = off
    c.model.motion_offset = 0
    # IDM only, beyond the paper: one linear read-out of e_cur and e_goal onto the frame's tool pose
    # (position and yaw, clover_jax.data.loaders.tool_pose_target), trained with
    # loss.pose_probe_weight (training-only target)
    c.model.pose_probe = False
    # IDM only, beyond the paper: the gripper head also reads e_cur beside the error (the action
    # head still reads the error alone); and one linear read-out of e_cur and e_goal onto "the
    # hand holds an object" (loaders.holding_target), trained with loss.hold_probe_weight
    c.model.gripper_state_input = False
    c.model.hold_probe = False
    # beyond the paper's image-only IDM, off: the gripper head also reads the current gripper opening
    # (robot_obs width / 0.08 m; the closed loop passes the env's, training the recorded one)
    c.model.gripper_opening_input = False

    c.loss = ml_collections.ConfigDict()
    c.loss.action_loss = "huber"
    c.loss.huber_delta = 1.0
    c.loss.gripper_weight = 0.1
    # Beyond the paper: calibrate the embedding distance to steps-to-goal (0 = off; see
    # clover_jax.models.policy.make_policy_loss). distance_per_step matches the controller's D_S.
    c.loss.distance_weight = 0.0
    c.loss.distance_per_step = 0.02
    # Beyond the paper: pull D(e_cur(O), e_goal(O)), the reach test's value at the sub-goal itself,
    # onto 0 (0 = off; in units of distance_per_step; see make_policy_loss)
    c.loss.self_distance_weight = 0.0
    c.loss.gripper_probe_weight = 0.0  # > 0 needs model.gripper_probe (0 = off, the paper's recipe)
    c.loss.pose_probe_weight = 0.0  # > 0 needs model.pose_probe (0 = off, the paper's recipe)
    c.loss.hold_probe_weight = 0.0  # > 0 needs model.hold_probe (0 = off, the paper's recipe)

    c.optim = ml_collections.ConfigDict()
    c.optim.lr = 3e-4
    c.optim.weight_decay = 0.01
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999
    c.optim.warmup_steps = 500
    c.optim.decay_at = 0.7
    c.optim.decay_factor = 0.1
    c.optim.grad_clip = 1.0

    c.ema = ml_collections.ConfigDict()
    c.ema.decay = 0.999
    c.ema.every = 1
    c.ema.warmup = True

    c.train = ml_collections.ConfigDict()
    c.train.seed = 0
    c.train.num_steps = 6_000  # what every committed CPU IDM trained for
    c.train.batch_size = 64
    c.train.steps_per_call = 10
    c.train.log_every = 100
    c.train.eval_every = 1000
    c.train.eval_batches = 4
    c.train.ckpt_every = 1000
    c.train.max_to_keep = 3
    c.train.init_from = ""  # a run/checkpoint of the same architecture to fine-tune from (its EMA params)
    # init_from a checkpoint whose architecture differs in a few parameters: take every parameter
    # whose path and shape it holds, leave the rest freshly initialised (listed on stderr)
    c.train.init_partial = False
    # comma-separated parameter path prefixes ("params/heads/gripper"): only those are trained, the
    # rest stay as initialised / warm-started ("" = train everything)
    c.train.trainable = ""

    c.augment = ml_collections.ConfigDict()
    c.augment.shift = 4  # pixels, same random shift for current and goal frame (0: off)
    c.augment.color_jitter = 0.1  # contrast / brightness range, same for both frames (0: off)

    c.data = ml_collections.ConfigDict()
    c.data.path = ""  # empty: synthetic moving squares
    c.data.k_max = 5
    # share of "hold" pairs (goal = current frame, arm label 0; beyond the paper's recipe, meant for
    # tool-frame data, where a zero action stops the arm); 0 = off
    c.data.hold_fraction = 0.0
    # arm labels from the goal frame's tool pose instead of the expert's action (tool-frame data
    # only; beyond the paper's recipe; clover_jax.data.loaders.PolicyPairLoader)
    c.data.goal_relabel = False
    # further training datasets appended to data.path's train split, comma-separated (e.g. the
    # expert-relabelled on-policy data of data_pipelines.dagger; beyond the paper; "" = none)
    c.data.extra_train_paths = ""
    # times each held-goal pair (a dataset with pair_goal "last_frame", data_pipelines.held_goal_dagger)
    # is drawn per epoch relative to a demonstration pair
    c.data.held_goal_repeat = 1
    # > 0: held-goal arm labels g * (goal tool pose - current tool pose) / action scale instead of the
    # recorded ones (which count from the env's commanded target, unseen in the frames); 0 = recorded
    c.data.held_goal_gain = 0.0
    # beyond the paper, off: pairs of segments whose task name starts with one of these prefixes
    # (comma-separated, e.g. "rotate_") are drawn task_repeat times per epoch (training split only)
    c.data.repeat_tasks = ""
    c.data.task_repeat = 1
    # the gripper's training label: "step", the command recorded at the current frame (the paper's
    # recipe), or "goal", the command in force at the goal frame (beyond the paper, off)
    c.data.gripper_label = "step"
    # beyond the paper, off: share of the pairs whose goal shows the fingers apart (on a block or
    # open) that get a current opening saying "closed on nothing" and the gripper label "open" (a
    # retry; for model.gripper_opening_input; training split only)
    c.data.empty_grasp_fraction = 0.0
    # beyond the paper, off: share of the training pairs whose goal image is the retrieval lookup's
    # plan frame `lookup_plan_frame` from the current frame (clover_jax.control.retrieval_planner.
    # LookupGoals, the goals the lookup-refining planner shows in closed loop) instead of the
    # demonstration's own future; `lookup` holds the lookup's options (its LOOKUP_DEFAULTS keys)
    c.data.lookup_goal_fraction = 0.0
    c.data.lookup_plan_frame = 1
    c.data.lookup = ml_collections.ConfigDict(
        {"tail_clips": False, "fitting_first_steps": 0, "object_weight": 0.0, "block_shift": "off",
         "match_holding": False})
    c.data.num_distractors = 2

    c.control = ml_collections.ConfigDict()
    c.control.gripper_close_threshold = 0.4  # close when 1 - sigmoid(logit_open) > threshold
    return c


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    """The named preset as a ConfigDict (see the module docstring). Unknown names raise ValueError."""
    if preset not in PRESETS:
        raise ValueError(f"unknown policy preset {preset!r}; choose one of {PRESETS}")
    c = _base()
    c.preset = preset
    if preset == "tiny":
        c.model.update(dict(image_size=16, patch_size=4, rgb_dim=32, rgb_layers=1, rgb_heads=2,
                            depth_dim=16, depth_layers=1, depth_heads=2, mlp_ratio=2.0, agg_heads=2,
                            agg_mlp_ratio=2.0, embed_dim=32, head_hidden=(32, 32)))
        c.optim.update(dict(lr=3e-3, warmup_steps=5))
        c.ema.decay = 0.9
        c.train.update(dict(num_steps=40, batch_size=16, steps_per_call=4, log_every=4, eval_every=20,
                            eval_batches=1, ckpt_every=20))
        c.data.num_distractors = 1
        c.augment.shift = 1
    elif preset == "paper":
        c.augment.shift = 8
        c.model.update(dict(image_size=128, patch_size=8, rgb_dim=384, rgb_layers=12, rgb_heads=6,
                            depth_dim=384, depth_layers=6, depth_heads=6, agg_heads=12, embed_dim=384,
                            head_hidden=(1024, 512)))
        c.optim.update(dict(lr=1e-4, warmup_steps=1000))
        c.train.update(dict(num_steps=200_000, batch_size=128, steps_per_call=1, log_every=200,
                            eval_every=5000, ckpt_every=5000))
    return c
