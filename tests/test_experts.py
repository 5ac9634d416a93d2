"""Scripted experts solve their tasks from chain-protocol start states (one batched rollout
over all 34 tasks per scene), and the expert-driven chain protocol runs end to end."""

import numpy as np
import pytest

from benchmarks.expert_success import per_task_success
from clover_jax.envs import tasks


@pytest.fixture(scope="session")
def scene_a_results():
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
