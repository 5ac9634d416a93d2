"""Evaluation suite: methods as controller settings, failure analysis, the batched sweep.

Controller-level tests use the tiny random IDM, the fake planner and fake observations of
tests/test_control.py (no physics); one module-scoped 16 px env runs the sweep-equals-separate-runs
check through the real chain protocol.
"""
from __future__ import annotations

import json
import math
import types
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.configs.evaluation import get_config as eval_config
from clover_jax.control import methods as methods_lib
from clover_jax.control.closed_loop import FeedbackController
from clover_jax.envs import layout
from clover_jax.evaluation import failures
from test_control import NORM, FakePlanner, FakeStates, fake_states

K = 4


@pytest.fixture(scope="module")
def idm():
    from clover_jax.configs.policy import get_config
    from clover_jax.models.policy import build_policy

    policy = build_policy(get_config("tiny"))
    return policy, policy.init(jax.random.PRNGKey(0))


# ------------------------------------------------------------------------------------ failure modes

def _tracks(touched=(0, 0, 0), rise=(0, 0, 0), disp=(0, 0, 0), joints=(0, 0, 0, 0)):
    return {"touched": np.array(touched, bool), "max_rise": np.array(rise, np.float32),
            "max_disp": np.array(disp, np.float32), "min_tcp_dist": np.zeros(3, np.float32),
            "max_joint_change": np.array(joints, np.float32)}


def _final(held=(0, 0, 0)):
    c = np.zeros((3, layout.N_CONTACT_CATEGORIES), bool)
    c[:, layout.CONTACT_ROBOT] = held
    return {"block_contacts": c}


def test_failure_modes_of_hand_made_subtasks():
    classify = failures.classify_failure
    assert classify("lift_red_block_table", _tracks(), _final()) == ("never_reached_object", False)
    assert classify("lift_red_block_table", _tracks(touched=(1, 0, 0)), _final())[0] == "grasp_missed"
    assert classify("lift_red_block_table", _tracks((1, 0, 0), rise=(0.04, 0, 0)), _final())[0] == "dropped_or_misplaced"
    assert classify("lift_red_block_table", _tracks((1, 0, 0), rise=(0.04, 0, 0)), _final((1, 0, 0)))[0] == \
        "held_out_of_budget"
    # touching the blue block does not count for the red one, and moving it is a wrong object
    assert classify("push_red_block_left", _tracks((0, 1, 0), disp=(0, 0.05, 0)), _final()) == \
        ("never_reached_object", True)
    assert classify("push_red_block_left", _tracks((1, 0, 0), disp=(0.04, 0, 0)), _final())[0] == "pushed_too_little"
    # place / stack: any block is the target
    assert classify("place_in_drawer", _tracks((0, 0, 1)), _final())[0] == "grasp_missed"
    # mechanisms, by the fraction of their range they moved; the drawer moved during a slider task
    drawer = layout.DRAWER_RANGE
    assert classify("open_drawer", _tracks(joints=(0, 0.05 * drawer, 0, 0)), _final())[0] == "mechanism_untouched"
    assert classify("open_drawer", _tracks(joints=(0, 0.4 * drawer, 0, 0)), _final())[0] == "mechanism_partial"
    assert classify("move_slider_left", _tracks(joints=(0, 0.5 * drawer, 0, 0)), _final()) == \
        ("mechanism_untouched", True)
    with pytest.raises(ValueError, match="unknown task"):
        classify("fly_away", _tracks(), _final())


def test_failure_tracks_fold_steps():
    def info(block_z, tcp, touch, drawer):
        scene = np.zeros((1, layout.SCENE_OBS_DIM), np.float32)
        scene[0, 6:9] = [0.0, 0.0, block_z]
        scene[0, layout.DRAWER] = drawer
        robot = np.zeros((1, layout.ROBOT_OBS_DIM), np.float32)
        robot[0, :3] = tcp
        c = np.zeros((1, 3, layout.N_CONTACT_CATEGORIES), bool)
        c[0, 0, layout.CONTACT_ROBOT] = touch
        return {"scene_obs": jnp.asarray(scene), "robot_obs": jnp.asarray(robot), "block_contacts": jnp.asarray(c)}

    start = info(0.02, (0.0, 0.0, 0.5), False, 0.0)
    acc = failures.init_tracks(start)
    for z, tcp, touch, drawer in ((0.02, (0, 0, 0.1), True, 0.01), (0.1, (0, 0, 0.12), True, 0.0),
                                  (0.02, (0, 0, 0.3), False, 0.0)):
        acc = failures.update_tracks(acc, start, info(z, tcp, touch, drawer))
    acc = jax.device_get(acc)
    assert acc["touched"][0].tolist() == [True, False, False]
    np.testing.assert_allclose(acc["max_rise"][0, 0], 0.08, atol=1e-6)
    np.testing.assert_allclose(acc["max_disp"][0, 0], 0.08, atol=1e-6)
    np.testing.assert_allclose(acc["min_tcp_dist"][0, 0], 0.02, atol=1e-6)
    np.testing.assert_allclose(acc["max_joint_change"][0], [0, 0.01, 0, 0], atol=1e-7)


