"""CLOVER's closed-loop controller (paper Algorithm 1, SPEC section 3) as masked batch operations.

Every control step, for a batch of B episodes at once:
  1. Episodes whose replan flag is set, or that passed their last sub-goal (index == K; with
     plan_horizon H < K, beyond the paper and off by default, sub-goal H - 1: a receding horizon
     that executes only the first H sub-goals of every plan), get a new plan of K sub-goal frames
     from the planner (one planner call for the batch, under `lax.cond` on "any episode needs
     one", new plans taken where the mask is set). Each sub-goal is embedded
     with the policy's "goal" query; if max_k D(g(O_k), g(O_k+1)) > D_R the plan is unreachable and
     a replan is requested for the next step (this step still acts on it, as the release does).
  2. If D(g_cur(O_now), g_goal(O_sub)) < D_S the sub-goal index advances (optionally also after
     `subgoal_timeout` steps on one sub-goal, the release's rule the paper does not mention; with
     timeout_replans, beyond the paper and off by default, a sub-goal still unreached at the
     timeout is treated as unreachable instead: no advance, a new plan from the current frame at
     the next step, as D_R does for an inconsistent plan).
     stall_window w (beyond the paper, 0: off) gives a sub-goal up early when its distance stops
     falling: once D(now, sub-goal) has not set a new minimum on the sub-goal (lower by more than
     stall_eps, in the reach test's units) for w steps in a row, and the minimum dwell is spent,
     the sub-goal is treated as timed out (skipped, or replanned with timeout_replans). It is a
     feedback reading of "waiting will not help": an arm that rests short of its sub-goal leaves
     it as soon as it stalls, while one still closing in keeps the sub-goal up to the timeout.
     Two switches beyond the paper change this reach test (both off by default, per episode):
     reach_query "goal" compares the current frame's *goal*-query embedding with the sub-goal's
     (0 when the frame equals the sub-goal; the paper's pair of queries has a floor above 0), and
     d_s_relative makes D_S a fraction of the sub-goal's own step, D(g(O_k-1), g(O_k)) with the
     goal query (O_-1: the frame the plan was made from), so a sub-goal that changes little
     needs a proportionally closer match. advance_on_pass also counts sub-goal k < K - 1 as
     reached once the current frame is nearer sub-goal k + 1 than sub-goal k (D(now, O_k+1) <
     D(now, O_k), the same query as the D_S test): a policy that trails its sub-goals with an offset
     it never closes still advances as it makes progress along the plan. The last sub-goal has no
     next one: it counts as passed within half the plan's last step, D(now, O_K-1) < D(O_K-2,
     O_K-1) / 2 (where the comparison with a next sub-goal one equal step further would flip).
     min_dwell m (1: off) lets D_S (and the pass test) advance only once m steps were spent on the
     sub-goal. gripper_settle n (0: off) holds the reach test for n steps after every change of the
     controller's own gripper command: the fingers take steps to close or open, a change the
     embedding barely sees, and a sub-goal past a grasp would otherwise be handed over before the
     grasp has closed (the sub-goal timeout still applies). reach_query "tool" (a diagnostic,
     oracle planner only) replaces the embedding distance by the oracle's, in metres: |tool
     position now - the expert's at the sub-goal| + |gripper opening now - the expert's| (the
     plan's "tool_state"), D_S then in metres.
     It tells what a reach test that sees the robot's true state would give this policy.
     A planner with memory that sets `requests_plans` (the oracle's replan_on_retry, a diagnostic
     beyond the paper) may also ask for a new plan at the next step (`plan_requested`).
  3. The policy predicts the action for (O_now, O_sub), O_sub = sub-goal min(index, K - 1), from
     the embeddings already computed (the current frame's "cur" query, the plan's "goal" query).
     The gripper closes when P(close) > gripper_close_threshold; two switches beyond the paper
     (off by default) add memory: gripper_open_threshold (hysteresis: a closed gripper opens only
     below that lower P(close)) and gripper_hold_width (the hysteresis holds only while the closed
     fingers stand on an object, opening above that width in metres).
D is the policy's state distance (`policy.distance`): the cosine distance 1 - cos, or for an IDM
ensemble (clover_jax.models.ensemble, beyond the paper) its members' mean. D_S and D_R are
per-episode arrays in the loop state, so a threshold sweep is one batch of (episode, threshold) pairs.

The controller follows the batched protocol of `clover_jax.envs.rollout` (`batched = True`):
  init(params, task_ids int32 [B], states State [B], rng) -> LoopState
  act(params, loop_state, states, active bool [B] = all) -> (actions float32 [B, 7], loop_state)
with params = {"policy": IDM parameters, "planner": the planner's} (`controller.params`: the ones
it was built with).
Inactive episodes (finished, or padding) never trigger a planner call; their outputs are
computed but meant to be discarded by the caller.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.data.loaders import gripper_opening, normalize_policy_frames, policy_depth_norm
from clover_jax.envs import layout, scene
from clover_jax.models.policy import Policy


@struct.dataclass
class LoopState:
    """Per-episode controller memory, every field with leading axis [B].

    plan_rgb uint8 [B,K,H,W,3], plan_depth float32 [B,K,H,W]: the current sub-goals (metres);
    plan_emb float32 [B,K,E]: their goal-query embeddings; index int32: current sub-goal (K = passed
    the last); steps_on_subgoal int32; replan bool: plan again at the next step; d_s, d_r float32:
    thresholds; timeout int32: advance (or, with timeout_replans, plan again) after this many steps
    on one sub-goal (0: never);
    reach_mode int32 (REACH_QUERIES index: 0 "cur", 1 "goal", 2 "tool"), d_s_relative bool,
    advance_on_pass bool, min_dwell int32, gripper_settle int32, timeout_replans bool, stall_window
    int32, stall_eps float32: the reach-test switches (module docstring); best_distance float32: the
    lowest D on the current sub-goal so far (its stall test's minimum); since_best int32: steps since
    that minimum was last lowered by more than stall_eps; grip_cmd float32: the controller's own last gripper command (+1 open / -1 close; at
    init the env's robot_obs record of the last executed one, else +1); since_grip_change int32:
    steps since that command last changed (GRIP_NEVER_CHANGED at init); plan_tool
    float32 [B,K,4]: the sub-goals' tool states (`tool_state`; zeros unless the planner gives them);
    step_dist float32 [B,K]: D(g(O_k-1), g(O_k)) of the current plan (goal query);
    distance float32: the reach test's D(now, sub-goal) at the last step; plan_consistency float32: max
    consecutive sub-goal distance of the current plan; counters int32: num_plans, num_unreachable
    (plans rejected by D_R), num_transitions, num_stalled (sub-goals given up by the stall test); subgoal_steps int32 [B, SUBGOAL_HIST_BINS]: how many
    sub-goals were left after 1, 2, ... steps on them (last bin: that many or more; the paper's
    Fig. 5b histogram); rng [B, 2]: each episode's planner key (an episode's plans do not depend on
    its batch-mates); motion_hist float32 [B, max(d, 1), E]: the "cur" embeddings of the last d
    frames, oldest first, for an IDM with motion_offset d > 0 (filled with the first frame's at the
    subtask's first step, motion_fresh bool [B], as the training pairs clamp to the segment's first
    frame); planner_memory: the planner's per-episode memory (None for a planner without one;
    clover_jax.control.oracle_planner's program memory).
    """

    task_id: jax.Array
    plan_rgb: jax.Array
    plan_depth: jax.Array
    plan_emb: jax.Array
    plan_tool: jax.Array
    index: jax.Array
    steps_on_subgoal: jax.Array
    replan: jax.Array
    d_s: jax.Array
    d_r: jax.Array
    timeout: jax.Array
    reach_mode: jax.Array
    d_s_relative: jax.Array
    advance_on_pass: jax.Array
    timeout_replans: jax.Array
    min_dwell: jax.Array
    gripper_settle: jax.Array
    stall_window: jax.Array
    stall_eps: jax.Array
    best_distance: jax.Array
    since_best: jax.Array
    grip_cmd: jax.Array
    since_grip_change: jax.Array
    step_dist: jax.Array
    distance: jax.Array
    plan_consistency: jax.Array
    num_plans: jax.Array
    num_unreachable: jax.Array
    num_transitions: jax.Array
    num_stalled: jax.Array
    subgoal_steps: jax.Array
    rng: jax.Array
    motion_hist: jax.Array
    motion_fresh: jax.Array
    planner_memory: Any = None


SUBGOAL_HIST_BINS = 41  # bin i: left after i steps (bin 0 unused), bin 40: after >= 40
GRIP_NEVER_CHANGED = 1 << 20  # since_grip_change at init: no change seen, nothing to settle
STALL_EPS = 0.002  # the stall test's default: how much lower than the minimum so far D must be to count


def _where(mask, new, old):
    """Per-episode select of two pytrees with leading axis [B]."""
    def sel(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)), a, b)

    return jax.tree.map(sel, new, old)


class FeedbackController:
    """Algorithm 1 over a batch; see the module docstring.

    policy/params: a trained IDM (clover_jax.models.policy, kind "idm"); depth_norm: the depth
    statistics it was trained with (its checkpoint's dataset_stats); planner: `.plan(params, task_ids,
    states, rng)` (clover_jax.control.oracle_planner); num_subgoals: the planner's K.
    gripper_open_threshold: gripper hysteresis (None: off): a gripper whose last command was
    "close" (the env's robot_obs, the controller's own last action) opens only when the policy's
    P(close) falls below this value, instead of below gripper_close_threshold.
    gripper_hold_width: gates that hysteresis on a held object (None: off; beyond the paper): it
    applies only while the gripper's opening (robot_obs, metres) is above this width, i.e. while
    closed fingers stand on an object. Closed fingers that met nothing (opening near 0) open at
    gripper_close_threshold again, so a premature close on the approach can be undone.
    release_policy / release_params (beyond the paper, None: off): a second IDM whose gripper head
    reads the gripper opening (model.gripper_opening_input) on the same frozen backbone (its
    encoder weights must equal `params`'): while the last command is "close" (and, with
    gripper_hold_width, the fingers stand further apart than that) it decides when the gripper
    opens; the main IDM's head decides the rest.
    reach_query ("cur": the paper's pair, "goal": the goal query on both sides, "tool": the oracle's
    tool-state distance, for a planner whose `gives_tool_state` is true) and d_s_relative: the default reach
    test of `init` (module docstring).
    plan_horizon H (beyond the paper; 0 = K, off): a new plan once the first H sub-goals of the
    plan in force are passed (`check_plan_horizon`), so a planner whose near sub-goals are better
    than its far ones is only followed as far as it is good; it costs K / H times the plans.
    """

    batched = True

    def __init__(self, policy: Policy, params: Any, depth_norm: dict, planner: Any, num_subgoals: int, *,
                 d_s: float = 0.02, d_r: float = 1.0, subgoal_timeout: int = 0,
                 gripper_close_threshold: float = 0.4, max_plans_per_step: int = 0,
                 gripper_open_threshold: float | None = None, reach_query: str = "cur",
                 d_s_relative: bool = False, advance_on_pass: bool = False, min_dwell: int = 1,
                 gripper_settle: int = 0, gripper_hold_width: float | None = None, timeout_replans: bool = False,
                 stall_window: int = 0, stall_eps: float = STALL_EPS, release_policy: Any = None,
                 release_params: Any = None, plan_horizon: int = 0):
        if policy.kind != "idm":
            raise ValueError(f"the closed-loop controller needs the feedback (IDM) policy, got kind {policy.kind!r}")
        if num_subgoals < 1:
            raise ValueError(f"num_subgoals must be >= 1, got {num_subgoals}")
        if subgoal_timeout < 0:
            raise ValueError(f"subgoal_timeout must be >= 0 (0 disables it), got {subgoal_timeout}")
        if max_plans_per_step < 0:
            raise ValueError(f"max_plans_per_step must be >= 0 (0: plan the whole batch), got {max_plans_per_step}")
        for name, v in (("d_s", d_s), ("d_r", d_r)):
            if not (v == v) or v < 0:
                raise ValueError(f"{name} must be a non-negative number, got {v}")
        self.policy, self.planner = policy, planner
        self.params = {"policy": params, "planner": getattr(planner, "params", None)}
        self.norm = policy_depth_norm(depth_norm)
        self.K = int(num_subgoals)
        self.horizon = check_plan_horizon(plan_horizon, self.K)
        self.d_s, self.d_r = float(d_s), float(d_r)
        self.subgoal_timeout = int(subgoal_timeout)
        self.gripper_close_threshold = float(gripper_close_threshold)
        if gripper_open_threshold is not None and not (0.0 <= gripper_open_threshold <= gripper_close_threshold):
            raise ValueError(f"gripper_open_threshold must be in [0, gripper_close_threshold = "
                             f"{gripper_close_threshold}] (None: no hysteresis), got {gripper_open_threshold}")
        self.gripper_open_threshold = None if gripper_open_threshold is None else float(gripper_open_threshold)
        self.gripper_hold_width = check_gripper_hold_width(gripper_hold_width, self.gripper_open_threshold,
                                                           release=release_policy is not None)
        self.max_plans_per_step = int(max_plans_per_step)
        self.gives_tool_state = bool(getattr(planner, "gives_tool_state", False))
        self.reach_mode = reach_query_code(reach_query, self.gives_tool_state)
        self.d_s_relative = check_reach_combination(reach_query, "d_s_relative", d_s_relative)
        self.advance_on_pass = check_reach_combination(reach_query, "advance_on_pass", advance_on_pass)
        self.min_dwell = check_min_dwell(min_dwell)
        self.timeout_replans = bool(timeout_replans)
        self.stall_window, self.stall_eps = check_stall(stall_window, stall_eps)
        self.gripper_settle = check_gripper_settle(gripper_settle)
        self._planner_memory = bool(getattr(planner, "has_memory", False))
        self.release_policy = check_release_policy(release_policy, release_params, params, self.gripper_open_threshold)
        if self.release_policy is not None:
            self.params["release"] = release_params

    def _check_reach_mode(self, reach_mode):
        """A concrete reach_mode array must name known codes, and "tool" only with tool positions."""
        try:
            codes = set(int(c) for c in np.unique(np.asarray(reach_mode)))
        except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):  # traced: checked where it was built (methods.row_settings)
            return reach_mode
        if not codes <= set(range(len(REACH_QUERIES))):
            raise ValueError(f"reach_mode codes must be in 0..{len(REACH_QUERIES) - 1}, got {sorted(codes)}")
        for c in codes:
            reach_query_code(REACH_QUERIES[c], self.gives_tool_state)
        return reach_mode

    # ------------------------------------------------------------------ pieces
    def embed(self, policy_params, rgb: jax.Array, depth: jax.Array, which: str) -> jax.Array:
        """rgb uint8 [N,H,W,3], depth metres [N,H,W] -> embeddings [N,E] with query `which`."""
        r, d = normalize_policy_frames(rgb, depth, self.norm)
        return self.policy.embed(policy_params, r, d, which)

    def _check_obs(self, states) -> tuple[jax.Array, jax.Array]:
        obs = states.obs
        if "rgb" not in obs or "depth" not in obs:
            raise ValueError("the controller needs RGB-D observations: build the env with EnvConfig(image_size=...)")
        s = self.policy.image_size
        if obs["rgb"].ndim != 4 or obs["rgb"].shape[1:] != (s, s, 3):
            raise ValueError(f"observations must be batched rgb [B, {s}, {s}, 3] (the policy's image size), "
                             f"got {tuple(obs['rgb'].shape)}")
        return obs["rgb"], obs["depth"]

    # ------------------------------------------------------------------ protocol
    def init(self, params, task_ids: jax.Array, states, rng: jax.Array, d_s=None, d_r=None, timeout=None,
             reach_mode=None, d_s_relative=None, advance_on_pass=None, min_dwell=None,
             gripper_settle=None, timeout_replans=None, stall_window=None, stall_eps=None) -> LoopState:
        """Fresh loop state (no plan yet: the first `act` plans). d_s / d_r / timeout /
        reach_mode (int: `reach_query_code`) / d_s_relative (bool) / advance_on_pass (bool) /
        min_dwell / gripper_settle / timeout_replans (bool) / stall_window / stall_eps: scalars or [B] arrays (default: the controller's), so one batch can hold several
        settings. rng: one key (split into B episode keys) or per-episode keys [B, 2]. A concrete
        reach_mode "tool" with a planner that gives no tool positions is a ValueError."""
        rgb, _ = self._check_obs(states)
        b, s = rgb.shape[0], self.policy.image_size
        e = jax.eval_shape(lambda: self.embed(params["policy"], rgb[:1], states.obs["depth"][:1], "goal")).shape[-1]
        full = lambda v, default: jnp.broadcast_to(jnp.asarray(default if v is None else v, jnp.float32), (b,))
        zi = jnp.zeros((b,), jnp.int32)
        flag = lambda v, default: jnp.broadcast_to(jnp.asarray(default if v is None else v, bool), (b,))
        return LoopState(
            task_id=jnp.broadcast_to(jnp.asarray(task_ids, jnp.int32), (b,)),
            plan_rgb=jnp.zeros((b, self.K, s, s, 3), jnp.uint8),
            plan_depth=jnp.zeros((b, self.K, s, s), jnp.float32),
            plan_emb=jnp.zeros((b, self.K, e), jnp.float32),
            plan_tool=jnp.zeros((b, self.K, 4), jnp.float32),
            index=zi, steps_on_subgoal=zi, replan=jnp.ones((b,), bool),
            d_s=full(d_s, self.d_s), d_r=full(d_r, self.d_r),
            timeout=jnp.broadcast_to(jnp.asarray(self.subgoal_timeout if timeout is None else timeout, jnp.int32), (b,)),
            reach_mode=jnp.broadcast_to(jnp.asarray(self.reach_mode if reach_mode is None else
                                                    self._check_reach_mode(reach_mode), jnp.int32), (b,)),
            d_s_relative=flag(d_s_relative, self.d_s_relative),
            advance_on_pass=flag(advance_on_pass, self.advance_on_pass),
            timeout_replans=flag(timeout_replans, self.timeout_replans),
            min_dwell=jnp.broadcast_to(jnp.asarray(self.min_dwell if min_dwell is None else min_dwell, jnp.int32), (b,)),
            gripper_settle=jnp.broadcast_to(jnp.asarray(self.gripper_settle if gripper_settle is None
                                                        else gripper_settle, jnp.int32), (b,)),
            stall_window=jnp.broadcast_to(jnp.asarray(self.stall_window if stall_window is None
                                                      else stall_window, jnp.int32), (b,)),
            stall_eps=full(stall_eps, self.stall_eps),
            best_distance=jnp.full((b,), jnp.inf, jnp.float32), since_best=zi,
            grip_cmd=(states.obs["robot_obs"][:, layout.GRIPPER_ACTION].astype(jnp.float32)
                      if "robot_obs" in states.obs else jnp.ones((b,), jnp.float32)),
            since_grip_change=jnp.full((b,), GRIP_NEVER_CHANGED, jnp.int32),
            step_dist=jnp.zeros((b, self.K), jnp.float32),
            distance=jnp.full((b,), jnp.nan, jnp.float32), plan_consistency=jnp.zeros((b,), jnp.float32),
            num_plans=zi, num_unreachable=zi, num_transitions=zi, num_stalled=zi,
            subgoal_steps=jnp.zeros((b, SUBGOAL_HIST_BINS), jnp.int32),
            rng=rng if jnp.ndim(rng) == 2 else jax.random.split(rng, b),
            motion_hist=jnp.zeros((b, max(self.policy.motion_offset, 1), e), jnp.float32),
            motion_fresh=jnp.ones((b,), bool),
            planner_memory=self.planner.init_memory(task_ids, states) if self._planner_memory else None)

    def _replan(self, params, ls: LoopState, states, e_now_goal: jax.Array, need: jax.Array) -> LoopState:
        """New plans for the rows in `need`. With max_plans_per_step = M < B, only the first M
        rows that need one are planned (the planner runs on a sub-batch of M); the others keep
        their flags and are planned at a later step, acting on their current plan meanwhile. That
        caps the planner's cost per step (the lever for an expensive planner) at the price of
        batch-independence: when a row is planned then depends on its batch-mates. A row waiting
        for its first plan of the subtask holds still (no motion, gripper as last commanded).
        e_now_goal [B,E]: the current frames' goal-query embeddings (the plans' O_-1)."""
        keys = jax.vmap(jax.random.split)(ls.rng)  # [B, 2, 2]
        b = need.shape[0]
        m = self.max_plans_per_step
        if m and m < b:
            # needing rows first, round-robin from an offset that moves with every plan made, so
            # a row whose plans keep failing D_R cannot starve the others
            ar = jnp.arange(b)
            offset = jnp.sum(ls.num_plans) % b
            rows = jnp.argsort(jnp.where(need, (ar - offset) % b, b + ar))[:m]
            planned = jnp.zeros((b,), bool).at[rows].set(need[rows])
        else:
            rows, planned = jnp.arange(b), need
        sub = jax.tree.map(lambda x: x[rows], states)
        memory = {} if ls.planner_memory is None else {"memory": jax.tree.map(lambda x: x[rows], ls.planner_memory)}
        plan = self.planner.plan(params["planner"], ls.task_id[rows], sub, keys[rows, 1], **memory)
        n, k = plan["rgb"].shape[:2]
        if k != self.K:
            raise ValueError(f"the planner returned {k} sub-goals, the controller was built for {self.K}")
        emb = self.embed(params["policy"], plan["rgb"].reshape((n * k,) + plan["rgb"].shape[2:]),
                         plan["depth"].reshape((n * k,) + plan["depth"].shape[2:]), "goal").reshape(n, k, -1)
        # D(g(O_k-1), g(O_k)) for k = 0..K-1, O_-1 the frame planned from; D_R reads k >= 1
        steps = self.policy.distance(jnp.concatenate([e_now_goal[rows][:, None], emb[:, :-1]], axis=1), emb)
        consistency = jnp.max(steps[:, 1:], axis=-1) if k > 1 else jnp.zeros((n,), jnp.float32)
        put = lambda full, part: full.at[rows].set(part)
        consistency = put(ls.plan_consistency, consistency)
        unreachable = consistency > ls.d_r
        tool = {"plan_tool": put(ls.plan_tool, plan["tool_state"].astype(jnp.float32))} if self.gives_tool_state else {}
        new = ls.replace(plan_rgb=put(ls.plan_rgb, plan["rgb"]), plan_depth=put(ls.plan_depth, plan["depth"]), **tool,
                         plan_emb=put(ls.plan_emb, emb), step_dist=put(ls.step_dist, steps),
                         index=jnp.zeros_like(ls.index), steps_on_subgoal=jnp.zeros_like(ls.index),
                         replan=unreachable, plan_consistency=consistency, num_plans=ls.num_plans + 1,
                         num_unreachable=ls.num_unreachable + unreachable.astype(jnp.int32), rng=keys[:, 0])
        return _where(planned, new, ls)

    def _motion(self, ls: LoopState, e_cur: jax.Array):
        """(e_prev [B,E] or None, the history after this step) for an IDM with motion_offset d:
        e_prev is the "cur" embedding of the frame d steps ago, or of the subtask's first frame."""
        if not self.policy.motion_offset:
            return None, ls.motion_hist
        hist = jnp.where(ls.motion_fresh[:, None, None], e_cur[:, None], ls.motion_hist)
        return hist[:, 0], jnp.concatenate([hist[:, 1:], e_cur[:, None]], axis=1)

    def act(self, params, ls: LoopState, states, active: jax.Array | None = None) -> tuple[jax.Array, LoopState]:
        rgb, depth = self._check_obs(states)
        if self.gives_tool_state and "robot_obs" not in states.obs:
            raise ValueError("the planner gives tool states, but the observations lack robot_obs "
                             "(the tool reach test's current tool state)")
        r, dn = normalize_policy_frames(rgb, depth, self.norm)
        e_cur, e_now_goal = self.policy.embed_both(params["policy"], r, dn)
        e_prev, motion_hist = self._motion(ls, e_cur)
        need = ls.replan | (ls.index >= self.horizon)
        if active is not None:
            need &= jnp.asarray(active)
        ls = jax.lax.cond(jnp.any(need), lambda l: self._replan(params, l, states, e_now_goal, need),
                          lambda l: l, ls)
        requested = jnp.zeros_like(need)
        if ls.planner_memory is not None:  # the planner's memory sees the state the episode is in now
            memory = self.planner.update_memory(ls.planner_memory, states)
            if getattr(self.planner, "requests_plans", False):  # its program changed: the plan is stale
                requested = self.planner.plan_requested(ls.planner_memory, memory)
            ls = ls.replace(planner_memory=memory)

        b = rgb.shape[0]
        rows = jnp.arange(b)
        idx = jnp.minimum(ls.index, self.K - 1)
        e_test = jnp.where((ls.reach_mode == REACH_GOAL)[:, None], e_now_goal, e_cur)
        d = self.policy.distance(e_test, ls.plan_emb[rows, idx])
        d_next = self.policy.distance(e_test, ls.plan_emb[rows, jnp.minimum(idx + 1, self.K - 1)])
        passed = ls.advance_on_pass & jnp.where(idx + 1 < self.K, d_next < d, d < 0.5 * ls.step_dist[rows, idx])
        if self.gives_tool_state:  # the oracle's reach test (a diagnostic): metres to the sub-goal's tool state
            gap = tool_state(states.obs["robot_obs"]) - ls.plan_tool[rows, idx]
            d = jnp.where(ls.reach_mode == REACH_TOOL, jnp.linalg.norm(gap[:, :3], axis=-1) + jnp.abs(gap[:, 3]), d)
        threshold = jnp.where(ls.d_s_relative, ls.d_s * ls.step_dist[rows, idx], ls.d_s)
        # a row still waiting for its first plan of the subtask (max_plans_per_step < B) holds still
        has_plan = ls.num_plans > 0
        spent_now = ls.steps_on_subgoal + 1
        settled = ls.since_grip_change >= ls.gripper_settle
        reached = ((d < threshold) | passed) & (spent_now >= ls.min_dwell) & settled
        # the stall test: steps since D last set a new minimum (by more than stall_eps) on this sub-goal
        best = jnp.where(ls.steps_on_subgoal == 0, jnp.inf, ls.best_distance)
        lowered = d < best - ls.stall_eps
        since_best = jnp.where(lowered, 0, ls.since_best + 1)
        stalled = (has_plan & ~reached & (ls.stall_window > 0) & (since_best >= ls.stall_window)
                   & (spent_now >= ls.min_dwell))
        timed_out = has_plan & ~reached & (((ls.timeout > 0) & (spent_now >= ls.timeout)) | stalled)
        advance = (has_plan & reached) | (timed_out & ~ls.timeout_replans)
        replan = ls.replan | (timed_out & ls.timeout_replans) | requested  # acted on at the next step
        index = ls.index + advance.astype(jnp.int32)
        goal = jnp.minimum(index, self.K - 1)
        # the plan's goal embeddings are already at hand: act from them (equal to the full forward
        # pass to ~3e-6 with the same gripper decisions on 256 real scene-D pairs; tests/test_control)
        # the gripper's last command (+1 open / -1 closed): the hysteresis' memory and the hold action's
        robot = states.obs.get("robot_obs")
        if robot is None and self.gripper_open_threshold is not None:
            raise ValueError("gripper hysteresis needs robot_obs in the observations (the last gripper command)")
        last_grip = robot[:, layout.GRIPPER_ACTION] if robot is not None else jnp.ones((b,), jnp.float32)
        opening = None
        if self.policy.reads_opening or self.release_policy is not None:
            if robot is None:
                raise ValueError("a gripper head here reads the gripper opening (model.gripper_opening_input or the "
                                 "release IDM): the observations need robot_obs")
            opening = gripper_opening(robot)
        # the hold gate (hysteresis or release head): the closed fingers stand on an object
        on_object = robot[:, layout.GRIPPER_WIDTH] > self.gripper_hold_width if self.gripper_hold_width is not None else None
        closed = last_grip < 0 if self.gripper_open_threshold is not None else None
        if on_object is not None and closed is not None:
            closed = closed & on_object
        action = self.policy.predict_action_from_embeddings(params["policy"], e_cur, ls.plan_emb[rows, goal],
                                                            self.gripper_close_threshold, closed,
                                                            self.gripper_open_threshold, e_prev=e_prev,
                                                            opening=opening)
        if self.release_policy is not None:  # while closed, the opening-aware head decides the release
            release = self.release_policy.predict_action_from_embeddings(
                params["release"], e_cur, ls.plan_emb[rows, goal], self.gripper_close_threshold, opening=opening)
            held = last_grip < 0 if on_object is None else (last_grip < 0) & on_object
            action = action.at[:, 6].set(jnp.where(held, release[:, 6], action[:, 6]))
        hold = jnp.concatenate([jnp.zeros((b, 6), action.dtype), last_grip[:, None].astype(action.dtype)], axis=-1)
        action = jnp.where(has_plan[:, None], action, hold)
        grip_changed = (action[:, 6] < 0) != (ls.grip_cmd < 0)  # its own commands: blind to expert_assist
        since_grip = jnp.where(grip_changed, 0, jnp.minimum(ls.since_grip_change + 1, GRIP_NEVER_CHANGED))
        spent = jnp.minimum(ls.steps_on_subgoal + 1, SUBGOAL_HIST_BINS - 1)
        on_subgoal = jnp.where(advance, 0, ls.steps_on_subgoal + has_plan.astype(jnp.int32))
        ls = ls.replace(index=index, steps_on_subgoal=on_subgoal, distance=d, motion_hist=motion_hist, replan=replan,
                        grip_cmd=action[:, 6].astype(jnp.float32), since_grip_change=since_grip,
                        motion_fresh=jnp.zeros_like(ls.motion_fresh),
                        num_transitions=ls.num_transitions + advance.astype(jnp.int32),
                        best_distance=jnp.where(lowered, d, best), since_best=since_best,
                        num_stalled=ls.num_stalled + stalled.astype(jnp.int32),
                        subgoal_steps=ls.subgoal_steps.at[rows, spent].add(advance.astype(jnp.int32)))
        return action, ls


REACH_QUERIES = ("cur", "goal", "tool")
REACH_GOAL, REACH_TOOL = REACH_QUERIES.index("goal"), REACH_QUERIES.index("tool")  # LoopState.reach_mode codes


def tool_state(robot_obs: jax.Array) -> jax.Array:
    """robot_obs [..., 15] -> [..., 4]: tool position (metres) and gripper opening (metres), what
    the tool reach test compares."""
    return jnp.concatenate([robot_obs[..., layout.TCP_POS], robot_obs[..., layout.GRIPPER_WIDTH, None]], axis=-1)


def reach_query_code(reach_query: str, gives_tool_state: bool = True) -> int:
    """The reach test's code in LoopState.reach_mode: "cur" (the paper's) 0, "goal" (goal query on
    both sides) 1, "tool" (the oracle's tool-state distance; needs a planner that gives tool states) 2."""
    if reach_query not in REACH_QUERIES:
        raise ValueError(f"reach_query must be one of {REACH_QUERIES}, got {reach_query!r}")
    if reach_query == "tool" and not gives_tool_state:
        raise ValueError("reach_query 'tool' needs the oracle planner (its plans carry the expert's tool "
                         "states); this planner gives none")
    return REACH_QUERIES.index(reach_query)


# the reach-test switches that act on embedding distances, and why each does not combine with
# reach_query "tool" (D_S in metres)
EMBEDDING_ONLY_SWITCHES = {"d_s_relative": "scales D_S by an embedding step",
                           "advance_on_pass": "compares embedding distances"}


def check_reach_combination(reach_query: str, switch: str, value) -> bool:
    """The embedding-only reach switch `switch` (EMBEDDING_ONLY_SWITCHES) as a bool; with
    reach_query "tool" it must be off."""
    if reach_query == "tool" and bool(value):
        raise ValueError(f"{switch} {EMBEDDING_ONLY_SWITCHES[switch]}; it does not combine with reach_query 'tool'")
    return bool(value)


def check_min_dwell(min_dwell) -> int:
    """The minimum dwell as an int >= 1 (1: off, D_S may fire at a sub-goal's first step)."""
    if int(min_dwell) < 1:
        raise ValueError(f"min_dwell must be >= 1 (1: off, D_S may fire at the first step), got {min_dwell}")
    return int(min_dwell)


def check_stall(stall_window, stall_eps) -> tuple[int, float]:
    """The stall test's (window >= 0 steps, 0: off; eps >= 0 in the reach test's units)."""
    if int(stall_window) < 0:
        raise ValueError(f"stall_window must be >= 0 steps (0: off), got {stall_window}")
    eps = float(stall_eps)
    if not eps >= 0:
        raise ValueError(f"stall_eps must be a non-negative number, got {stall_eps}")
    return int(stall_window), eps


def check_gripper_hold_width(width, open_threshold, release: bool = False) -> float | None:
    """The hold gate in metres, None (off) or in (0, GRIPPER_MAX_WIDTH); it gates the hysteresis
    or the release head, so it needs gripper_open_threshold or a release IDM."""
    if width is None:
        return None
    width = float(width)
    if not 0.0 < width < layout.GRIPPER_MAX_WIDTH:
        raise ValueError(f"gripper_hold_width must be in (0, {layout.GRIPPER_MAX_WIDTH}) m (None: off), got {width}")
    if open_threshold is None and not release:
        raise ValueError("gripper_hold_width gates the gripper hysteresis or the release head; set "
                         "gripper_open_threshold or a release IDM too")
    return width


def check_release_policy(release_policy, release_params, params, gripper_open_threshold):
    """The release head's IDM (see FeedbackController) or None; refused unless both are given, it
    reads the gripper opening, its encoder weights equal the main IDM's (so the main IDM's
    embeddings are its own) and no gripper hysteresis is set (one release rule at a time)."""
    if release_policy is None and release_params is None:
        return None
    if release_policy is None or release_params is None:
        raise ValueError("release_policy and release_params go together")
    if not getattr(release_policy, "reads_opening", False):
        raise ValueError("the release IDM must read the gripper opening (model.gripper_opening_input)")
    if gripper_open_threshold is not None:
        raise ValueError("a release IDM and a gripper hysteresis (gripper_open_threshold) exclude each other")
    enc = lambda p: jax.tree_util.tree_leaves(p["params"]["encoder"])
    a, b = enc(params), enc(release_params)
    # equal up to float32 rounding (an EMA of a frozen weight may move it by an ulp)
    if len(a) != len(b) or not all(x.shape == y.shape and bool(np.allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-6))
                                   for x, y in zip(a, b)):
        raise ValueError("the release IDM's encoder weights differ from the main IDM's: it must be a refit of the "
                         "gripper head on the same frozen backbone (train.trainable=params/heads/gripper)")
    return release_policy


def check_gripper_settle(gripper_settle) -> int:
    """The gripper settle time as an int >= 0 (0: off)."""
    if int(gripper_settle) < 0:
        raise ValueError(f"gripper_settle must be >= 0 steps (0: off), got {gripper_settle}")
    return int(gripper_settle)


def env_config_from_checkpoint(path: str, what: str = "checkpoint", **overrides):
    """The EnvConfig a policy checkpoint at `path` acts in: its model's image size and the action
    space its demonstrations recorded (clover_jax.envs.env.env_config_for); `overrides` replace
    fields (e.g. image_size)."""
    from clover_jax.envs.env import env_config_for
    from clover_jax.training.checkpoint import read_meta, resolve_checkpoint_dir

    meta = read_meta(resolve_checkpoint_dir(path, what))
    fields = {"image_size": int(meta["config"]["model"]["image_size"]), **overrides}
    return env_config_for(meta.get("dataset_stats"), **fields)


def check_plan_horizon(plan_horizon: int, num_subgoals: int) -> int:
    """The receding horizon H (sub-goals executed per plan) for a plan of K = num_subgoals frames:
    0 means K (the paper: a plan runs out before the next one); else 1 <= H <= K, or ValueError."""
    h = int(plan_horizon)
    if h != plan_horizon or not 0 <= h <= num_subgoals:
        raise ValueError(f"plan_horizon must be an integer in 0..{num_subgoals} (the plan's K; 0: all K "
                         f"sub-goals, the paper), got {plan_horizon}")
    return h or int(num_subgoals)


def controller_from_checkpoint(path: str, planner: Any, num_subgoals: int, look: scene.Appearance | None = None,
                               release_ckpt: str = "", **kwargs) -> FeedbackController:
    """A FeedbackController around the IDM checkpoint at `path` (a training workdir, its
    checkpoints/ folder, or an exported model folder); kwargs go to FeedbackController. With `look`
    (the env's `config.appearance()`), a checkpoint trained on frames that look otherwise is refused.
    release_ckpt: an IDM checkpoint for FeedbackController's release_policy ("" = none)."""
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir

    d = resolve_checkpoint_dir(path, "checkpoint")
    policy, params, meta = load_model_from_checkpoint(d)
    scene.check_appearance(meta.get("dataset_stats"), f"IDM checkpoint {d!r}", look)
    if release_ckpt:
        rd = resolve_checkpoint_dir(release_ckpt, "gripper release checkpoint")
        kwargs["release_policy"], kwargs["release_params"], rmeta = load_model_from_checkpoint(rd)
        scene.check_appearance(rmeta.get("dataset_stats"), f"gripper release checkpoint {rd!r}", look)
    kwargs.setdefault("gripper_close_threshold", float(meta["config"]["control"]["gripper_close_threshold"]))
    return FeedbackController(policy, params, meta.get("dataset_stats") or {}, planner, num_subgoals, **kwargs)

