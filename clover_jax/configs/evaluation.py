"""Configs for closed-loop evaluation (experiments/evaluate.py, experiments/sweep_thresholds.py).

`get_config(preset)` returns an `ml_collections.ConfigDict`; presets:
  tiny   tests: 2 chains, batch 2, budget 8, K = 2, 16 px checkpoints are the caller's
  cpu    the CPU default: 32 chains on scene D, batch 16 (finishes in well under an hour per
         oracle-planner method on 2 cores)
  paper  accelerators: CALVIN's 1000 chains, batch 250

Sections:
  top level  scene, chains, chain_seed, chain_file, budget (steps per subtask, CALVIN 360), batch, methods
             (comma-separated names from clover_jax.control.methods.METHODS), checkpoints, the
             env's action frame
  control    K, stride (oracle planner), D_S, D_R, the reach test's switches, the release's
             sub-goal timeout, open-loop intervals, which planner the ablations (open_loop,
             no_replan, timeout) use, gripper threshold override, planner cost cap, the
             expert-assist diagnostic
  planner    diffusion sampler settings (DDIM steps, guidance, micro-batch, init strength) and
             the instruction set it reads
  sweep      the D_S x D_R grid of sweep_thresholds (D_R = inf means "no replanning")
Override any key from the command line: `--config.control.d_s=0.03`.
"""
from __future__ import annotations

import ml_collections

from clover_jax.configs import defaults

PRESETS = ("tiny", "cpu", "paper")