def test_failure_table_counts():
    t = failures.failure_table([("open_drawer", "mechanism_untouched", False),
                                ("open_drawer", "mechanism_untouched", True),
                                ("lift_red_block_table", "grasp_missed", False)])
    assert t["total"] == 3 and t["wrong_object"] == 1
    assert t["by_mode"]["mechanism_untouched"] == 2 and t["by_mode"]["grasp_missed"] == 1
    assert t["by_task"]["open_drawer"] == {"mechanism_untouched": 2}
    with pytest.raises(ValueError, match="unknown failure mode"):
        failures.failure_table([("open_drawer", "bad_luck", False)])


# ------------------------------------------------------------------------------------------ methods

def test_methods_are_controller_settings():
    c = eval_config("cpu").control
    c.open_loop_dt = (3, 5)
    rows = methods_lib.expand_methods(["clover", "open_loop", "no_replan", "timeout", "bc"], c)
    by = {r.label: r for r in rows}
    assert list(by) == ["clover", "open_loop_dt3", "open_loop_dt5", "no_replan", "timeout", "bc"]
    assert by["clover"].planner == "diffusion" and (by["clover"].d_s, by["clover"].d_r, by["clover"].timeout) == \
        (0.02, 1.0, 0)
    assert (by["open_loop_dt5"].d_s, by["open_loop_dt5"].d_r, by["open_loop_dt5"].timeout) == (0.0, math.inf, 5)
    assert by["no_replan"].d_r == math.inf and by["timeout"].timeout == 10
    assert by["open_loop_dt3"].planner == "oracle" and by["bc"].planner is None
    s = methods_lib.row_settings(rows[1:3], 2)
    np.testing.assert_array_equal(s["timeout"], [3, 3, 5, 5])
    # the reach-test switches reach every row that uses D_S, not open loop
    c.reach_query, c.d_s_relative = "goal", True
    by = {r.label: r for r in methods_lib.expand_methods(["clover_oracle", "open_loop", "timeout"], c)}
    assert (by["clover_oracle"].reach_query, by["clover_oracle"].d_s_relative) == ("goal", True)
    assert (by["timeout"].reach_query, by["open_loop_dt5"].reach_query) == ("goal", "cur")
    s = methods_lib.row_settings(list(by.values()), 1)
    np.testing.assert_array_equal(s["reach_mode"], [1, 0, 0, 1])
    np.testing.assert_array_equal(s["d_s_relative"], [True, False, False, True])
    np.testing.assert_array_equal(s["min_dwell"], [1, 1, 1, 1])
    np.testing.assert_array_equal(s["advance_on_pass"], [False] * 4)
    assert methods_lib.describe_reach(eval_config("cpu").control.to_dict()) == ""  # the paper's test
    np.testing.assert_array_equal(s["gripper_settle"], [0] * 4)
    c.min_dwell, c.advance_on_pass, c.gripper_settle = 3, True, 10
    s = methods_lib.row_settings(methods_lib.expand_methods(["clover_oracle", "open_loop"], c), 1)
    np.testing.assert_array_equal(s["advance_on_pass"], [True, False, False])  # open loop dt 3, dt 5: no D_S
    np.testing.assert_array_equal(s["gripper_settle"], [10, 0, 0])
    assert methods_lib.describe_reach(c.to_dict()) == ("Reach test (beyond the paper): reach query `goal`, D_S relative "
                                                       "to each sub-goal's step, advance once nearer the next "
                                                       "sub-goal, minimum dwell 3 steps, no reach test within 10 "
                                                       "steps of a gripper command change")


