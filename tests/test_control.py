"""Closed-loop controller (Algorithm 1) as masked batch operations, and the oracle planner.

Unit tests drive FeedbackController with a tiny random IDM and a fake planner on fake states
(no physics); one integration test runs it with the oracle planner in a 16 px MJX env.
"""
from __future__ import annotations

import types
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from clover_jax.configs.policy import get_config
from clover_jax.control.closed_loop import FeedbackController
from clover_jax.models.policy import build_policy

S, K, B = 16, 4, 3
NORM = {"depth_mean": 1.2, "depth_std": 0.3, "depth_far": 2.0}


class FakePlanner:
    """Plans are random frames; counts calls and which episodes asked (under jit: trace-time only)."""

    def __init__(self, seed=0):
        self.seed = seed

    params = None

    def plan(self, params, task_ids, states, rng):
        assert rng.shape == (task_ids.shape[0], 2)  # one key per episode

        def one(key):
            k1, k2 = jax.random.split(key)
            rgb = jax.random.randint(k1, (K, S, S, 3), 0, 256).astype(jnp.uint8)
            return {"rgb": rgb, "depth": 0.8 + jax.random.uniform(k2, (K, S, S))}

        return jax.vmap(one)(rng)


@struct.dataclass
class FakeStates:
    obs: dict


def fake_states(seed, b=B):
    r = np.random.default_rng(seed)
    obs = {"rgb": jnp.asarray(r.integers(0, 256, (b, S, S, 3)), jnp.uint8),
           "depth": jnp.asarray(0.8 + r.random((b, S, S)), jnp.float32)}
    return FakeStates(obs=obs)


@pytest.fixture(scope="module")
def idm():
    cfg = get_config("tiny")
    policy = build_policy(cfg)
    return policy, policy.init(jax.random.PRNGKey(0))


def _controller(idm, **kw):
    policy, params = idm
    return FeedbackController(policy, params, NORM, FakePlanner(), K, **kw)


class FakeMemoryPlanner(FakePlanner):
    """A planner with memory: the memory counts the states it was shown, and every plan's frames
    are filled with that count (so a plan tells which memory it was made with)."""

    has_memory = True

    def init_memory(self, task_ids, states):
        return {"seen": jnp.zeros(task_ids.shape, jnp.int32)}

    def update_memory(self, memory, states):
        return {"seen": memory["seen"] + 1}

    def plan(self, params, task_ids, states, rng, memory=None):
        assert memory is not None and memory["seen"].shape == task_ids.shape
        v = memory["seen"].astype(jnp.uint8)[:, None, None, None, None]
        return {"rgb": jnp.broadcast_to(v, (task_ids.shape[0], K, S, S, 3)),
                "depth": jnp.ones((task_ids.shape[0], K, S, S), jnp.float32)}


def test_a_planner_with_memory_gets_the_memory_of_every_state_before_the_plan(idm):
    """The controller keeps the planner's memory in its loop state, plans with it, then shows it
    the current state: a plan made at step t has seen the t states before it."""
    policy, params = idm
    c = FeedbackController(policy, params, NORM, FakeMemoryPlanner(), K)
    _, hist = _run(c, 4, d_s=-1.0, d_r=-1.0)  # D_R < 0: every plan is rejected, so every step plans
    for t, h in enumerate(hist):
        np.testing.assert_array_equal(h.planner_memory["seen"], t + 1)
        np.testing.assert_array_equal(h.plan_rgb[:, 0, 0, 0, 0], t)
    plain = _controller(idm)
    assert plain.init(plain.params, jnp.zeros((B,), jnp.int32), fake_states(0), jax.random.PRNGKey(0)).planner_memory is None


class FakeRequestingPlanner(FakeMemoryPlanner):
    """Asks for a new plan when its memory has seen exactly 2 states (episode 0 only)."""

    requests_plans = True

    def plan_requested(self, before, after):
        return (after["seen"] == 2) & (jnp.arange(after["seen"].shape[0]) == 0)


def test_a_planners_request_replans_that_episode_at_the_next_step(idm):
    """A plan request (the oracle's replan_on_retry) sets the episode's replan flag: episode 0 gets
    a new plan at step 3 from memory 2, the others keep their first plan; no request, no replan."""
    policy, params = idm
    hist = {}
    for name, planner in (("asks", FakeRequestingPlanner()), ("silent", FakeMemoryPlanner())):
        c = FeedbackController(policy, params, NORM, planner, K)
        hist[name] = _run(c, 4, d_s=-1.0, d_r=10.0)[1]  # D_S < 0: no sub-goal is ever reached
    np.testing.assert_array_equal([h.num_plans for h in hist["asks"]], [[1, 1, 1]] * 2 + [[2, 1, 1]] * 2)
    np.testing.assert_array_equal(hist["asks"][-1].plan_rgb[:, 0, 0, 0, 0], [2, 0, 0])
    np.testing.assert_array_equal([h.num_plans for h in hist["silent"]], [[1, 1, 1]] * 4)
    assert hist["asks"][1].replan[0] and not hist["asks"][2].replan[0]


def test_oracle_plan_requests_need_memory_and_follow_the_shadow_experts_retries():
    from clover_jax.control.oracle_planner import OraclePlanner

    env, expert = types.SimpleNamespace(camera=object()), types.SimpleNamespace()
    with pytest.raises(ValueError, match="memory=True"):
        OraclePlanner(env, expert=expert, replan_on_retry=True)
    planner = OraclePlanner(env, expert=expert, memory=True, replan_on_retry=True)
    assert planner.requests_plans and not OraclePlanner(env, expert=expert, memory=True).requests_plans
    before, after = (types.SimpleNamespace(replans=jnp.asarray(r)) for r in ([0, 1, 2], [1, 1, 2]))
    np.testing.assert_array_equal(planner.plan_requested(before, after), [True, False, False])


@pytest.fixture(scope="module")
def ctrl(idm):
    """One controller (one compiled act) for the tests that only vary D_S / D_R (loop-state arrays)."""
    c = _controller(idm)
    c.jit_act = jax.jit(partial(c.act, c.params))
    return c


