"""Subtask rollouts and CALVIN's chain protocol, for any controller.

A per-episode controller has `init(task_id, state) -> cstate` and `act(cstate, state) ->
(action [7], cstate)` (the scripted experts); the rollouts vmap it. A *batched* controller
(attribute `batched = True`, e.g. clover_jax.control.closed_loop.FeedbackController) has
`init(task_ids [B], states [B], rng)` and `act(cstate, states [B], active [B]) -> (actions [B, 7],
cstate)` and is called on the whole batch, so it can branch on batch-level conditions (plan only
when some still-running episode needs a plan) instead of computing both sides of every
per-episode branch.
A subtask runs until the oracle reports success or the step budget (CALVIN: 360) runs out; a chain
of 5 subtasks stops at its first failure, and nothing is reset between subtasks.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.envs import chains as chains_lib
from clover_jax.envs import tasks
from clover_jax.envs.env import InitialCondition, PlayTableEnv, State


class Controller(Protocol):
    def init(self, task_id: jax.Array, state: State) -> Any: ...

    def act(self, cstate: Any, state: State) -> tuple[jax.Array, Any]: ...


@struct.dataclass
class SubtaskResult:
    """success: bool; steps: int32 steps taken (until success, else the budget); final: the
    State after the subtask (the state at the success step)."""

    success: jax.Array
    steps: jax.Array
    final: State
    controller: Any = None  # the batched controller's final state (run_subtask_batched)


def run_subtask(env: PlayTableEnv, controller: Controller, task_id, state: State, budget: int = 360,
                active: jax.Array | bool = True) -> SubtaskResult:
    """Run one subtask with a `lax.while_loop` (stops early when done; batched under vmap it runs
    until every episode is done). An inactive episode takes no step and reports no success."""
    cstate = controller.init(jnp.asarray(task_id, jnp.int32), state)
    start = env.oracle_info(state)
    active = jnp.asarray(active)

    def cond(carry):
        _, _, done, steps = carry
        return active & ~done & (steps < budget)

    def body(carry):
        st, cs, _, steps = carry
        action, cs = controller.act(cs, st)
        st = env.step(st, action)
        ok = tasks.task_success(task_id, start, env.oracle_info(st))
        return st, cs, ok, steps + 1

    final, _, done, steps = jax.lax.while_loop(cond, body, (state, cstate, jnp.bool_(False), jnp.int32(0)))
    return SubtaskResult(success=done & active, steps=steps, final=final)


def run_subtask_batched(env: PlayTableEnv, controller, task_ids: jax.Array, states: State, budget: int = 360,
                        active: jax.Array | bool = True, rng: jax.Array | None = None) -> SubtaskResult:
    """run_subtask for a batched controller: one `lax.while_loop` over the batch [B] that runs while
    any active episode is neither done nor out of budget; finished episodes are frozen (their state,
    controller state and step count stop changing), so the result per episode equals a run alone."""
    task_ids = jnp.asarray(task_ids, jnp.int32)
    b = task_ids.shape[0]
    active = jnp.broadcast_to(jnp.asarray(active), (b,))
    rng = jax.random.PRNGKey(0) if rng is None else rng
    cstate = controller.init(task_ids, states, rng)
    start = jax.vmap(env.oracle_info)(states)
    step = jax.vmap(env.step)
    success = jax.vmap(tasks.task_success)

    def running(done, steps):
        return active & ~done & (steps < budget)

    def cond(carry):
        _, _, done, steps = carry
        return jnp.any(running(done, steps))

    def body(carry):
        st, cs, done, steps = carry
        run = running(done, steps)
        action, cs_new = controller.act(cs, st, run)
        st_new = step(st, action)
        ok = success(task_ids, start, jax.vmap(env.oracle_info)(st_new))
        keep = lambda new, old: jax.tree.map(
            lambda a, o: jnp.where(run.reshape((b,) + (1,) * (a.ndim - 1)), a, o), new, old)
        return keep(st_new, st), keep(cs_new, cs), done | (run & ok), steps + run.astype(jnp.int32)

    init = (states, cstate, jnp.zeros((b,), bool), jnp.zeros((b,), jnp.int32))
    final, cs, done, steps = jax.lax.while_loop(cond, body, init)
    return SubtaskResult(success=done & active, steps=steps, final=final, controller=cs)


def record_subtask(env: PlayTableEnv, controller: Controller, task_id, state: State, budget: int = 360):
    """Like run_subtask but a fixed-length `lax.scan` that also returns the trajectory:
    (SubtaskResult, (obs, action, valid)) with leading axis [budget]; `valid` marks the steps
    taken before success; after success the state is frozen."""
    cstate = controller.init(jnp.asarray(task_id, jnp.int32), state)
    start = env.oracle_info(state)

    def body(carry, _):
        st, cs, done, steps = carry
        action, cs_new = controller.act(cs, st)
        st_new = env.step(st, action)
        ok = tasks.task_success(task_id, start, env.oracle_info(st_new))
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
        out = (st.obs, action, ~done)
        return (keep(st_new, st), keep(cs_new, cs), done | ok, steps + (~done).astype(jnp.int32)), out

    init = (state, cstate, jnp.bool_(False), jnp.int32(0))
    (final, _, done, steps), traj = jax.lax.scan(body, init, None, length=budget)
    return SubtaskResult(success=done, steps=steps, final=final), traj


def evaluate_chains(env: PlayTableEnv, controller: Controller, chains: list[chains_lib.Chain], rng: jax.Array,
                    budget: int = 360, batch_size: int = 64, progress: bool = True, on_subtask=None) -> dict:
    """CALVIN's protocol over `chains`, batched. Returns dict(num_successes int[N], sr [5],
    avg_len, steps int[N, 5] (0 for subtasks never reached)).

    on_subtask(result, alive): called after every batched subtask with its SubtaskResult (padded
    batch) and alive bool [batch] (which rows ran it), e.g. to collect controller statistics."""
    from tqdm import tqdm

    reset = jax.jit(jax.vmap(env.reset))
    if getattr(controller, "batched", False):
        sub = jax.jit(lambda tid, st, act, key: run_subtask_batched(env, controller, tid, st, budget, act, key))
    else:
        vsub = jax.jit(jax.vmap(lambda tid, st, act: run_subtask(env, controller, tid, st, budget, act)))
        sub = lambda tid, st, act, key: vsub(tid, st, act)
    task_ids = chains_lib.chain_task_ids(chains)
    n, length = task_ids.shape
    conds = [InitialCondition.from_numeric(chains_lib.numeric_state(c.initial_state)) for c in chains]
    successes = np.zeros(n, np.int32)
    steps = np.zeros((n, length), np.int32)
    keys = jax.random.split(rng, n)
    bar = tqdm(total=n * length, desc="chains (subtasks)", disable=not progress, unit="subtask")
    for lo in range(0, n, batch_size):
        hi = min(n, lo + batch_size)
        idx = np.arange(lo, hi)
        pad = np.concatenate([idx, np.full(batch_size - len(idx), idx[-1])])  # fixed batch shape
        cond = jax.tree.map(lambda *x: jnp.stack(x), *[conds[i] for i in pad])
        st = reset(keys[pad], cond)
        alive = np.ones(batch_size, bool)
        alive[len(idx):] = False
        for k in range(length):
            res = sub(jnp.asarray(task_ids[pad, k]), st, jnp.asarray(alive), jax.random.fold_in(rng, lo * length + k))
            ok = np.asarray(res.success)
            if on_subtask is not None:
                on_subtask(res, alive.copy())
            steps[idx, k] = np.where(alive[: len(idx)], np.asarray(res.steps)[: len(idx)], 0)
            alive = alive & ok
            successes[idx] += alive[: len(idx)]
            st = res.final
            bar.update(len(idx))
            bar.set_postfix(avg_len=f"{successes[:hi].mean():.2f}")
    bar.close()
    metrics = chains_lib.chain_metrics(successes)
    return {"num_successes": successes, "sr": np.asarray(metrics["sr"]), "avg_len": float(metrics["avg_len"]), "steps": steps}