def test_bad_method_settings_are_clear_errors():
    c = eval_config("cpu").control
    with pytest.raises(ValueError, match="valid methods: clover, clover_oracle"):
        methods_lib.parse_methods("clover,magic")
    with pytest.raises(ValueError, match="twice"):
        methods_lib.parse_methods("bc,bc")
    for key, value, match in (("d_s", float("nan"), "d_s"), ("d_r", -1.0, "d_r"), ("open_loop_dt", (0,), "open_loop_dt"),
                              ("ablation_planner", "dream", "ablation_planner"), ("timeout", 0, "timeout"),
                              ("reach_query", "pixels", "reach_query"), ("min_dwell", 0, "min_dwell"),
                              ("gripper_settle", -2, "gripper_settle")):
        bad = eval_config("cpu").control
        bad[key] = value
        with pytest.raises(ValueError, match=match):
            methods_lib.expand_methods(["clover_oracle"], bad)
    # the oracle's tool reach test: oracle-planner rows only, and D_S in metres, not relative
    tool = eval_config("cpu").control
    tool.reach_query = "tool"
    assert methods_lib.expand_methods(["clover_oracle", "timeout"], tool)[1].reach_query == "tool"
    with pytest.raises(ValueError, match="'clover' plans with the diffusion planner"):
        methods_lib.expand_methods(["clover_oracle", "clover"], tool)
    tool.d_s_relative = True
    with pytest.raises(ValueError, match="does not combine"):
        methods_lib.expand_methods(["clover_oracle"], tool)
    # the retrieval planner needs a dataset, checked before anything loads
    from clover_jax.data.rlds_format import DatasetFormatError
    from experiments.evaluate import check_config

    cfg = eval_config("cpu")
    cfg.methods, cfg.control.ablation_planner, cfg.retrieval_data = "timeout", "retrieval", ""
    assert methods_lib.expand_methods(["timeout"], cfg.control)[0].planner == "retrieval"
    with pytest.raises(ValueError, match="needs retrieval_data"):
        check_config(cfg)
    cfg.retrieval_data = "/nonexistent/clover_rlds"
    with pytest.raises(DatasetFormatError, match="does not exist"):
        check_config(cfg)
    cfg.retrieval_data = "/nonexistent/a,,/nonexistent/b"  # several datasets: each entry is checked
    with pytest.raises(ValueError, match="empty entry"):
        check_config(cfg)
    # a diffusion planner that refines the lookup needs its data too
    cfg = eval_config("cpu")
    cfg.methods, cfg.control.ablation_planner, cfg.planner.init_strength = "timeout", "diffusion", 0.1
    cfg.retrieval_data = ""
    with pytest.raises(ValueError, match="init_strength < 1' needs retrieval_data"):
        check_config(cfg)
    cfg.retrieval_data = "/nonexistent/clover_rlds"
    with pytest.raises(DatasetFormatError, match="does not exist"):
        check_config(cfg)
    # the diffusion planner's sampler settings are refused before anything loads
    for key, value, msg in (("sentences", "test", "planner.sentences"), ("init_strength", 0.0, "init_strength"),
                            ("init_strength", 1.5, "init_strength"), ("change_threshold", -0.1, "change_threshold"),
                            ("change_threshold", 2.0, "change_threshold")):
        cfg = eval_config("cpu")
        cfg.planner[key] = value
        with pytest.raises(ValueError, match=msg):
            check_config(cfg)
    for horizon in (-1, 9):  # the receding horizon: 0 (off) or 1..K
        cfg = eval_config("cpu")
        cfg.control.plan_horizon = horizon
        with pytest.raises(ValueError, match="control.plan_horizon must be an integer in 0..8"):
            check_config(cfg)
    cfg = eval_config("cpu")
    cfg.retrieval_object_weight = -1.0
    with pytest.raises(ValueError, match="retrieval_object_weight must be a finite number"):
        check_config(cfg)
    for steps, tail, msg in ((5, False, "needs tail_clips"), (-2, True, "non-negative integer")):
        cfg = eval_config("cpu")
        cfg.retrieval_fitting_first_steps, cfg.retrieval_tail_clips = steps, tail
        with pytest.raises(ValueError, match="retrieval_fitting_first_steps"):
            check_config(cfg)
        with pytest.raises(ValueError, match=msg):
            check_config(cfg)
    for shift, weight, msg in (("full", 0.0, "needs object_weight"), ("left", 1000.0, "must be one of")):
        cfg = eval_config("cpu")
        cfg.retrieval_block_shift, cfg.retrieval_object_weight = shift, weight
        with pytest.raises(ValueError, match=f"retrieval_block_shift.*{msg}"):
            check_config(cfg)