def _run(ctrl, steps, d_s=None, d_r=None, b=B):
    """`steps` controller steps on fixed fake observations; returns (actions [T,B,7], states list)."""
    st = fake_states(1, b)
    ls = ctrl.init(ctrl.params, jnp.zeros((b,), jnp.int32), st, jax.random.PRNGKey(3), d_s=d_s, d_r=d_r)
    act = getattr(ctrl, "jit_act", None) or jax.jit(partial(ctrl.act, ctrl.params))
    acts, hist = [], []
    for _ in range(steps):
        a, ls = act(ls, st)
        acts.append(np.asarray(a))
        hist.append(jax.device_get(ls))
    return np.stack(acts), hist


def test_first_step_plans_and_actions_are_valid(ctrl):
    acts, hist = _run(ctrl, 3, d_s=-1.0, d_r=10.0)
    assert acts.shape == (3, B, 7) and np.all(np.isfinite(acts))
    assert np.all(np.abs(acts[..., :6]) <= 1) and set(np.unique(acts[..., 6])) <= {-1.0, 1.0}
    h = hist[-1]
    np.testing.assert_array_equal(h.num_plans, 1)  # planned once, at the first step
    np.testing.assert_array_equal(h.index, 0)  # D_S < 0: never advances
    assert np.all(h.plan_rgb.any(axis=(1, 2, 3, 4)))  # a plan was stored
    assert np.all((h.distance >= 0) & (h.distance <= 2))


def test_reaching_every_subgoal_advances_then_replans_after_the_last(ctrl):
    _, hist = _run(ctrl, 2 * K + 1, d_s=3.0, d_r=10.0)  # D < 3 always: advance every step
    idx = np.stack([h.index for h in hist])[:, 0]
    plans = np.stack([h.num_plans for h in hist])[:, 0]
    # step 1 plans (index 0 -> 1), ..., step K passes the last sub-goal, step K+1 replans
    np.testing.assert_array_equal(idx[:K + 1], [1, 2, 3, 4, 1])
    np.testing.assert_array_equal(plans[:K + 1], [1, 1, 1, 1, 2])
    assert hist[-1].num_transitions[0] == 2 * K + 1


def test_plan_horizon_replans_after_its_first_subgoals(idm):
    """A receding horizon H = 2 of K = 4: D < 3 always, so a sub-goal is passed every step and a
    new plan comes every 2 steps instead of every 4; bad horizons are clear errors."""
    _, hist = _run(_controller(idm, plan_horizon=2), 5, d_s=3.0, d_r=10.0)
    np.testing.assert_array_equal(np.stack([h.index for h in hist])[:, 0], [1, 2, 1, 2, 1])
    np.testing.assert_array_equal(np.stack([h.num_plans for h in hist])[:, 0], [1, 1, 2, 2, 3])
    assert _controller(idm, plan_horizon=0).horizon == K == _controller(idm, plan_horizon=K).horizon
    for bad in (-1, K + 1, 1.5):
        with pytest.raises(ValueError, match="plan_horizon must be an integer in 0..4"):
            _controller(idm, plan_horizon=bad)


def test_unreachable_plans_replan_every_step(ctrl):
    _, hist = _run(ctrl, 4, d_s=-1.0, d_r=-1.0)  # every plan fails D_R
    np.testing.assert_array_equal(hist[-1].num_plans, 4)
    np.testing.assert_array_equal(hist[-1].num_unreachable, 4)
    assert np.all(hist[-1].plan_consistency > 0)


def test_thresholds_are_per_episode(ctrl):
    d_s = jnp.asarray([-1.0, 3.0, -1.0])
    d_r = jnp.asarray([10.0, 10.0, -1.0])
    _, hist = _run(ctrl, 3, d_s=d_s, d_r=d_r)
    h = hist[-1]
    np.testing.assert_array_equal(h.index, [0, 3, 0])
    np.testing.assert_array_equal(h.num_plans, [1, 1, 3])


def test_subgoal_timeout_advances(idm):
    _, hist = _run(_controller(idm, d_s=0.0, d_r=10.0, subgoal_timeout=2), 4)  # D >= 0: never below 0
    np.testing.assert_array_equal(np.stack([h.index for h in hist])[:, 0], [0, 1, 1, 2])


