"""Expert rollouts as one `lax.scan`: a subtask is run until the oracle reports success or the
step budget runs out (CALVIN ends a subtask on success)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from clover_jax.envs import tasks
from clover_jax.envs.env import PlayTableEnv, State
from clover_jax.envs.experts import ScriptedExpert


@struct.dataclass
class SubtaskResult:
    """success: bool; steps: int32 steps taken until success (budget if none); final: the State
    after the subtask (frozen at the success step)."""

    success: jax.Array
    steps: jax.Array
    final: State


def run_expert_subtask(env: PlayTableEnv, expert: ScriptedExpert, task_id, state: State, budget: int = 360,
                       record: bool = False):
    """Run the task's expert from `state` for at most `budget` steps; stop (freeze) on success.

    Returns SubtaskResult, and when record=True also the per-step (obs, action, active) trajectory
    with leading axis [budget]; `active` marks steps taken before success."""
    es = expert.init(task_id, state)
    start = env.oracle_info(state)

    def body(carry, _):
        st, es, done, steps = carry
        action, es_new = expert.act(es, st)
        st_new = env.step(st, action)
        ok = tasks.task_success(es.task_id, start, env.oracle_info(st_new))
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
        st_out = keep(st_new, st)
        es_out = keep(es_new, es)
        out = (st.obs, action, ~done) if record else None
        return (st_out, es_out, done | ok, steps + (~done).astype(jnp.int32)), out

    (final, _, done, steps), traj = jax.lax.scan(body, (state, es, jnp.bool_(False), jnp.int32(0)), None, length=budget)
    result = SubtaskResult(success=done, steps=steps, final=final)
    return (result, traj) if record else result