def test_the_lookup_options_are_read_once_from_the_config_and_named_in_reports():
    """lookup_options: the config's retrieval_<option> fields as RetrievalPlanner takes them (a
    report's config without the newer fields reads as off), and describe_lookup names the ones on."""
    from clover_jax.control.retrieval_planner import LOOKUP_DEFAULTS, describe_lookup
    from experiments.evaluate import lookup_options

    cfg = eval_config("cpu")
    assert lookup_options(cfg) == LOOKUP_DEFAULTS and describe_lookup(lookup_options(cfg)) == []
    cfg.retrieval_tail_clips, cfg.retrieval_object_weight, cfg.retrieval_block_shift = True, 1000.0, "ramp"
    opts = lookup_options(cfg)
    assert opts == {"tail_clips": True, "fitting_first_steps": 0, "object_weight": 1000.0, "block_shift": "ramp",
                    "match_holding": False}
    words = describe_lookup(opts)
    assert words[0] == "tail clips" and "object_weight 1000" in words[1] and "block_shift ramp" in words[2]
    cfg.retrieval_match_holding = True
    assert "match_holding" in describe_lookup(lookup_options(cfg))[-1]
    old = {k: v for k, v in json.loads(cfg.to_json()).items() if k != "retrieval_block_shift"}  # an older report
    assert lookup_options(old)["block_shift"] == "off"


def _controller(idm, **kw):
    policy, params = idm
    return FeedbackController(policy, params, NORM, FakePlanner(), K, **kw)


def test_open_loop_advances_exactly_every_dt(idm):
    """Rows with timeouts 2 and 3, D_S = 0 (never reached), D_R off: the index moves on every dt
    steps and a new plan comes when the plan is used up."""
    ctrl = _controller(idm, d_s=0.0, d_r=math.inf)
    st = fake_states(1, 2)
    ls = ctrl.init(ctrl.params, jnp.zeros((2,), jnp.int32), st, jax.random.PRNGKey(0), timeout=jnp.array([2, 3]))
    act = jax.jit(partial(ctrl.act, ctrl.params))
    idx, plans = [], []
    for _ in range(12):
        _, ls = act(ls, st)
        idx.append(np.asarray(ls.index))
        plans.append(np.asarray(ls.num_plans))
    idx, plans = np.stack(idx), np.stack(plans)
    np.testing.assert_array_equal(idx[:, 0], [0, 1, 1, 2, 2, 3, 3, 4, 0, 1, 1, 2])  # step 9 replans
    np.testing.assert_array_equal(idx[:, 1], [0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4])
    np.testing.assert_array_equal(plans[:, 0], [1] * 8 + [2] * 4)
    assert np.asarray(ls.num_unreachable).sum() == 0
    # histogram of steps spent per sub-goal: row 0 left 6 sub-goals after 2 steps each
    np.testing.assert_array_equal(np.asarray(ls.subgoal_steps)[0], np.eye(41, dtype=int)[2] * 6)
    np.testing.assert_array_equal(np.asarray(ls.subgoal_steps)[1, 3], 4)