def test_timeout_replans_instead_of_advancing_when_switched_on(idm):
    """D_S 0 is never met: at the 2-step timeout row 0 skips to the next sub-goal (the release's
    rule), rows 1 and 2 keep it and plan afresh at the next step (then time out again)."""
    ctrl = _controller(idm, d_s=0.0, d_r=10.0, subgoal_timeout=2)
    st = fake_states(1)
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3),
                   timeout_replans=jnp.asarray([False, True, True]))
    act = jax.jit(partial(ctrl.act, ctrl.params))
    idx, plans, flags = [], [], []
    for _ in range(5):
        _, ls = act(ls, st)
        idx.append(np.asarray(ls.index)); plans.append(np.asarray(ls.num_plans)); flags.append(np.asarray(ls.replan))
    np.testing.assert_array_equal(np.stack(idx)[:, 0], [0, 1, 1, 2, 2])
    np.testing.assert_array_equal(np.stack(plans)[:, 0], [1, 1, 1, 1, 1])
    np.testing.assert_array_equal(np.stack(idx)[:, 1], [0, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.stack(plans)[:, 1], [1, 1, 2, 2, 3])  # plans at steps 1, 3, 5
    np.testing.assert_array_equal(np.stack(flags)[:, 1], [False, True, False, True, False])
    assert FeedbackController(idm[0], idm[1], NORM, FakePlanner(), K, timeout_replans=True).timeout_replans


def test_stall_window_gives_up_a_subgoal_whose_distance_stops_falling(idm):
    """Fixed frames and plans: D is constant on each sub-goal, so it sets a new minimum only at the
    sub-goal's first step. D_S 0 is never met and there is no timeout: row 0 (stall test off)
    stays, row 1 (window 2) leaves each sub-goal at its 3rd step, row 2 (window 2, dwell 4) at its 4th."""
    ctrl = _controller(idm, d_s=0.0, d_r=10.0)
    st = fake_states(1)
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3),
                   stall_window=jnp.asarray([0, 2, 2]), min_dwell=jnp.asarray([1, 1, 4]))
    act = jax.jit(partial(ctrl.act, ctrl.params))
    idx = []
    for _ in range(8):
        _, ls = act(ls, st)
        idx.append(np.asarray(ls.index))
    idx = np.stack(idx)
    np.testing.assert_array_equal(idx[:, 0], 0)
    np.testing.assert_array_equal(idx[:, 1], [0, 0, 1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(idx[:, 2], [0, 0, 0, 1, 1, 1, 1, 2])
    np.testing.assert_array_equal(ls.num_stalled, [0, 2, 2])
    np.testing.assert_array_equal(ls.num_plans, 1)
    # a distance below the minimum so far (by more than stall_eps) restarts the count: no stall
    mid = ls.replace(index=jnp.zeros((B,), jnp.int32), steps_on_subgoal=jnp.full((B,), 3, jnp.int32),
                     since_best=jnp.full((B,), 1, jnp.int32), stall_window=jnp.full((B,), 2, jnp.int32),
                     min_dwell=jnp.ones((B,), jnp.int32),
                     best_distance=jnp.asarray([5.0, 0.0, 5.0], jnp.float32),
                     stall_eps=jnp.asarray([0.0, 0.0, 10.0], jnp.float32))
    _, after = act(mid, st)
    np.testing.assert_array_equal(after.index, [0, 1, 1])  # lowered / never lower / not by more than eps
    np.testing.assert_array_equal(after.since_best, [0, 2, 2])
    np.testing.assert_allclose(after.best_distance[0], after.distance[0])
    for bad in ({"stall_window": -1}, {"stall_eps": -0.1}, {"stall_eps": float("nan")}):
        with pytest.raises(ValueError, match="stall_"):
            FeedbackController(idm[0], idm[1], NORM, FakePlanner(), K, **bad)
    from clover_jax.configs.evaluation import get_config as eval_config
    from clover_jax.control.methods import describe_reach, reach_settings

    c = eval_config("cpu").control
    c.stall_window = 3
    assert reach_settings(c)["stall_window"] == 3
    assert "for 3 steps" in describe_reach(c.to_dict())
    c.stall_window = -2
    with pytest.raises(ValueError, match="stall_window"):
        reach_settings(c)


def test_an_idm_reading_the_gripper_opening_gets_the_envs_in_closed_loop():
    """model.gripper_opening_input: the controller passes robot_obs' width to the gripper head.
    Weights set so that the head reads only the opening (open when wide, closed when shut)."""
    from clover_jax.envs.layout import GRIPPER_WIDTH, ROBOT_OBS_DIM

    cfg = get_config("tiny")
    cfg.model.gripper_opening_input = True
    policy = build_policy(cfg)
    params = policy.init(jax.random.PRNGKey(1))
    heads = dict(params["params"]["heads"])
    n_hidden = len(cfg.model.head_hidden)
    for i in range(n_hidden):
        k = jnp.zeros_like(heads[f"gripper_fc{i}"]["kernel"])
        k = k.at[-1].set(1.0) if i == 0 else k + 1.0  # layer 0 reads only the opening's input
        heads[f"gripper_fc{i}"] = {"kernel": k, "bias": jnp.full_like(heads[f"gripper_fc{i}"]["bias"], 1.0)}
    heads["gripper_out"] = {"kernel": jnp.ones_like(heads["gripper_out"]["kernel"]),
                            "bias": jnp.full_like(heads["gripper_out"]["bias"], -100.0)}
    params = {"params": {**params["params"], "heads": heads}}
    ctrl = FeedbackController(policy, params, NORM, FakePlanner(), K, d_s=0.0, d_r=10.0)
    st = fake_states(2)
    ro = np.zeros((B, ROBOT_OBS_DIM), np.float32)
    ro[:, GRIPPER_WIDTH] = [0.0, 0.08, 0.2]  # shut, fully open, beyond the maximum (B = 3)
    with_robot = FakeStates(obs={**st.obs, "robot_obs": jnp.asarray(ro)})
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), with_robot, jax.random.PRNGKey(0))
    action, _ = jax.jit(partial(ctrl.act, ctrl.params))(ls, with_robot)
    # shut: every hidden unit at its bias, logit far below 0 (close, -1); wide (and clipped): open
    np.testing.assert_array_equal(np.asarray(action[:3, 6]), [-1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="needs robot_obs|need robot_obs"):
        ctrl.act(ctrl.params, ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(0)), st)

    # the same head as the release IDM of a plain IDM with the same backbone: a closed gripper
    # opens when the release head says so (wide), stays closed when shut; an open one follows the
    # plain IDM's head
    from clover_jax.envs.layout import GRIPPER_ACTION

    plain = build_policy(get_config("tiny"))
    plain_params = plain.init(jax.random.PRNGKey(5))
    release_params = {"params": {**params["params"], "encoder": plain_params["params"]["encoder"]}}
    base = FeedbackController(plain, plain_params, NORM, FakePlanner(), K, d_s=0.0, d_r=10.0)
    rel = FeedbackController(plain, plain_params, NORM, FakePlanner(), K, d_s=0.0, d_r=10.0,
                             release_policy=policy, release_params=release_params)
    ro = np.zeros((B, ROBOT_OBS_DIM), np.float32)
    ro[:, GRIPPER_WIDTH] = [0.0, 0.08, 0.08]
    ro[:, GRIPPER_ACTION] = [-1.0, -1.0, 1.0]  # closed, closed, open
    sts = FakeStates(obs={**st.obs, "robot_obs": jnp.asarray(ro)})
    key = jax.random.PRNGKey(0)
    a_base, _ = base.act(base.params, base.init(base.params, jnp.zeros((B,), jnp.int32), sts, key), sts)
    a_rel, _ = rel.act(rel.params, rel.init(rel.params, jnp.zeros((B,), jnp.int32), sts, key), sts)
    np.testing.assert_array_equal(np.asarray(a_rel[:2, 6]), [-1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(a_rel[2, 6]), np.asarray(a_base[2, 6]))
    np.testing.assert_allclose(np.asarray(a_rel[:, :6]), np.asarray(a_base[:, :6]), rtol=1e-6)
    # gated on a held object: closed fingers that met nothing (row 0) follow the plain head again
    gated = FeedbackController(plain, plain_params, NORM, FakePlanner(), K, d_s=0.0, d_r=10.0, gripper_hold_width=0.02,
                               release_policy=policy, release_params=release_params)
    a_gated, _ = gated.act(gated.params, gated.init(gated.params, jnp.zeros((B,), jnp.int32), sts, key), sts)
    np.testing.assert_array_equal(np.asarray(a_gated[:, 6]), [np.asarray(a_base[0, 6]), 1.0, np.asarray(a_base[2, 6])])
    with pytest.raises(ValueError, match="encoder weights differ"):
        FeedbackController(plain, plain_params, NORM, FakePlanner(), K, release_policy=policy, release_params=params)
    with pytest.raises(ValueError, match="must read the gripper opening"):
        FeedbackController(plain, plain_params, NORM, FakePlanner(), K, release_policy=plain,
                           release_params=plain_params)
    with pytest.raises(ValueError, match="exclude each other"):
        FeedbackController(plain, plain_params, NORM, FakePlanner(), K, gripper_open_threshold=0.1,
                           release_policy=policy, release_params=release_params)


class CopyPlanner:
    """Every sub-goal is the current frame (the goal-query reach distance is then 0)."""

    params = None

    def plan(self, params, task_ids, states, rng):
        rep = lambda x: jnp.repeat(x[:, None], K, axis=1)
        return {"rgb": rep(states.obs["rgb"]), "depth": rep(states.obs["depth"])}


def _embeddings(ctrl, rgb, depth):
    from clover_jax.data.loaders import normalize_policy_frames

    r, d = normalize_policy_frames(jnp.asarray(rgb), jnp.asarray(depth), ctrl.norm)
    return ctrl.policy.embed_both(ctrl.params["policy"], r, d)


def test_reach_query_selects_which_embedding_of_the_current_frame_is_compared(idm):
    policy, params = idm
    ctrl = FeedbackController(policy, params, NORM, CopyPlanner(), K)
    st = fake_states(1, 2)
    from clover_jax.models.policy import cosine_distance

    e_cur, e_goal = _embeddings(ctrl, st.obs["rgb"], st.obs["depth"])
    paper = np.asarray(cosine_distance(e_cur, e_goal))
    assert np.all(paper > 1e-6)  # the two queries differ on the same frame (slightly, at random init)
    d_s = float(paper.min()) / 2
    ls = ctrl.init(ctrl.params, jnp.zeros((2,), jnp.int32), st, jax.random.PRNGKey(0), d_s=d_s, d_r=10.0,
                   reach_mode=jnp.asarray([0, 1]))
    _, ls = jax.jit(partial(ctrl.act, ctrl.params))(ls, st)
    np.testing.assert_allclose(ls.distance[0], paper[0], atol=3e-7)  # the paper's pair (1 - cos near 1: float32)
    assert abs(float(ls.distance[1])) < d_s / 4  # goal query on both sides: the same embedding
    np.testing.assert_array_equal(ls.index, [0, 1])


class ToolCopyPlanner(CopyPlanner):
    """CopyPlanner whose plans also carry tool states: episode e's sub-goal k has its tool e * 0.01 +
    k * 0.1 metres along x from the tool now, and a gripper opening 0.005 wider for episode 1."""

    gives_tool_state = True

    def plan(self, params, task_ids, states, rng):
        from clover_jax.control.closed_loop import tool_state

        now = tool_state(states.obs["robot_obs"])
        b = now.shape[0]
        off = (0.01 * jnp.arange(b)[:, None] + 0.1 * jnp.arange(K)[None, :])[..., None] * jnp.asarray([1.0, 0, 0, 0])
        off = off.at[1, :, 3].set(0.005)
        return dict(super().plan(params, task_ids, states, rng), tool_state=now[:, None] + off)


def test_tool_reach_test_measures_metres_to_the_subgoals_tool_state_and_needs_the_oracle(idm):
    """reach_query "tool" (a diagnostic): D is |tool position now - the sub-goal's| + |gripper opening
    now - the sub-goal's| (metres); per episode beside the paper's test; refused for a planner
    without tool states and with a relative D_S."""
    from clover_jax.envs import layout

    policy, params = idm
    st = fake_states(1, 3)
    robot = jnp.zeros((3, layout.ROBOT_OBS_DIM), jnp.float32).at[:, :3].set(jnp.asarray([[0.1, 0.2, 0.3]] * 3))
    robot = robot.at[:, layout.GRIPPER_WIDTH].set(0.04)
    st = FakeStates(obs=dict(st.obs, robot_obs=robot))
    ctrl = FeedbackController(policy, params, NORM, ToolCopyPlanner(), K, reach_query="tool")
    assert ctrl.reach_mode == 2
    ls = ctrl.init(ctrl.params, jnp.zeros((3,), jnp.int32), st, jax.random.PRNGKey(0), d_s=0.02, d_r=10.0,
                   reach_mode=jnp.asarray([2, 2, 0]))
    _, ls = jax.jit(partial(ctrl.act, ctrl.params))(ls, st)
    np.testing.assert_allclose(ls.distance[:2], [0.0, 0.015], atol=1e-6)  # episode 1: 1 cm + 0.5 cm wider
    np.testing.assert_allclose(ls.plan_tool[1, 2], [0.1 + 0.01 + 0.2, 0.2, 0.3, 0.045], atol=1e-6)
    # both within D_S = 2 cm: both advance; episode 2 runs the paper's embedding test
    np.testing.assert_array_equal(ls.index[:2], [1, 1])
    e_cur, e_goal = _embeddings(ctrl, st.obs["rgb"], st.obs["depth"])
    from clover_jax.models.policy import cosine_distance

    np.testing.assert_allclose(ls.distance[2], cosine_distance(e_cur, e_goal)[2], atol=3e-7)
    # the next sub-goal is 10 cm further: nobody reaches it
    _, ls2 = jax.jit(partial(ctrl.act, ctrl.params))(ls, st)
    np.testing.assert_allclose(ls2.distance[:2], [0.1, 0.115], atol=1e-6)
    np.testing.assert_array_equal(ls2.index[:2], [1, 1])
    with pytest.raises(ValueError, match="gives none"):
        FeedbackController(policy, params, NORM, CopyPlanner(), K, reach_query="tool")
    plain = FeedbackController(policy, params, NORM, CopyPlanner(), K)
    with pytest.raises(ValueError, match="gives none"):
        plain.init(plain.params, jnp.zeros((3,), jnp.int32), st, jax.random.PRNGKey(0), reach_mode=np.asarray([0, 2, 0]))
    with pytest.raises(ValueError, match="codes must be in"):
        plain.init(plain.params, jnp.zeros((3,), jnp.int32), st, jax.random.PRNGKey(0), reach_mode=np.asarray([0, 5, 0]))
    with pytest.raises(ValueError, match="does not combine"):
        FeedbackController(policy, params, NORM, ToolCopyPlanner(), K, reach_query="tool", d_s_relative=True)
    no_robot = FeedbackController(policy, params, NORM, ToolCopyPlanner(), K)
    ls = no_robot.init(no_robot.params, jnp.zeros((3,), jnp.int32), fake_states(1, 3), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="lack robot_obs"):
        no_robot.act(no_robot.params, ls, fake_states(1, 3))


def test_relative_d_s_scales_with_each_subgoals_own_step(idm):
    policy, params = idm
    from clover_jax.models.policy import cosine_distance

    ctrl = _controller(idm)
    st = fake_states(1)
    act = jax.jit(partial(ctrl.act, ctrl.params))
    ls0 = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3), d_s=-1.0, d_r=10.0)
    _, ls = act(ls0, st)
    # step_dist: D(g(O_k-1), g(O_k)) of the plan, O_-1 the frame it was planned from
    _, e_now = _embeddings(ctrl, st.obs["rgb"], st.obs["depth"])
    chain = jnp.concatenate([e_now[:, None], ls.plan_emb], axis=1)
    np.testing.assert_allclose(ls.step_dist, cosine_distance(chain[:, :-1], chain[:, 1:]), rtol=1e-4, atol=1e-6)
    ratio = np.asarray(ls.distance / ls.step_dist[:, 0])
    # the same plans again (same keys): relative D_S just above / below the ratio advances / stays
    factor = jnp.asarray([1.01, 0.99, 1.01])
    ls1 = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3), d_s=ratio * factor,
                    d_r=10.0, d_s_relative=jnp.asarray([True, True, False]))
    _, ls1 = act(ls1, st)
    want_abs = float(ls.distance[2]) < float(ratio[2] * 1.01)
    np.testing.assert_array_equal(ls1.index, [1, 0, int(want_abs)])


