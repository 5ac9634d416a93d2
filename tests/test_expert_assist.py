"""The expert-assist diagnostic (which action channels come from the expert, state bookkeeping) and the
evaluation settings it shares a check with (the env action frame)."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from clover_jax.control.expert_assist import AssistState, ExpertAssist, loop_state


@struct.dataclass
class _Count:
    n: jnp.ndarray


class _Policy:
    """Batched controller: arm action 0.1 * step count, gripper +1 (open)."""

    batched = True
    params = {"w": jnp.float32(1.0)}

    def init(self, params, task_ids, states, rng, scale=None):
        return _Count(n=jnp.zeros(task_ids.shape, jnp.int32))

    def act(self, params, cs, states, running=None):
        b = cs.n.shape[0]
        arm = jnp.full((b, 6), 0.1, jnp.float32) * (cs.n[:, None] + 1)
        return jnp.concatenate([arm, jnp.ones((b, 1))], -1), _Count(n=cs.n + 1)


class _Expert:
    """Per-episode expert: arm -0.5, gripper -1 (close), counts its calls per episode."""

    def init(self, task_id, state):
        return _Count(n=jnp.int32(0))

    def act(self, es, state):
        return jnp.concatenate([jnp.full((6,), -0.5), jnp.array([-1.0])]), _Count(n=es.n + 1)


def _run(source, steps=3):
    ctrl = ExpertAssist(_Policy(), _Expert(), source)
    states = {"x": jnp.zeros((4, 2))}
    cs = ctrl.init(ctrl.params, jnp.arange(4), states, None)
    for _ in range(steps):
        action, cs = ctrl.act(ctrl.params, cs, states, jnp.ones(4, bool))
    return np.asarray(action), cs


def test_gripper_from_the_expert_arm_from_the_policy():
    action, cs = _run("gripper")
    np.testing.assert_allclose(action[:, :6], 0.3, rtol=1e-6)  # the policy's third step
    np.testing.assert_array_equal(action[:, 6], -1.0)
    assert isinstance(cs, AssistState)
    np.testing.assert_array_equal(np.asarray(loop_state(cs).n), 3)
    np.testing.assert_array_equal(np.asarray(cs.expert.n), 3)  # the expert stepped on every state


def test_arm_from_the_expert_gripper_from_the_policy():
    action, _ = _run("arm")
    np.testing.assert_array_equal(action[:, :6], -0.5)
    np.testing.assert_array_equal(action[:, 6], 1.0)


def test_position_or_rotation_from_the_expert_the_rest_from_the_policy():
    action, _ = _run("position")
    np.testing.assert_array_equal(action[:, :3], -0.5)
    np.testing.assert_allclose(action[:, 3:6], 0.3, rtol=1e-6)
    np.testing.assert_array_equal(action[:, 6], 1.0)
    action, _ = _run("rotation")
    np.testing.assert_allclose(action[:, :3], 0.3, rtol=1e-6)
    np.testing.assert_array_equal(action[:, 3:6], -0.5)
    np.testing.assert_array_equal(action[:, 6], 1.0)
    action, _ = _run("yaw")
    np.testing.assert_allclose(action[:, :5], 0.3, rtol=1e-6)
    np.testing.assert_array_equal(action[:, 5], -0.5)
    action, _ = _run("roll_pitch")
    np.testing.assert_array_equal(action[:, 3:5], -0.5)
    np.testing.assert_allclose(action[:, [0, 1, 2, 5]], 0.3, rtol=1e-6)


def test_loop_state_passes_other_states_through_and_bad_sources_are_refused():
    plain = _Count(n=jnp.zeros(2))
    assert loop_state(plain) is plain
    with pytest.raises(ValueError, match="expert_assist must be one of"):
        ExpertAssist(_Policy(), _Expert(), "wrist")
    with pytest.raises(ValueError, match="batched controller"):
        ExpertAssist(_Expert(), _Expert(), "arm")


def test_evaluate_refuses_an_unknown_source_before_compiling():
    from clover_jax.configs.evaluation import get_config
    from experiments.evaluate import check_config

    cfg = get_config("tiny")
    cfg.control.expert_assist = "wrist"
    with pytest.raises(ValueError, match="expert_assist must be one of"):
        check_config(cfg)


def test_evaluate_refuses_an_unknown_action_frame_before_compiling():
    from clover_jax.configs.evaluation import get_config
    from experiments.evaluate import check_config

    cfg = get_config("tiny")
    cfg.action_frame = "world"
    with pytest.raises(ValueError, match="action_frame must be one of"):
        check_config(cfg)


def test_evaluate_refuses_idm_and_bc_of_different_action_spaces(tmp_path):
    import glob
    import json
    import shutil

    from clover_jax.configs.evaluation import get_config
    from experiments.evaluate import check_config

    bc = tmp_path / "bc"
    shutil.copytree("checkpoints/policy_bc_cpu", bc)
    (meta_file,) = glob.glob(str(bc / "*" / "meta" / "metadata"))
    with open(meta_file) as f:
        meta = json.load(f)
    meta["dataset_stats"].setdefault("dataset", {})["action_space"] = {"frame": "tool", "pos_scale": 0.1,
                                                                       "rot_scale": 0.25}
    with open(meta_file, "w") as f:
        json.dump(meta, f)
    cfg = get_config("tiny")
    cfg.methods, cfg.bc_ckpt = "clover_oracle,bc", str(bc)
    with pytest.raises(ValueError, match="IDM and BC checkpoints learned different action spaces"):
        check_config(cfg)
    cfg.methods = "bc"  # alone it is fine: its env is built in its own action space
    check_config(cfg)
    from clover_jax.control.closed_loop import env_config_from_checkpoint

    env_cfg = env_config_from_checkpoint(str(bc), "bc_ckpt")
    assert (env_cfg.action_frame, env_cfg.pos_scale, env_cfg.rot_scale, env_cfg.image_size) == ("tool", 0.1, 0.25, 64)
    assert env_config_from_checkpoint(str(bc), "bc_ckpt", image_size=16).image_size == 16


def test_evaluate_takes_the_first_chains_of_a_chain_file_and_refuses_a_bad_one(tmp_path):
    """A chain file replaces the seed's generated set; a chain that violates a task's precondition,
    or asking for more chains than the file holds, is refused before anything compiles."""
    import json

    from clover_jax.configs.evaluation import get_config
    from clover_jax.envs import chains as C
    from experiments.evaluate import check_config, evaluation_chains

    path = tmp_path / "chains.json"
    C.save_chains(str(path), C.generate_chains(6, seed=2))
    cfg = get_config("cpu")
    cfg.methods, cfg.chain_file, cfg.chains = "clover_oracle", str(path), 4
    chains, set_seed = evaluation_chains(cfg)
    assert chains == list(C.generate_chains(4, seed=2)) and set_seed is None
    check_config(cfg)
    cfg.chains = 7
    with pytest.raises(ValueError, match="holds 6"):
        check_config(cfg)
    doc = json.loads(path.read_text())
    doc["chains"][3]["tasks"] = doc["chains"][3]["tasks"][::-1]  # reversed: some precondition fails
    assert not C.is_valid_chain(C.Chain(C.generate_chains(6, seed=2)[3].initial_state,
                                        tuple(doc["chains"][3]["tasks"])))
    path.write_text(json.dumps(doc))
    cfg.chains = 4
    with pytest.raises(ValueError, match="chain 3: "):
        check_config(cfg)


def test_arm_gain_scales_each_arm_channel_and_passes_the_state_through():
    from clover_jax.control.arm_gain import ArmGain

    ctrl = ArmGain(_Policy(), (1, 1, 1, 1, 1, 0))
    assert ctrl.planner is None  # the wrapped loop's planner, passed on (a report reads its lookup)
    inner = _Policy()
    inner.planner = object()
    assert ArmGain(inner, (1,) * 6).planner is inner.planner
    assert ExpertAssist(inner, _Expert(), "arm").planner is inner.planner
    states = {"x": jnp.zeros((4, 2))}
    cs = ctrl.init(ctrl.params, jnp.arange(4), states, None)
    for _ in range(3):
        action, cs = ctrl.act(ctrl.params, cs, states, jnp.ones(4, bool))
    action = np.asarray(action)
    np.testing.assert_allclose(action[:, :5], 0.3, rtol=1e-6)  # the policy's third step
    np.testing.assert_array_equal(action[:, 5], 0.0)  # the yaw dropped
    np.testing.assert_array_equal(action[:, 6], 1.0)  # the gripper untouched
    assert isinstance(cs, _Count) and loop_state(cs) is cs
    big = ArmGain(_Policy(), (5, 1, 1, 1, 1, 1))
    a, _ = big.act(big.params, big.init(big.params, jnp.arange(4), states, None), states)
    np.testing.assert_allclose(np.asarray(a)[:, 0], 0.5, rtol=1e-6)
    a, _ = big.act(big.params, _Count(n=jnp.full(4, 2.0)), states)  # 0.3 x 5 clips to 1
    np.testing.assert_array_equal(np.asarray(a)[:, 0], 1.0)
    for bad in ((1, 1, 1), (1, 1, 1, 1, 1, float("nan"))):
        with pytest.raises(ValueError, match="arm_gain must be 6 finite numbers"):
            ArmGain(_Policy(), bad)
    with pytest.raises(ValueError, match="batched controller"):
        ArmGain(_Expert(), (1,) * 6)


def test_evaluate_refuses_bad_arm_gains_before_compiling():
    from clover_jax.configs.evaluation import get_config
    from experiments.evaluate import check_config

    cfg = get_config("cpu")
    cfg.control.arm_gain = (1.0, 1.0)
    with pytest.raises(ValueError, match="arm_gain must be 6 finite numbers"):
        check_config(cfg)