def test_an_episode_does_not_depend_on_its_batch_mates(idm):
    """Same observation and key in a batch of 1 and as row 1 of a batch of 3: same actions and plans."""
    ctrl = _controller(idm, d_s=0.5, d_r=1.0)
    big = fake_states(4, 3)
    one = FakeStates(obs={k: v[1:2] for k, v in big.obs.items()})
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    act = jax.jit(partial(ctrl.act, ctrl.params))
    ls3 = ctrl.init(ctrl.params, jnp.array([0, 5, 9]), big, keys)
    ls1 = ctrl.init(ctrl.params, jnp.array([5]), one, keys[1:2])
    for _ in range(4):
        a3, ls3 = act(ls3, big)
        a1, ls1 = act(ls1, one)
        np.testing.assert_allclose(np.asarray(a3[1]), np.asarray(a1[0]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(ls3.plan_rgb[1]), np.asarray(ls1.plan_rgb[0]))


def test_bc_controller_acts_from_the_instruction():
    from clover_jax.configs.policy import get_config
    from clover_jax.control.bc_controller import BCController
    from clover_jax.models.policy import build_policy

    cfg = get_config("tiny")
    cfg.model.kind = "bc"
    policy = build_policy(cfg)
    params = policy.init(jax.random.PRNGKey(1))
    enc = types.SimpleNamespace(encode=lambda s: {"pooled": np.random.default_rng(0).normal(size=(len(s), 384))})
    ctrl = BCController(policy, params, NORM, encoder=enc)
    st = fake_states(2, 3)
    cs = ctrl.init(ctrl.params, jnp.array([0, 1, 2]), st)
    a, cs = jax.jit(partial(ctrl.act, ctrl.params))(cs, st)
    assert a.shape == (3, 7) and np.all(np.isfinite(np.asarray(a)))
    assert set(np.unique(np.asarray(a[:, 6]))) <= {-1.0, 1.0}
    with pytest.raises(ValueError, match="behaviour-cloning"):
        BCController(build_policy(get_config("tiny")), None, NORM, encoder=enc)


# ----------------------------------------------------------------------------- with the chain protocol

@pytest.fixture(scope="module")
def env16():
    from clover_jax.envs.env import EnvConfig, PlayTableEnv

    return PlayTableEnv("D", EnvConfig(image_size=16))


def test_batched_sweep_equals_separate_runs(env16, idm):
    """Two settings of one controller as one batch of (chain, setting) episodes give the same
    per-chain results as each setting run alone (same batch size, so one compiled program)."""
    from clover_jax.envs import chains as chains_lib
    from experiments.evaluate import evaluate_rows, row_report

    ctrl = _controller(idm)
    chains = chains_lib.generate_chains(2, seed=0)
    rows = [methods_lib.MethodRow("never", "clover_oracle", "oracle", 0.0, math.inf, 0),
            methods_lib.MethodRow("always", "clover_oracle", "oracle", 5.0, math.inf, 0)]
    kw = dict(seed=0, budget=3, batch=2, track=True, progress=False)
    both = evaluate_rows(env16, ctrl, rows, chains, **kw)
    for row in rows:
        alone = evaluate_rows(env16, ctrl, [row], chains, **kw)[row.label]
        for key in ("num_successes", "steps", "subgoal_steps"):
            np.testing.assert_array_equal(both[row.label][key], alone[key], err_msg=f"{row.label} {key}")
        for key in ("plans", "transitions", "subtasks", "env_failures", "env_failure_chains"):
            assert both[row.label][key] == alone[key], (row.label, key)
        per_chain = both[row.label]["env_failure_chains"]
        for k, total in both[row.label]["env_failures"].items():
            assert sum(c.get(k, 0) for c in per_chain.values()) == total, (row.label, k)
    # a random policy fails the first subtask of both chains within 3 steps: one attempt each
    assert both["never"]["subtasks"] == 2 and both["never"]["transitions"] == 0
    assert both["always"]["transitions"] == 6  # D < 5 always: advance every step
    assert both["always"]["plans"] == 2  # K = 4 > 3 steps: one plan per subtask
    assert len(both["never"]["failures"]) == 2
    rep = row_report(rows[1], both["always"], chains, chain_seed=0, checkpoint=None)
    assert rep["avg_len"] == 0.0 and rep["plans_per_subtask"] == 1.0 and rep["failure_analysis"]["total"] == 2


def test_rows_waiting_for_their_first_plan_hold_still(idm):
    """max_plans_per_step = 1 at B = 3: the unplanned rows take a no-motion action and their
    sub-goal clock does not run."""
    ctrl = _controller(idm, max_plans_per_step=1, d_s=0.0, d_r=math.inf, subgoal_timeout=1)
    st = fake_states(3, 3)
    ls = ctrl.init(ctrl.params, jnp.zeros((3,), jnp.int32), st, jax.random.PRNGKey(0))
    a, ls = jax.jit(partial(ctrl.act, ctrl.params))(ls, st)
    np.testing.assert_array_equal(np.asarray(ls.num_plans), [1, 0, 0])
    np.testing.assert_array_equal(np.asarray(a[1:]), [[0, 0, 0, 0, 0, 0, 1.0]] * 2)
    np.testing.assert_array_equal(np.asarray(ls.num_transitions), [1, 0, 0])
    assert np.any(np.asarray(a[0, :6]) != 0)


@pytest.mark.slow
def test_record_videos_writes_a_gif_per_chain(env16, idm, tmp_path):
    from clover_jax.envs import chains as chains_lib
    from experiments.evaluate import record_videos

    rows = [methods_lib.MethodRow("always", "clover_oracle", "oracle", 5.0, math.inf, 0)]
    paths = record_videos(env16, _controller(idm), rows, chains_lib.generate_chains(1, seed=0), seed=0, budget=2,
                          out_dir=str(tmp_path))
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["always_chain0.gif"]
    import imageio.v2 as imageio

    frames = imageio.mimread(paths[0])
    assert len(frames) == 1 and frames[0].shape[:2] == (32, 2 * 34)  # 2 steps, every 2nd kept; zoom 2


@pytest.mark.slow
def test_recording_does_not_change_the_chain_results(env16, idm):
    """evaluate_chains with a record function (fixed-length scans) scores exactly as without it
    (while loop), and records one [budget, ...] entry per subtask each chain ran."""
    from clover_jax.envs import chains as chains_lib
    from clover_jax.envs.rollout import evaluate_chains

    chains = chains_lib.generate_chains(2, seed=1)
    ctrl = _controller(idm)
    kw = dict(budget=3, batch_size=2, progress=False)
    plain = evaluate_chains(env16, ctrl, chains, jax.random.PRNGKey(4), **kw)
    rec = evaluate_chains(env16, ctrl, chains, jax.random.PRNGKey(4), record=lambda b, a, af, run, cs: (a, run), **kw)
    np.testing.assert_array_equal(plain["num_successes"], rec["num_successes"])
    np.testing.assert_array_equal(plain["steps"], rec["steps"])
    for i, subtasks in enumerate(rec["recordings"]):
        assert len(subtasks) == min(5, plain["num_successes"][i] + 1)
        actions, run = subtasks[0]
        assert actions.shape == (3, 7) and run.shape == (3,)
        assert int(run.sum()) == plain["steps"][i, 0]


def test_compare_evaluations_pairs_the_common_chains(tmp_path):
    import json

    from clover_jax.evaluation import stats
    from experiments import compare_evaluations as ce

    def report(succ, **cfg):
        return {"config": {"scene": "D", "chain_seed": 0, "budget": 360, **cfg},
                "methods": {"clover_oracle": {"chain_successes": succ}, "bc": {"chain_successes": succ}}}

    a = report([2, 0, 5, 1])
    b = report([1, 0, 3])  # a shorter run: the first 3 chains are the same chains
    res = ce.compare(a, b, ["clover_oracle"])
    want = stats.paired_difference([2, 0, 5], [1, 0, 3])
    assert list(res["methods"]) == ["clover_oracle"] and res["methods"]["clover_oracle"] == want
    assert res["methods"]["clover_oracle"]["avg_len_diff"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="chain_seed"):
        ce.compare(a, report([1, 0, 3], chain_seed=1))
    with pytest.raises(ValueError, match="not in both"):
        ce.compare(a, b, ["timeout"])
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="not a JSON evaluation report"):
        ce.load_report(str(bad))
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    ce.main([str(pa), str(pb), "--out", str(tmp_path / "d.json")])
    assert json.loads((tmp_path / "d.json").read_text())["methods"]["bc"] == want
    # across labels: A's clover_oracle against B's bc (here the same numbers), and a label B lacks
    ce.main([str(pa), str(pb), "--pair", "clover_oracle:bc", "--out", str(tmp_path / "p.json")])
    assert json.loads((tmp_path / "p.json").read_text())["methods"] == {"clover_oracle:bc": want}
    with pytest.raises(ValueError, match="method 'timeout' not in report B"):
        ce.compare(a, b, pairs=[("bc", "timeout")])
    with pytest.raises(SystemExit):
        ce.main([str(pa), str(pb), "--pair", "bc"])
    # one report per chain seed on each side: seed i of A pairs with seed i of B, chains joined
    a1, b1 = report([4, 1], chain_seed=1), report([3, 1, 0], chain_seed=1)
    joined = ce.compare([a, a1], [b, b1], ["bc"])
    assert joined["methods"]["bc"] == stats.paired_difference([2, 0, 5, 4, 1], [1, 0, 3, 3, 1])
    assert joined["chain_seed"] == [0, 1]
    pa1, pb1 = tmp_path / "a1.json", tmp_path / "b1.json"
    pa1.write_text(json.dumps(a1))
    pb1.write_text(json.dumps(b1))
    ce.main([f"{pa},{pa1}", f"{pb},{pb1}", "--methods", "bc", "--out", str(tmp_path / "j.json")])
    assert json.loads((tmp_path / "j.json").read_text())["methods"]["bc"] == joined["methods"]["bc"]
    with pytest.raises(ValueError, match="as many reports"):
        ce.compare([a, a1], [b])
    with pytest.raises(ValueError, match="listed twice"):
        ce.compare([a, a], [b, b])
    with pytest.raises(ValueError, match="chain_seed"):
        ce.compare([a, a1], [b1, b])
    # the machine: unknown when a report predates the record or one of its fields, else whether all
    # reports share it (the vector extension included: one model name covers AVX2 and AVX-512 hosts)
    from clover_jax.host import host_description, vector_extension

    here = host_description()
    assert set(here) == {"cpu", "isa", "cores", "python", "jax", "jaxlib", "mujoco", "xla_flags"}
    assert here["jax"] and here["cores"] >= 1
    assert vector_extension({"fpu", "avx", "avx2", "avx512f"}) == "avx512f"
    assert vector_extension({"fpu", "avx", "avx2"}) == "avx2" and vector_extension({"fpu"}) is None
    assert res["same_host"] is None and res["same_lookup_data"] is None
    assert ce.compare(dict(a, host=here), dict(b, host=here))["same_host"] is True
    assert ce.compare(dict(a, host=here), dict(b, host={**here, "cpu": "another CPU"}))["same_host"] is False
    assert ce.compare(dict(a, host=here), dict(b, host={**here, "isa": "avx2" if here["isa"] != "avx2" else "avx"})
                      )["same_host"] is False
    older = {k: v for k, v in here.items() if k not in ("isa", "xla_flags")}  # a report of before the fields
    assert ce.compare(dict(a, host=here), dict(b, host=older))["same_host"] is None
    # the lookup's data: whether the planners looked plans up in the same frames
    la, lb = {"path": "d", "fingerprint": "f1", "num_steps": 10, "num_segments": 2}, {"fingerprint": "f2"}
    assert ce.compare(dict(a, lookup_data=la), dict(b, lookup_data=la))["same_lookup_data"] is True
    assert ce.compare(dict(a, lookup_data=la), dict(b, lookup_data=lb))["same_lookup_data"] is False
    assert ce.compare(dict(a, lookup_data=la), dict(b, lookup_data=None))["same_lookup_data"] is None