class SecondIsNowPlanner(FakePlanner):
    """Random sub-goals, except sub-goal 1, which is the current frame."""

    def plan(self, params, task_ids, states, rng):
        plan = super().plan(params, task_ids, states, rng)
        return {"rgb": plan["rgb"].at[:, 1].set(states.obs["rgb"]),
                "depth": plan["depth"].at[:, 1].set(states.obs["depth"])}


def test_advance_on_pass_moves_on_once_the_next_subgoal_is_nearer(idm):
    """With the goal query, sub-goal 1 (the current frame) is at distance 0 and sub-goal 0 (random) is
    not: the pass test advances at once, the threshold test (D_S -1) never; a minimum dwell of 2
    delays the pass by a step; the last sub-goal, with no next one, passes within half the plan's last step."""
    from clover_jax.models.policy import cosine_distance

    policy, params = idm
    ctrl = FeedbackController(policy, params, NORM, SecondIsNowPlanner(), K, reach_query="goal")
    st = fake_states(1)
    act = jax.jit(partial(ctrl.act, ctrl.params))
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3), d_s=-1.0, d_r=10.0,
                   advance_on_pass=jnp.asarray([True, True, False]), min_dwell=jnp.asarray([1, 2, 1]))
    _, ls1 = act(ls, st)
    assert np.all(np.asarray(ls1.distance) > 1e-3)  # the random sub-goal 0 is not reached by D_S
    np.testing.assert_array_equal(ls1.index, [1, 0, 0])
    _, ls2 = act(ls1, st)
    np.testing.assert_array_equal(ls2.index, [1, 1, 0])  # on sub-goal 1 itself: the random 2 is farther
    _, e_goal = _embeddings(ctrl, st.obs["rgb"], st.obs["depth"])
    # row 0 measured sub-goal 1 (itself) at this step, rows 1 and 2 still sub-goal 0
    np.testing.assert_allclose(ls2.distance, cosine_distance(e_goal, ls2.plan_emb[np.arange(B), [1, 0, 0]]), atol=1e-6)
    last = ls2.replace(index=jnp.full((B,), K - 1, jnp.int32), steps_on_subgoal=jnp.full((B,), 5, jnp.int32))
    _, ls3 = act(last, st)
    half = np.asarray(ls3.distance) < 0.5 * np.asarray(ls2.step_dist[:, K - 1])
    assert 0 < half.sum() < B, half  # these random frames give both cases
    np.testing.assert_array_equal(ls3.index, np.where(half & [True, True, False], K, K - 1))
    from clover_jax.control.methods import reach_settings
    from clover_jax.configs.evaluation import get_config as eval_config

    with pytest.raises(ValueError, match="does not combine"):
        FeedbackController(policy, params, NORM, ToolCopyPlanner(), K, reach_query="tool", advance_on_pass=True)
    tool = eval_config("cpu").control
    tool.reach_query, tool.advance_on_pass = "tool", True
    with pytest.raises(ValueError, match="does not combine"):
        reach_settings(tool)


