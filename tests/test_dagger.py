"""Expert-relabelled on-policy data (data_pipelines.dagger): episode assembly, per-episode budgets,
and (slow) the whole collector on a tiny config with a tiny trained IDM."""
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.envs.rollout import rollout_subtask
from data_pipelines.dagger import _episodes_from_expert


def test_expert_episodes_keep_only_the_steps_each_row_ran():
    T, B = 5, 3
    obs = {"rgb": np.arange(T * B).reshape(T, B, 1, 1, 1).repeat(3, -1).astype(np.uint8),
           "depth": np.zeros((T, B, 1, 1), np.float32), "robot_obs": np.zeros((T, B, 15), np.float32),
           "scene_obs": np.zeros((T, B, 24), np.float32)}
    action = np.arange(T * B * 7, dtype=np.float32).reshape(T, B, 7)
    run = np.zeros((T, B), bool)
    run[:3, 0] = True  # row 0 ran 3 steps, row 2 all 5, row 1 none
    run[:, 2] = True
    eps = _episodes_from_expert(obs, action, run, [0, 2])
    assert [len(e["action"]) for e in eps] == [3, 5]
    np.testing.assert_array_equal(eps[0]["rgb"][:, 0, 0, 0], [0, 3, 6])
    np.testing.assert_array_equal(eps[1]["action"], action[:, 2])
    assert eps[0]["action"].dtype == np.float32


def test_per_episode_budgets_are_checked_before_anything_runs():
    class Batched:
        batched, params = True, None

    with pytest.raises(ValueError, match="loop='while'"):
        rollout_subtask(None, Batched(), jnp.zeros(2, jnp.int32), None, budget=jnp.array([1, 2]), loop="scan")
    with pytest.raises(ValueError, match=r"int array \[2\]"):
        rollout_subtask(None, Batched(), jnp.zeros(2, jnp.int32), None, budget=jnp.array([1, 2, 3]))


def _train_tiny_idm(workdir: str) -> None:
    """A tiny IDM (2 steps on synthetic data) written to `workdir`, for the collectors to act with."""
    from clover_jax.configs.policy import get_config as policy_config
    from experiments.train_policy import run

    pc = policy_config("tiny")
    pc.train.update(dict(num_steps=2, steps_per_call=2, batch_size=4, log_every=2, eval_every=2, eval_batches=1,
                         ckpt_every=2))
    run(pc, workdir, progress=False, tensorboard=False)


@pytest.mark.slow
def test_dagger_collects_expert_finishes_from_policy_states(tmp_path):
    """Tiny IDM (a few steps of training on synthetic data) acts, the expert finishes; the written
    episodes load as a FrameTable and mix into the policy's training source."""
    from clover_jax.data.loaders import FrameTable
    from data_pipelines import dagger

    _train_tiny_idm(str(tmp_path / "idm"))
    config = dagger.get_config("tiny")
    config.idm_ckpt = str(tmp_path / "idm")
    config.length_probs = (0.0, 1.0, 0.0, 0.0, 0.0)
    out = str(tmp_path / "dagger")
    stats = dagger.collect(config, out, progress=False)
    assert stats["subtasks"] >= 2 and stats["by_policy"] + stats["by_expert"] <= stats["subtasks"]
    with open(os.path.join(out, "dagger-train.json")) as f:
        assert json.load(f)["by_expert"] == stats["by_expert"]
    if stats["by_expert"]:
        table = FrameTable.load(out, "train", height=16, width=16)
        assert all(e.startswith("dagger-A-") for e in table.episode_ids)
        assert table.num_frames == stats["expert_steps"] and len(table.seg_start) == len(table.episode_ids)
    assert dagger.collect(config, out, progress=False) == {}  # complete: nothing to redo