def test_merged_sweep_points_must_share_chains_checkpoint_and_settings():
    """Points of separate runs merge into one grid (sorted by D_S), evaluation rows of the sweep's
    method included, other methods ignored; other chains, another IDM or another control setting
    are refused."""
    import copy

    from experiments.sweep_thresholds import merge_reports

    control = eval_config("cpu").control.to_dict()

    def point(d_s, succ, sha="abc"):
        return {"method": "clover_oracle", "d_s": d_s, "d_r": 1.0, "chain_successes": succ, "chain_set_sha256": sha,
                "avg_len": float(np.mean(succ)), "avg_len_ci": [0.0, 1.0]}

    def sweep(points, **cfg):
        return {"config": {"preset": "cpu", "scene": "D", "chain_seed": 0, "budget": 360, "control": dict(control),
                           "sweep": {"method": "clover_oracle"}, **cfg},
                "checkpoints": {"idm_ckpt": {"path": "x", "meta_sha256": "m1"}}, "num_chains": 2,
                "points": {f"d_s={p['d_s']:g},d_r=1": p for p in points}}

    a = sweep([point(0.05, [0, 1]), point(0.005, [0, 0])])
    ev = {"config": dict(a["config"]), "checkpoints": a["checkpoints"], "num_chains": 2,
          "methods": {"clover_oracle": point(0.02, [1, 2]), "open_loop_dt5": dict(point(0.02, [2, 2]), method="open_loop")}}
    merged = merge_reports([a, ev], ["a.json", "ev.json"])
    assert [g["d_s"] for g in merged["grid"]] == [0.005, 0.02, 0.05]
    assert merged["points"]["d_s=0.02,d_r=1"]["chain_successes"] == [1, 2]
    other_chains = sweep([point(0.03, [0, 0], sha="zzz")])
    with pytest.raises(ValueError, match="other chains"):
        merge_reports([a, other_chains], ["a.json", "b.json"])
    other_idm = copy.deepcopy(a)
    other_idm["checkpoints"]["idm_ckpt"]["meta_sha256"] = "m2"
    with pytest.raises(ValueError, match="another IDM"):
        merge_reports([a, other_idm], ["a.json", "b.json"])
    dwell = copy.deepcopy(a)
    dwell["config"]["control"]["min_dwell"] = 3
    with pytest.raises(ValueError, match="min_dwell"):
        merge_reports([a, dwell], ["a.json", "b.json"])
    clash = sweep([point(0.05, [1, 1])])
    with pytest.raises(ValueError, match="measured before with other results"):
        merge_reports([a, clash], ["a.json", "b.json"])
    # a report from before control.oracle_memory existed ran the memoryless oracle: it merges with
    # memoryless runs, not with runs at today's default (memory on)
    assert control["oracle_memory"] is True
    old = copy.deepcopy(a)
    del old["config"]["control"]["oracle_memory"]
    memoryless = sweep([point(0.03, [1, 0])])
    memoryless["config"]["control"]["oracle_memory"] = False
    assert "d_s=0.03,d_r=1" in merge_reports([old, memoryless], ["old.json", "b.json"])["points"]
    with pytest.raises(ValueError, match="oracle_memory"):
        merge_reports([old, sweep([point(0.03, [1, 0])])], ["old.json", "b.json"])