def test_min_dwell_holds_each_subgoal_for_that_many_steps(ctrl):
    st = fake_states(1)
    # D < 3 always: row 0 advances every step, row 1 every 3rd, row 2 every 2nd
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3), d_s=3.0, d_r=10.0,
                   min_dwell=jnp.asarray([1, 3, 2]))
    idx = []
    for _ in range(6):
        _, ls = ctrl.jit_act(ls, st)
        idx.append(np.asarray(ls.index))
    np.testing.assert_array_equal(np.stack(idx)[:, 1], [0, 0, 1, 1, 1, 2])
    np.testing.assert_array_equal(np.stack(idx)[:, 2], [0, 1, 1, 2, 2, 3])
    np.testing.assert_array_equal(np.stack(idx)[:4, 0], [1, 2, 3, 4])


def test_gripper_settle_holds_the_reach_test_after_a_gripper_command_change(idm):
    """The controller always commands "close" (threshold 0). Rows 0 and 1 start open, so their first
    action is a change; row 2 starts closed. D < 3 always: row 1 (settle 2) waits two steps after the
    change, row 0 (settle 0) and row 2 (no change) advance every step; the timeout still applies."""
    from clover_jax.envs import layout

    policy, params = idm
    ctrl = FeedbackController(policy, params, NORM, FakePlanner(), K, gripper_close_threshold=0.0)
    st = fake_states(1)
    robot = np.zeros((B, 15), np.float32)
    robot[:, layout.GRIPPER_ACTION] = [1.0, 1.0, -1.0]
    st = FakeStates(obs={**st.obs, "robot_obs": jnp.asarray(robot)})
    act = jax.jit(partial(ctrl.act, ctrl.params))
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3), d_s=3.0, d_r=10.0,
                   gripper_settle=jnp.asarray([0, 2, 2]))
    idx, grip = [], []
    for _ in range(4):
        a, ls = act(ls, st)
        idx.append(np.asarray(ls.index))
        grip.append(np.asarray(a[:, 6]))
    np.testing.assert_array_equal(np.stack(grip), -1.0)
    np.testing.assert_array_equal(np.stack(idx)[:, 0], [1, 2, 3, 4])
    np.testing.assert_array_equal(np.stack(idx)[:, 1], [1, 1, 1, 2])
    np.testing.assert_array_equal(np.stack(idx)[:, 2], [1, 2, 3, 4])
    # the sub-goal timeout is not held: with timeout 1 row 1 advances every step
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(3), d_s=-1.0, d_r=10.0,
                   timeout=1, gripper_settle=jnp.asarray([0, 2, 2]))
    for i in range(3):
        _, ls = act(ls, st)
    np.testing.assert_array_equal(ls.index, [3, 3, 3])
    with pytest.raises(ValueError, match="gripper_settle must be >= 0"):
        FeedbackController(policy, params, NORM, FakePlanner(), K, gripper_settle=-1)


