"""Scripted experts solve their tasks from chain-protocol start states (one batched rollout
over all 34 tasks per scene), and the expert-driven chain protocol runs end to end."""

import numpy as np
import pytest

from benchmarks.expert_success import per_task_success
from clover_jax.compile_cache import xla_optimizations
from clover_jax.envs import tasks


@pytest.fixture(scope="session")
def scene_a_results():
    with xla_optimizations(True):  # ~1000 batched physics steps: worth XLA's optimisations
        return per_task_success("A", seeds=1, budget=240, seed=0)


def test_every_task_has_an_expert_episode(scene_a_results):
    assert set(scene_a_results) == set(tasks.TASK_NAMES)
    assert all(len(r["success"]) == 1 for r in scene_a_results.values()), "a setup (lift/stack) step failed"


def test_experts_solve_their_tasks_scene_a(scene_a_results):
    failed = [name for name, r in scene_a_results.items() if not r["success"].all()]
    # one seed per task: allow at most 2 of 34 failures (the full sweep measures >= 90% per task)
    assert len(failed) <= 2, f"experts failed on {failed}"


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["A", "B", "C", "D"])
def test_expert_sweep(scene):
    res = per_task_success(scene, seeds=10, budget=360, seed=1)
    rates = {k: v["success"].mean() for k, v in res.items()}
    low = {k: r for k, r in rates.items() if r < 0.9}
    assert not low, f"tasks under 90% on scene {scene}: {low}"


@pytest.mark.slow
def test_experts_solve_their_tasks_in_the_tool_frame_scene_a():
    """In the tool action frame (actions add to the tool's pose) at the scales the tool-frame data
    uses, the expert still pushes and pulls hard enough: its lead over the tool is speed x 0.1 m."""
    from clover_jax.envs.env import EnvConfig

    res = per_task_success("A", seeds=1, budget=240, seed=0,
                           env_config=EnvConfig(action_frame="tool", pos_scale=0.1, rot_scale=0.25))
    failed = [name for name, r in res.items() if not r["success"].all()]
    assert len(failed) <= 3, f"tool-frame experts failed on {failed}"


def test_regrasp_on_miss_replans_once_a_grasp_closes_on_nothing():
    """ScriptedExpert(regrasp_on_miss=True): past a grasp's close phase with the fingers shut on
    nothing, the expert starts its program over at once; not before the close, not in a task that
    pushes with a closed hand, not with the fingers apart, and never with the switch off."""
    import jax
    import jax.numpy as jnp

    from clover_jax.envs import layout
    from clover_jax.envs.env import EnvConfig, InitialCondition, PlayTableEnv
    from clover_jax.envs.experts import ScriptedExpert

    env = PlayTableEnv("A", EnvConfig())
    cond = InitialCondition.from_numeric(dict(led=0, lightbulb=0, slider="right", drawer="closed",
                                              block_location=[0, 0, 0]))
    apart = jax.jit(env.reset)(jax.random.PRNGKey(0), cond)
    assert float(apart.info["robot_obs"][layout.GRIPPER_WIDTH]) > layout.HOLD_MIN_WIDTH
    # the fingers as they stand after closing on nothing (the rule reads only their width)
    shut = apart.replace(info={**apart.info, "robot_obs": apart.info["robot_obs"].at[layout.GRIPPER_WIDTH].set(0.002)})

    regrasp, plain = ScriptedExpert(env, regrasp_on_miss=True), ScriptedExpert(env)
    lift, push = tasks.task_index("lift_red_block_table"), tasks.task_index("push_red_block_right")

    def after_one_step(expert, task, phase, state):
        es = expert.init(task, apart).replace(phase=jnp.int32(phase))
        return expert.act(es, state)[1]

    cases = [(lift, 3, shut), (lift, 1, shut), (lift, 3, apart), (push, 2, shut)]
    stack = lambda *xs: jax.tree.map(lambda *v: jnp.stack(v), *xs)
    tid, phase, state = jnp.asarray([c[0] for c in cases]), jnp.asarray([c[1] for c in cases]), stack(*[c[2] for c in cases])
    both = jax.jit(jax.vmap(lambda t, p, s: (after_one_step(regrasp, t, p, s), after_one_step(plain, t, p, s))))
    with_switch, without = jax.device_get(both(tid, phase, state))
    # lift: phases above (open), down (open), close, up (closed): a miss is seen in "up" (3) and later
    np.testing.assert_array_equal(with_switch.replans, [1, 0, 0, 0])
    assert with_switch.phase[0] == 0 and np.all(with_switch.phase[1:] >= [1, 3, 2])
    np.testing.assert_array_equal(without.replans, 0)
    assert without.phase[0] == 3