# control settings whose default changed after reports were written: a report that lacks the key
# ran at the value here (the behaviour before the key existed), not at today's default
CONTROL_BEFORE_KEY_EXISTED = {"oracle_memory": False}


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    if preset not in PRESETS:
        raise ValueError(f"unknown evaluation preset {preset!r}; choose one of {PRESETS}")
    c = ml_collections.ConfigDict()
    c.preset = preset
    c.scene = "D"
    c.chains = 32
    c.chain_seed = 0  # the chain set generate_chains(chains, chain_seed), and the rollouts' rng seed
    # a chain file (clover_jax.envs.chains.save_chains; `python -m clover_jax.envs.chains --out F`)
    # to evaluate its first `chains` chains instead of the seed's generated set; "" = generate
    c.chain_file = ""
    c.budget = 360
    c.batch = 16
    # the paper's headline comparison: CLOVER, CLOVER with perfect (oracle) sub-goals, open loop and
    # BC; the ablations no_replan / timeout by name (--config.methods=...)
    c.methods = "clover,clover_oracle,open_loop,bc"
    c.idm_ckpt = defaults.IDM_CHECKPOINT
    c.bc_ckpt = defaults.BC_CHECKPOINT
    c.planner_ckpt = defaults.PLANNER_CHECKPOINT
    # the dataset whose train split the retrieval planner plans from (control.ablation_planner = "retrieval",
    # a diagnostic baseline beyond the paper: clover_jax.control.retrieval_planner), and that a diffusion planner
    # refines (planner.init_strength < 1); several datasets, comma-separated, give one table of all their clips
    c.retrieval_data = "data/clover_rlds/1.0.0"
    # beyond the paper, off: that table also holds the clips starting in a demonstration's last K * stride
    # frames (their futures end on its final frame; clover_jax.data.loaders.planner_clip_anchors)
    c.retrieval_tail_clips = False
    # beyond the paper, off (needs retrieval_tail_clips): plans made in a subtask's first N steps look up only
    # the clips that fit their demonstration (RetrievalPlanner.fitting_first_steps)
    c.retrieval_fitting_first_steps = 0
    # beyond the paper, off: the lookup also weighs how far the task's block is from where it is in each clip's
    # first frame (RetrievalPlanner.object_weight; squared image fractions in feature-distance units)
    c.retrieval_object_weight = 0.0
    # beyond the paper, "off" (needs retrieval_object_weight): "full" moves the nearest clip's change by the pixel
    # offset between its block and this episode's, "ramp" moves frame k by k / K of it, "hand" weighs the block as
    # seen from the hand and moves the change by the hands' offset (RetrievalPlanner.block_shift)
    c.retrieval_block_shift = "off"
    # beyond the paper, off: the lookup takes a clip whose hand holds an object exactly when this episode's does
    # (from proprioception, robot_obs; RetrievalPlanner.match_holding)
    c.retrieval_match_holding = False
    # the env's action frame (clover_jax.envs.env.EnvConfig.action_frame). "": the action space
    # the policy's demonstrations were recorded in (from its checkpoint); "target" or "tool"
    # overrides the frame (a diagnostic: the policy then acts in a frame it did not learn). The
    # oracle planner's expert always acts in the demonstrations' action space.
    c.action_frame = ""
    c.failures = True  # classify failed subtasks (clover_jax.evaluation.failures)
    c.videos = 1  # GIFs of this many chains per feedback method (observation | current sub-goal)

    c.control = ml_collections.ConfigDict()
    c.control.num_subgoals = 8
    c.control.stride = 5
    c.control.d_s = 0.02
    c.control.d_r = 1.0
    # the reach test (beyond the paper, off by default): "goal" compares the current frame's goal-query
    # embedding with the sub-goal's (the paper: its cur-query embedding); d_s_relative: D_S is a fraction of
    # each sub-goal's own step D(g(O_k-1), g(O_k)) (clover_jax.control.closed_loop)
    c.control.reach_query = "cur"
    c.control.d_s_relative = False
    # advance_on_pass: a sub-goal also counts as reached once the current frame is nearer the next one
    c.control.advance_on_pass = False
    c.control.min_dwell = 1  # D_S may advance a sub-goal only after this many steps on it (1: off)
    # no reach test (D_S, pass test) within this many steps of a change of the controller's gripper
    # command (0: off): the fingers need steps to close, which the embedding barely sees
    c.control.gripper_settle = 0
    c.control.timeout = 10  # the "timeout" method: the official release's sub-goal timeout (steps)
    # beyond the paper, off: a sub-goal still unreached at the timeout is unreachable, so the controller
    # plans again from the current frame (the release skips to the next sub-goal instead)
    c.control.timeout_replans = False
    # beyond the paper, off: give a sub-goal up (as at the timeout) once its D has set no new minimum,
    # lower by more than stall_eps, for stall_window steps in a row (after the minimum dwell; 0: off)
    c.control.stall_window = 0
    c.control.stall_eps = 0.002
    # beyond the paper, 0 = off (all K): plan again once this many sub-goals of the plan in force are
    # passed, a receding horizon (clover_jax.control.closed_loop.check_plan_horizon); K / H times the plans
    c.control.plan_horizon = 0
    c.control.open_loop_dt = (5,)  # open loop: sub-goal index advances every dt steps (one row per dt)
    # the oracle planner's program memory (beyond the paper; clover_jax.control.oracle_planner): each
    # plan continues one shadow expert per episode, stepped on the visited states, instead of starting
    # the expert's program afresh at every plan (False: the memoryless oracle of the earlier reports)
    c.control.oracle_memory = True
    # beyond the paper: the oracle's expert re-plans as soon as a grasp closes on nothing (clover_jax.envs.experts,
    # regrasp_on_miss), so its sub-goals show the approach again; False: it re-plans only after the empty lift
    c.control.oracle_regrasp = False
    # beyond the paper (needs oracle_memory): a new plan at the next step whenever a shadow expert starts its
    # program over (clover_jax.control.oracle_planner, replan_on_retry); False: the plan in force runs out first
    c.control.oracle_replan_on_retry = False
    c.control.ablation_planner = "oracle"  # planner of open_loop / no_replan / timeout: oracle | diffusion | retrieval
    c.control.gripper_close_threshold = -1.0  # < 0: the checkpoint's
    c.control.gripper_open_threshold = -1.0  # >= 0: gripper hysteresis, a closed gripper opens below this P(close)
    # > 0 (metres; needs the hysteresis or gripper_release_ckpt): it holds only while the fingers' opening
    # is above this width, i.e. while they stand on an object; closed fingers that met nothing open at
    # the close threshold
    c.control.gripper_hold_width = -1.0
    # beyond the paper, "" = off: an IDM checkpoint whose gripper head reads the gripper opening
    # (model.gripper_opening_input), refit on idm_ckpt's frozen backbone: while the gripper is closed
    # it decides the release, idm_ckpt's own head decides when to close (FeedbackController)
    c.control.gripper_release_ckpt = ""
    # plan at most this many episodes per step (0: all that need it, batch-independent). On the CPU one
    # oracle plan for 16 episodes costs ~25 control steps (benchmarks/closed_loop_speed.py), so the
    # default caps it; an episode then may wait a step or two for a plan (holding still meanwhile)
    c.control.max_plans_per_step = 4
    # a diagnostic beyond the paper (clover_jax.control.expert_assist): "gripper" takes every feedback /
    # bc row's gripper command from the scripted expert, "arm" its 6-D arm action, "position" the
    # arm's x, y, z, "rotation" its roll, pitch, yaw, "yaw" or "roll_pitch" those alone ("": off)
    c.control.expert_assist = ""
    # a diagnostic beyond the paper (clover_jax.control.arm_gain): 6 per-channel gains on every feedback
    # / bc row's arm action (x, y, z, roll, pitch, yaw), e.g. (1, 1, 1, 1, 1, 0) drops the yaw; () = off
    c.control.arm_gain = ()

    c.planner = ml_collections.ConfigDict()
    c.planner.ddim_steps = 5
    c.planner.guidance = 4.0
    # episodes per sampler micro-batch (0: the planned rows in one call). On a 2-core CPU chunks of 4
    # were 0.70-0.85x the whole batch's cost per episode at 5 DDIM steps in two runs and level at 20
    # (benchmarks/planner_speed.py --chunks): not a reliable gain, so off
    c.planner.chunk = 0
    # beyond the paper (clover_jax.control.diffusion_planner): < 1 starts the DDIM sampler at this
    # fraction of the schedule from the retrieval planner's change noised to it (SDEdit); needs
    # retrieval_data. 1: from pure noise, the paper's sampler
    c.planner.init_strength = 1.0
    # beyond the paper: plan pixels whose change against the current frame is at most this in every
    # channel (normalised [-1, 1] units) are reset to the current frame (the planner's low-amplitude
    # haze over the static scene; clover_jax.models.planner.keep_large_changes). 0: off
    c.planner.change_threshold = 0.0
    # the instruction each task's plans are conditioned on: "validation" (the held-out sentence, as
    # CALVIN evaluates) or "train" (the first training paraphrase; a diagnostic of the text's share)
    c.planner.sentences = "validation"

    c.sweep = ml_collections.ConfigDict()
    c.sweep.method = "clover_oracle"
    c.sweep.d_s = (0.005, 0.01, 0.02, 0.03, 0.05)
    c.sweep.d_r = (1.0, float("inf"))

    if preset == "tiny":
        c.chains = 2
        c.batch = 2
        c.videos = 0
        c.budget = 8
        c.control.num_subgoals = 2
        c.control.stride = 2
        c.control.timeout = 3
        c.control.open_loop_dt = (2,)
        c.planner.ddim_steps = 2
        c.control.max_plans_per_step = 0
        c.sweep.d_s = (0.0, 5.0)
        c.sweep.d_r = (float("inf"),)
    elif preset == "paper":
        c.chains = 1000
        c.batch = 250
        c.control.max_plans_per_step = 0
        c.planner.ddim_steps = 20
    return c