def test_gripper_hold_width_gates_the_hysteresis_on_a_held_object(idm):
    """Close threshold 1 (P(close) never exceeds it) and open threshold 0 (a closed gripper never
    opens): with hysteresis alone every closed gripper stays closed. With the hold gate at 2 cm only
    the row whose closed fingers stand 5 cm apart (on a block) stays closed; closed fingers that met
    nothing (opening 0) follow the plain rule and open, and an open gripper stays open."""
    from clover_jax.envs import layout

    policy, params = idm
    st = fake_states(2)
    robot = np.zeros((B, 15), np.float32)
    robot[:, layout.GRIPPER_ACTION] = [-1.0, -1.0, 1.0]
    robot[:, layout.GRIPPER_WIDTH] = [0.05, 0.0, 0.08]
    st = FakeStates(obs={**st.obs, "robot_obs": jnp.asarray(robot)})
    grips = {}
    for hold in (None, 0.02):
        ctrl = FeedbackController(policy, params, NORM, FakePlanner(), K, gripper_close_threshold=1.0,
                                  gripper_open_threshold=0.0, gripper_hold_width=hold)
        ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(4))
        a, _ = ctrl.act(ctrl.params, ls, st)
        grips[hold] = np.asarray(a[:, 6])
    np.testing.assert_array_equal(grips[None], [-1.0, -1.0, 1.0])
    np.testing.assert_array_equal(grips[0.02], [-1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="set gripper_open_threshold or a release IDM too"):
        FeedbackController(policy, params, NORM, FakePlanner(), K, gripper_hold_width=0.02)
    for bad in (0.0, -0.01, 0.08):
        with pytest.raises(ValueError, match="gripper_hold_width must be in"):
            FeedbackController(policy, params, NORM, FakePlanner(), K, gripper_open_threshold=0.1,
                               gripper_hold_width=bad)


def test_bad_inputs_are_clear_errors(idm):
    policy, params = idm
    with pytest.raises(ValueError, match="num_subgoals"):
        FeedbackController(policy, params, NORM, FakePlanner(), 0)
    with pytest.raises(ValueError, match="depth_mean"):
        FeedbackController(policy, params, {}, FakePlanner(), K)
    ctrl = _controller(idm)
    bad = types.SimpleNamespace(obs={"rgb": jnp.zeros((2, 32, 32, 3), jnp.uint8), "depth": jnp.zeros((2, 32, 32))})
    with pytest.raises(ValueError, match=r"rgb \[B, 16, 16, 3\]"):
        ctrl.init(ctrl.params, jnp.zeros((2,), jnp.int32), bad, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="RGB-D observations"):
        ctrl.init(ctrl.params, jnp.zeros((2,), jnp.int32), types.SimpleNamespace(obs={}), jax.random.PRNGKey(0))
    cfg = get_config("tiny")
    cfg.model.kind = "bc"
    bc = build_policy(cfg)
    with pytest.raises(ValueError, match="IDM"):
        FeedbackController(bc, None, NORM, FakePlanner(), K)
    with pytest.raises(ValueError, match="reach_query must be one of"):
        FeedbackController(policy, params, NORM, FakePlanner(), K, reach_query="now")
    with pytest.raises(ValueError, match="min_dwell must be >= 1"):
        FeedbackController(policy, params, NORM, FakePlanner(), K, min_dwell=0)


# ---------------------------------------------------------------------------------------------- with the env

@pytest.fixture(scope="module")
def env16():
    from clover_jax.envs.env import EnvConfig, PlayTableEnv

    return PlayTableEnv("A", EnvConfig(image_size=S))


@pytest.mark.slow
def test_oracle_planner_frames_are_the_experts_future(env16):
    from clover_jax.control.oracle_planner import OraclePlanner
    from clover_jax.envs import tasks
    from clover_jax.envs.env import InitialCondition
    from clover_jax.envs.experts import ScriptedExpert
    from clover_jax.envs.rollout import rollout_subtask

    planner = OraclePlanner(env16, num_frames=3, stride=2)
    cond = InitialCondition.from_numeric(dict(led=0, lightbulb=0, slider="right", drawer="closed",
                                              block_location=[0, 0, 0]))
    st = jax.jit(env16.reset)(jax.random.PRNGKey(0), cond)
    tid = jnp.int32(tasks.task_index("open_drawer"))
    plan = jax.jit(planner.plan)(planner.params, tid[None], jax.tree.map(lambda x: x[None], st))
    _, (obs, _, _) = jax.jit(lambda s: rollout_subtask(env16, ScriptedExpert(env16), tid[None], s, budget=6,
                                                       loop="scan"))(jax.tree.map(lambda x: x[None], st))
    obs = jax.tree.map(lambda x: x[:, 0], obs)
    # the default record's obs[i] is the observation *before* step i; the plan's frame j is after step 2(j+1)
    assert plan["rgb"].shape == (1, 3, S, S, 3) and plan["depth"].shape == (1, 3, S, S)
    np.testing.assert_array_equal(np.asarray(plan["rgb"][0, :2]), np.asarray(obs["rgb"][jnp.array([2, 4])]))
    np.testing.assert_allclose(np.asarray(plan["depth"][0, :2]), np.asarray(obs["depth"][jnp.array([2, 4])]), atol=1e-5)
    assert not np.array_equal(np.asarray(plan["rgb"][0, 0]), np.asarray(st.obs["rgb"]))  # the future, not now
    with pytest.raises(ValueError, match="camera"):
        from clover_jax.envs.env import PlayTableEnv

        OraclePlanner(types.SimpleNamespace(camera=None))
    del PlayTableEnv


@pytest.mark.slow
def test_oracle_planner_with_memory_continues_the_experts_program(env16):
    """Shown the states of one uninterrupted expert rollout, a planner with memory plans exactly
    that rollout's future; without memory the expert starts its program over (here: back to the
    first waypoint), so the plan differs."""
    from clover_jax.control.oracle_planner import OraclePlanner
    from clover_jax.envs import tasks
    from clover_jax.envs.env import InitialCondition
    from clover_jax.envs.experts import ScriptedExpert
    from clover_jax.envs.rollout import rollout_subtask

    cond = InitialCondition.from_numeric(dict(led=0, lightbulb=0, slider="right", drawer="closed",
                                              block_location=[0, 0, 0]))
    st = jax.tree.map(lambda x: x[None], jax.jit(env16.reset)(jax.random.PRNGKey(0), cond))
    tid = jnp.asarray([tasks.task_index("lift_red_block_table")], jnp.int32)
    n, stride, k = 12, 2, 3
    keep = lambda before, action, after, run, cs: (before, after.obs["rgb"])
    _, (before, after_rgb) = jax.jit(lambda s: rollout_subtask(env16, ScriptedExpert(env16), tid, s,
                                                               budget=n + k * stride, loop="scan", record=keep))(st)
    with_memory = OraclePlanner(env16, num_frames=k, stride=stride, memory=True)
    memory = with_memory.init_memory(tid, st)
    update = jax.jit(with_memory.update_memory)
    for t in range(n):  # the shadow expert sees states 0 .. n-1
        memory = update(memory, jax.tree.map(lambda x: x[t], before))
    now = jax.tree.map(lambda x: x[n], before)
    plan = jax.jit(with_memory.plan)(None, tid, now, None, memory)
    future = np.asarray(after_rgb[n + stride * np.arange(1, k + 1) - 1, 0])
    np.testing.assert_array_equal(np.asarray(plan["rgb"][0]), future)
    fresh = jax.jit(OraclePlanner(env16, num_frames=k, stride=stride).plan)(None, tid, now)
    assert not np.array_equal(np.asarray(fresh["rgb"][0]), future)
    with pytest.raises(ValueError, match="memory"):
        with_memory.plan(None, tid, now)


def _batched_subtask(env16, ctrl, budget=5):
    from clover_jax.envs import tasks
    from clover_jax.envs.env import InitialCondition
    from clover_jax.envs.rollout import rollout_subtask

    cond = InitialCondition.from_numeric(dict(led=0, lightbulb=0, slider="right", drawer="closed",
                                              block_location=[0, 0, 0]))
    # B = 3: not 2, the size of a PRNG key, so a batch-level leaf in the loop state cannot pass unnoticed
    # jitted: an eager (op-by-op) MJX reset costs more than compiling it
    st = jax.jit(jax.vmap(env16.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), 3), cond)
    tid = jnp.full((3,), tasks.task_index("open_drawer"), jnp.int32)
    active = jnp.array([True, False, True])
    res = jax.jit(lambda s: rollout_subtask(env16, ctrl, tid, s, budget=budget, active=active))(st)
    np.testing.assert_array_equal(np.asarray(res.steps), [budget, 0, budget])
    assert not bool(res.success[1])
    np.testing.assert_array_equal(np.asarray(res.final.obs["rgb"][1]), np.asarray(st.obs["rgb"][1]))  # never moved
    assert np.all(np.isfinite(np.asarray(res.final.obs["depth"])))
    np.testing.assert_array_equal(np.asarray(res.final.metrics["nonfinite_actions"]), 0)
    return jax.device_get(res.controller)