def test_held_goal_label_commands_the_goal_tool_pose():
    """data_pipelines.held_goal_dagger's label: the action that moves the commanded pose (target
    frame) or the tool (tool frame) onto the goal frame's tool pose, clipped, angles wrapped; the
    gripper label is the goal's last gripper command."""
    from data_pipelines.held_goal_dagger import held_goal_label

    ro = np.zeros((2, 15), np.float32)
    ro[:, 0:3] = [[0.10, 0.0, 0.5], [0.0, 0.0, 0.5]]
    ro[:, 3:6] = [[0.0, 0.0, 3.13], [0.0, 0.0, 0.0]]
    goal = np.zeros((2, 15), np.float32)
    goal[:, 0:3] = [[0.11, 0.0, 0.5], [0.0, 0.5, 0.5]]
    goal[:, 3:6] = [[0.0, 0.0, -3.13], [0.0, 0.0, 0.02]]
    goal[:, 14] = [1.0, -1.0]
    info = {"target_pos": jnp.asarray(ro[:, 0:3]) + jnp.asarray([[0.005, 0.0, 0.0], [0.0, 0.0, 0.0]]),
            "target_euler": jnp.asarray(ro[:, 3:6])}
    a = np.asarray(held_goal_label(info, jnp.asarray(ro), jnp.asarray(goal), "target", 0.02, 0.05))
    np.testing.assert_allclose(a[0, :3], [0.25, 0.0, 0.0], atol=1e-5)  # 1 cm to go from a target 0.5 cm ahead
    np.testing.assert_allclose(a[0, 5], (2 * np.pi - 6.26) / 0.05, atol=1e-3)  # the short way across +-pi
    np.testing.assert_allclose(a[1, :6], [0.0, 1.0, 0.0, 0.0, 0.0, 0.4], atol=1e-5)  # clipped to 1
    np.testing.assert_array_equal(a[:, 6], [1.0, -1.0])
    t = np.asarray(held_goal_label(info, jnp.asarray(ro), jnp.asarray(goal), "tool", 0.02, 0.05))
    np.testing.assert_allclose(t[0, :3], [0.5, 0.0, 0.0], atol=1e-5)  # from the tool itself
    with pytest.raises(ValueError, match="unknown action frame"):
        held_goal_label(info, jnp.asarray(ro), jnp.asarray(goal), "world", 0.02, 0.05)


def test_held_goal_config_errors_are_clear():
    from data_pipelines.held_goal_dagger import check_config, get_config

    c = get_config("tiny")
    check_config(c)
    for key, bad in (("idm_steps", 0), ("rounds", 0), ("ahead_max", 0), ("action_noise", -0.1)):
        c2 = get_config("tiny")
        c2[key] = bad
        with pytest.raises(ValueError, match=key):
            check_config(c2)


@pytest.mark.slow
def test_held_goal_collector_writes_pairs_towards_one_goal(tmp_path):
    """Tiny IDM acts towards one fixed goal; each episode is its visited frames then the goal frame,
    the dataset records pair_goal 'last_frame', and a re-run has nothing to redo."""
    from clover_jax.data.loaders import FrameTable, PolicyPairLoader
    from data_pipelines import held_goal_dagger

    _train_tiny_idm(str(tmp_path / "idm"))
    config = held_goal_dagger.get_config("tiny")
    config.idm_ckpt = str(tmp_path / "idm")
    out = str(tmp_path / "held")
    stats = held_goal_dagger.collect(config, out, progress=False)
    n = config.rounds * config.episodes_per_scene
    assert stats["episodes"] == n
    table = FrameTable.load(out, "train", height=16, width=16)
    assert table.goal_last.all() and len(table.episode_ids) == n
    np.testing.assert_array_equal(table.seg_end - table.seg_start, config.idm_steps + 1)
    np.testing.assert_array_equal(table.action[table.seg_end - 1, :6], 0.0)  # at the goal: stay
    ld = PolicyPairLoader(table, 4, seed=0)
    assert ld.num_anchors == n * config.idm_steps
    with open(os.path.join(out, "held_goal-train.json")) as f:
        assert json.load(f)["episodes"] == n
    assert held_goal_dagger.collect(config, out, progress=False) == {}
