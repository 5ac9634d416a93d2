"""The rollout primitive's chunked driver and the demonstration recorder on it, with a counting
stand-in env (no physics, compiles in seconds): ChunkedRollout gives rollout_subtask's results,
restarts only the rows it is told to, and the recorder chains subtasks, drops a failed one and
injects noise only where it should."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from clover_jax.envs import rollout as rollout_lib
from clover_jax.envs import tasks
from clover_jax.envs.sequences import SequenceRecorder


@struct.dataclass
class CounterState:
    obs: dict
    x: jax.Array


class CounterEnv:
    """x moves by action[0] per step; task t succeeds once x has moved t + 1 since the subtask began."""

    def reset(self, rng, x0):
        return CounterState(obs={"pos": jnp.reshape(x0, (1,))}, x=jnp.float32(x0))

    def step(self, st, action):
        x = st.x + action[0]
        return CounterState(obs={"pos": jnp.reshape(x, (1,))}, x=x)

    def oracle_info(self, st):
        return {"x": st.x}


class UnitSteps:
    """Per-episode controller: action[0] = 1 every step; its state counts its steps."""

    def init(self, task_id, state):
        return jnp.int32(0)

    def act(self, cs, state):
        return jnp.array([1.0, 0, 0, 0, 0, 0, 1.0]), cs + 1


@pytest.fixture(autouse=True)
def counter_success(monkeypatch):
    monkeypatch.setattr(tasks, "task_success", lambda task, start, end: end["x"] - start["x"] >= task + 1 - 1e-4)


def _states(xs):
    env = CounterEnv()
    return jax.vmap(env.reset)(jnp.zeros((len(xs), 2), jnp.uint32), jnp.asarray(xs, jnp.float32))


def test_chunked_rollout_matches_rollout_subtask_and_restarts_only_the_given_rows():
    env, ctrl = CounterEnv(), UnitSteps()
    tid = jnp.array([2, 5, 0], jnp.int32)  # done after 3, 6 (> budget 4: fails) and 1 steps
    active = jnp.array([True, True, False])
    ref = jax.jit(lambda s: rollout_lib.rollout_subtask(env, ctrl, tid, s, budget=4, active=active))(_states([0, 0, 0]))
    roll = rollout_lib.ChunkedRollout(env, ctrl, chunk=3)
    carry, start = roll.init(tid, _states([0, 0, 0]))
    carry, traj, running = roll.advance(carry, tid, start, 4, active)
    np.testing.assert_array_equal(running, [False, True, False])  # row 0 succeeded at step 3
    np.testing.assert_array_equal(traj[0]["pos"][:, :, 0],
                                  [[0, 0, 0], [1, 1, 0], [2, 2, 0]])  # the observation before each step
    carry, traj, running = roll.advance(carry, tid, start, 4, active)
    np.testing.assert_array_equal(running, [False, False, False])
    np.testing.assert_array_equal(traj[2], [[False, True, False], [False, False, False], [False, False, False]])
    np.testing.assert_array_equal(np.asarray(carry[3]), np.asarray(ref.steps))  # [3, 4, 0]
    np.testing.assert_array_equal(np.asarray(carry[2]) & np.asarray(active), np.asarray(ref.success))
    np.testing.assert_allclose(np.asarray(carry[0].x), np.asarray(ref.final.x))

    # row 0 begins task 1 (two steps) from x = 3; rows 1 and 2 are left as they are
    rows = jnp.array([True, False, False])
    carry, start = roll.restart(rows, carry, start, jnp.array([1, 5, 0]))
    np.testing.assert_array_equal(np.asarray(carry[3]), [0, 4, 0])
    np.testing.assert_allclose(np.asarray(start["x"]), [3, 0, 0])
    carry, traj, running = roll.advance(carry, jnp.array([1, 5, 0]), start, 4, jnp.array([True, False, False]))
    np.testing.assert_array_equal(np.asarray(carry[3]), [2, 4, 0])
    np.testing.assert_allclose(np.asarray(carry[0].x), [5, 4, 0])
    assert bool(carry[2][0]) and not running.any()
    with pytest.raises(ValueError, match="chunk"):
        rollout_lib.ChunkedRollout(env, ctrl, chunk=0)


def test_recorder_chains_subtasks_drops_a_failed_one_and_adds_noise_only_early():
    rec = SequenceRecorder(CounterEnv(), UnitSteps(), budget=8, chunk=2, noise_steps=2)
    task_lists = np.array([[1, 0, -1], [2, 9, 0], [0, -1, -1], [3, 0, 0], [4, -1, -1]], np.int32)
    num_tasks = np.array([2, 3, 1, 0, 1])
    out = rec.run(jax.random.split(jax.random.PRNGKey(0), 5), jnp.zeros(5, jnp.float32), task_lists, num_tasks,
                  jnp.array([0.0, 0.0, 0.5, 0.0, 0.5]))
    # episode 0: tasks of 2 and 1 steps; episode 1: 3 steps, then task 9 needs 10 > budget 8: only
    # its first subtask is kept; episodes 2 and 4: one noisy subtask; episode 3: no task at all
    assert [o["num_success"] for o in out] == [2, 1, 1, 0, 1]
    np.testing.assert_array_equal(out[0]["segment"], [0, 0, 1])
    np.testing.assert_allclose(out[0]["obs"]["pos"][:, 0], [0, 1, 2])  # continuous across the subtasks
    np.testing.assert_array_equal(out[1]["segment"], [0, 0, 0])
    np.testing.assert_allclose(out[0]["action"], np.tile([1.0, 0, 0, 0, 0, 0, 1.0], (3, 1)))
    noisy = out[2]["action"]
    assert noisy.shape[0] >= 1 and np.all(np.abs(noisy) <= 1.0) and noisy[0, 6] == 1.0  # gripper untouched
    assert not np.allclose(noisy[0, :6], [1.0, 0, 0, 0, 0, 0])  # noise in the first noise_steps steps
    assert out[3]["action"].shape == (0, 7) and out[3]["obs"] == {}
    late = out[4]["action"][2:]  # after noise_steps = 2 the expert's action as it is
    assert len(late) >= 3 and np.allclose(late, np.tile([1.0, 0, 0, 0, 0, 0, 1.0], (len(late), 1)))
    assert not np.allclose(out[4]["action"][:2, :6], np.tile([1.0, 0, 0, 0, 0, 0], (2, 1)))