def test_closed_loop_subtask_in_the_env(env16, idm):
    """A whole batched subtask in the 16 px env (fake planner: the expert's compile is the slow
    test below): runs, stays finite, counts plans; an inactive episode takes no step."""
    policy, params = idm
    ctrl = FeedbackController(policy, params, NORM, FakePlanner(), K, d_s=3.0, d_r=10.0)
    cs = _batched_subtask(env16, ctrl, budget=5)
    # advance every step with K = 4: plans at steps 1 and 5
    np.testing.assert_array_equal(cs.num_plans, [2, 0, 2])
    np.testing.assert_array_equal(cs.num_transitions, [5, 0, 5])


@pytest.mark.slow
def test_closed_loop_subtask_with_the_oracle_planner(env16, idm):
    from clover_jax.control.oracle_planner import OraclePlanner

    policy, params = idm
    ctrl = FeedbackController(policy, params, NORM, OraclePlanner(env16, num_frames=2, stride=2), 2,
                              d_s=3.0, d_r=10.0)
    cs = _batched_subtask(env16, ctrl, budget=5)
    np.testing.assert_array_equal(cs.num_plans, [3, 0, 3])  # K = 2: plans at steps 1, 3, 5


def test_inactive_episodes_never_plan(ctrl):
    st = fake_states(2)
    ls = ctrl.init(ctrl.params, jnp.zeros((B,), jnp.int32), st, jax.random.PRNGKey(0), d_s=-1.0, d_r=-1.0)
    act = ctrl.jit_act
    for _ in range(3):
        _, ls = act(ls, st, jnp.array([True, False, True]))
    np.testing.assert_array_equal(np.asarray(ls.num_plans), [3, 0, 3])