def test_sweep_merge_refuses_unreadable_and_foreign_report_files(tmp_path):
    """--merge names the file that is missing, not JSON, or neither a sweep nor an evaluation report."""
    from experiments.sweep_thresholds import main

    good = {"config": {}, "checkpoints": {}, "points": {}}
    (tmp_path / "good.json").write_text(json.dumps(good))
    (tmp_path / "broken.json").write_text("{not json")
    (tmp_path / "foreign.json").write_text(json.dumps({"config": {}, "checkpoints": {}, "rows": []}))
    (tmp_path / "list.json").write_text(json.dumps([good]))
    out = str(tmp_path / "out")
    for name, message in (("missing.json", "cannot read report"), ("broken.json", "cannot read report"),
                          ("foreign.json", "not a sweep or evaluation report"),
                          ("list.json", "not a sweep or evaluation report")):
        with pytest.raises(SystemExit, match=message) as e:
            main(["--merge", str(tmp_path / "good.json"), str(tmp_path / name), "--out", out])
        assert name in str(e.value)


def test_pool_evaluations_joins_chain_seeds_and_refuses_the_same_chains_twice(tmp_path):
    import copy
    import json

    from clover_jax.evaluation import stats
    from experiments import pool_evaluations as pe

    def report(seed, a, b, sha=None):
        meth = lambda s: {"chain_successes": s, "chain_set_sha256": sha or f"set{seed}"}
        return {"config": {"scene": "D", "chain_seed": seed, "budget": 360, "control": {"min_dwell": 5}},
                "checkpoints": {"idm_ckpt": {"path": "x", "meta_sha256": "m1"}},
                "methods": {"timeout": meth(a), "open_loop_dt5": meth(b)}}

    r1, r2 = report(1, [2, 0, 5], [1, 0, 3]), report(2, [4, 1], [4, 2])
    res = pe.pool([r1, r2], ["r1", "r2"], [("timeout", "open_loop_dt5")])
    assert res["methods"]["timeout"] == stats.bootstrap_chain_metrics([2, 0, 5, 4, 1])
    assert res["methods"]["timeout"]["avg_len"] == pytest.approx(12 / 5)
    pair = res["pairs"]["timeout:open_loop_dt5"]
    assert pair == stats.paired_difference([2, 0, 5, 4, 1], [1, 0, 3, 4, 2])
    assert (pair["chains_a_longer"], pair["chains_b_longer"]) == (2, 1)
    assert [r["num_chains"] for r in res["reports"]] == [3, 2]
    with pytest.raises(ValueError, match="count them twice"):
        pe.pool([r1, report(1, [2, 0, 5], [1, 0, 3])], ["r1", "again"])
    other = copy.deepcopy(r2)
    other["config"]["control"]["min_dwell"] = 1
    with pytest.raises(ValueError, match="control"):
        pe.pool([r1, other], ["r1", "other"])
    other = copy.deepcopy(r2)
    other["checkpoints"]["idm_ckpt"]["meta_sha256"] = "m2"
    with pytest.raises(ValueError, match="other checkpoints"):
        pe.pool([r1, other], ["r1", "other"])
    with pytest.raises(ValueError, match="at least two"):
        pe.pool([r1], ["r1"])
    with pytest.raises(ValueError, match="'bc' not in r1"):
        pe.pool([r1, r2], ["r1", "r2"], [("bc", "timeout")])
    p1, p2 = tmp_path / "1.json", tmp_path / "2.json"
    p1.write_text(json.dumps(r1))
    p2.write_text(json.dumps(r2))
    pe.main([str(p1), str(p2), "--pair", "timeout:open_loop_dt5", "--out", str(tmp_path / "pool.json")])
    assert json.loads((tmp_path / "pool.json").read_text())["pairs"]["timeout:open_loop_dt5"] == pair


def test_the_default_checkpoints_are_committed_and_of_their_kind():
    """Every script's default model (clover_jax.configs.defaults) is a committed, self-describing
    checkpoint of the kind it stands for, and the evaluation config uses the same three."""
    from clover_jax.configs import defaults
    from clover_jax.training.checkpoint import read_meta, resolve_checkpoint_dir

    want = {defaults.IDM_CHECKPOINT: ("build_policy", "idm"), defaults.BC_CHECKPOINT: ("build_policy", "bc"),
            defaults.PLANNER_CHECKPOINT: ("build_planner", None)}
    for path, (builder, kind) in want.items():
        meta = read_meta(resolve_checkpoint_dir(path, path))
        assert meta["builder"].endswith(builder) and meta["config"]["model"].get("kind") == kind, path
        assert meta["dataset_stats"], path
    c = eval_config("cpu")
    assert (c.idm_ckpt, c.bc_ckpt, c.planner_ckpt) == (defaults.IDM_CHECKPOINT, defaults.BC_CHECKPOINT,
                                                        defaults.PLANNER_CHECKPOINT)