def test_max_plans_per_step_plans_a_sub_batch_round_robin(idm):
    """max_plans_per_step = 1: one planner row per step; with every plan failing D_R, the rows take turns."""
    c = _controller(idm, max_plans_per_step=1)
    c.jit_act = jax.jit(partial(c.act, c.params))
    _, hist = _run(c, 3 * B, d_s=-1.0, d_r=-1.0)
    plans = np.stack([h.num_plans for h in hist])  # [T, B]
    np.testing.assert_array_equal(plans.sum(axis=1), np.arange(1, 3 * B + 1))  # exactly one plan per step
    np.testing.assert_array_equal(plans[B - 1], np.ones(B))  # after B steps each row planned once
    np.testing.assert_array_equal(plans[-1], np.full(B, 3))
    with pytest.raises(ValueError, match="max_plans_per_step"):
        _controller(idm, max_plans_per_step=-1)
    with pytest.raises(ValueError, match="d_s"):
        _controller(idm, d_s=float("nan"))


@pytest.mark.slow
def test_reach_precision_measures_the_tool_distance_per_gain(env16, idm):
    """experiments.reach_precision end to end on the 16 px env with the tiny random IDM: one row per
    gain, distances finite and non-negative, the expert's lag recorded; bad settings refused."""
    from clover_jax.envs.chains import generate_chains
    from experiments.reach_precision import measure

    policy, params = idm
    ctrl = FeedbackController(policy, params, NORM, None, 1)
    out = measure(env16, ctrl, generate_chains(2, seed=0), lead=3, ahead=2, steps=3, gains=(1.0, 2.0), attribute=True)
    assert set(out["gains"]) == {"1", "2"}
    for row in out["gains"].values():
        assert len(row["per_step_mean_m"]) == 3
        assert all(np.isfinite(row["per_step_mean_m"])) and row["min_m"] >= 0
        ends = row["final_per_episode"]
        assert all(len(v) == 2 for v in ends.values()) and min(ends["yaw_error_deg"]) >= 0
        assert 0 <= row["final_D_below_0.02"] <= 1 and row["final_D_median"] == np.median(ends["D"])
        parts = row["final_D_attribution"]
        assert parts["final"]["per_episode"] == pytest.approx(ends["D"], abs=1e-5)
        assert {"goal_floor", "goal_query", "goal_with_final_arm", "final_with_goal_lights"} <= set(parts)
    assert out["gains"]["1"]["start_m"] == out["gains"]["2"]["start_m"]  # the same starts for every gain
    # the attribution of a state against itself: every counterfactual picture is the goal's own
    from experiments.reach_precision import attribute_final_distance

    st = jax.jit(jax.vmap(env16.reset))(jax.random.split(jax.random.PRNGKey(1), 2), None)
    same = attribute_final_distance(env16, ctrl, st, st)
    np.testing.assert_allclose(same["goal_query"], 0.0, atol=1e-5)
    for k in ("goal_with_final_arm", "final_with_goal_arm", "goal_with_final_red_block", "rgb_final_depth_goal"):
        np.testing.assert_allclose(same[k], same["goal_floor"], atol=1e-4)
    swapped = attribute_final_distance(env16, ctrl, jax.tree.map(lambda x: x[::-1], st), st)
    assert not np.allclose(swapped["final"], same["goal_floor"], atol=1e-4)  # two different starts differ
    assert np.isfinite(out["expert_tracking_lag_m"]["median"])
    assert out["embedding_distance"]["states"] == 2 * 2 * 3
    with pytest.raises(ValueError, match="gains must be positive"):
        measure(env16, ctrl, generate_chains(2, seed=0), gains=(0.0,))


def test_a_motion_idm_acts_on_the_embedding_of_the_frame_d_steps_earlier():
    """With motion_offset d the controller keeps the last d "cur" embeddings: the action at step t
    is the heads' on e_prev = the embedding of frame max(t - d, 0), 0 the subtask's first frame."""
    cfg = get_config("tiny")
    cfg.model.motion_offset = 2
    policy = build_policy(cfg)
    params = policy.init(jax.random.PRNGKey(0))
    c = FeedbackController(policy, params, NORM, FakePlanner(), K)
    frames = [fake_states(10 + t) for t in range(5)]
    ls = c.init(c.params, jnp.zeros((B,), jnp.int32), frames[0], jax.random.PRNGKey(3), d_s=-1.0, d_r=10.0)
    act = jax.jit(partial(c.act, c.params))
    embed = lambda st: c.embed(params, st.obs["rgb"], st.obs["depth"], "cur")
    for t, st in enumerate(frames):
        a, ls = act(ls, st)
        e_goal = ls.plan_emb[:, 0]
        want = policy.predict_action_from_embeddings(params, embed(st), e_goal, c.gripper_close_threshold,
                                                     e_prev=embed(frames[max(t - 2, 0)]))
        np.testing.assert_allclose(np.asarray(a[:, :6]), np.asarray(want[:, :6]), atol=1e-5)
        if t >= 3:  # not the first frame's: the history moved on
            other = policy.predict_action_from_embeddings(params, embed(st), e_goal, e_prev=embed(frames[0]))
            assert not np.allclose(np.asarray(a[:, :6]), np.asarray(other[:, :6]), atol=1e-4)
