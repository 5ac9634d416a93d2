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
    tracks: Any = None  # clover_jax.evaluation.failures aggregates (run_subtask_batched, track=True)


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
                        active: jax.Array | bool = True, rng: jax.Array | None = None,
                        track: bool = False, init_kwargs: dict | None = None) -> SubtaskResult:
    """run_subtask for a batched controller: one `lax.while_loop` over the batch [B] that runs while
    any active episode is neither done nor out of budget; finished episodes are frozen (their state,
    controller state and step count stop changing), so the result per episode equals a run alone.
    track: also fold every step into the failure-analysis aggregates of
    clover_jax.evaluation.failures (SubtaskResult.tracks). init_kwargs: per-episode controller
    settings for `controller.init` (e.g. d_s / d_r / timeout arrays [B] of FeedbackController)."""
    from clover_jax.evaluation import failures
    task_ids = jnp.asarray(task_ids, jnp.int32)
    b = task_ids.shape[0]
    active = jnp.broadcast_to(jnp.asarray(active), (b,))
    rng = jax.random.PRNGKey(0) if rng is None else rng
    cstate = controller.init(task_ids, states, rng, **(init_kwargs or {}))
    start = jax.vmap(env.oracle_info)(states)
    step = jax.vmap(env.step)
    success = jax.vmap(tasks.task_success)

    def running(done, steps):
        return active & ~done & (steps < budget)

    def cond(carry):
        _, _, done, steps, _ = carry
        return jnp.any(running(done, steps))

    def body(carry):
        st, cs, done, steps, tr = carry
        run = running(done, steps)
        action, cs_new = controller.act(cs, st, run)
        st_new = step(st, action)
        info = jax.vmap(env.oracle_info)(st_new)
        ok = success(task_ids, start, info)
        keep = lambda new, old: jax.tree.map(
            lambda a, o: jnp.where(run.reshape((b,) + (1,) * (a.ndim - 1)), a, o), new, old)
        tr_new = failures.update_tracks(tr, start, info) if track else tr
        return keep(st_new, st), keep(cs_new, cs), done | (run & ok), steps + run.astype(jnp.int32), keep(tr_new, tr)

    tracks = failures.init_tracks(start) if track else None
    init = (states, cstate, jnp.zeros((b,), bool), jnp.zeros((b,), jnp.int32), tracks)
    final, cs, done, steps, tracks = jax.lax.while_loop(cond, body, init)
    return SubtaskResult(success=done & active, steps=steps, final=final, controller=cs, tracks=tracks)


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
                    budget: int = 360, batch_size: int = 64, progress: bool = True, on_subtask=None,
                    track: bool = False, row_params: dict | None = None,
                    chain_ids: np.ndarray | None = None) -> dict:
    """CALVIN's protocol over `chains`, batched. Returns dict(num_successes int[N], sr [5],
    avg_len, steps int[N, 5] (0 for subtasks never reached)), and with track=True also
    failures: one dict per failed subtask (chain, subtask, task, mode, wrong_object; modes in
    clover_jax.evaluation.failures.FAILURE_MODES).

    on_subtask(result, alive, idx): called after every batched subtask with its SubtaskResult
    (padded batch), alive bool [batch] (which rows ran it) and idx int [batch] (each row's chain;
    padding repeats the batch's last chain), e.g. to collect controller statistics.
    track: fill SubtaskResult.tracks for failure analysis (batched controllers only).
    row_params: {name: array [N]} per-chain settings passed to a batched controller's init (the
    threshold sweep: chains x settings as one batch); each chain keeps its own reset key, so a
    chain repeated with several settings starts from the same state in every copy.
    Randomness is per chain, not per batch: chain i resets with fold_in(rng, chain_ids[i]) (default
    chain_ids = 0..N-1, so the first chains of a longer run start where a shorter run's do) and a
    batched controller gets per-episode keys [B, 2] derived from it and the subtask position."""
    from tqdm import tqdm

    reset = jax.jit(jax.vmap(env.reset))
    if getattr(controller, "batched", False):
        sub = jax.jit(lambda tid, st, act, key, kw: run_subtask_batched(env, controller, tid, st, budget, act, key,
                                                                         track, kw))
    else:
        if track:
            raise ValueError("track=True needs a batched controller (attribute batched = True)")
        vsub = jax.jit(jax.vmap(lambda tid, st, act: run_subtask(env, controller, tid, st, budget, act)))
        if row_params:
            raise ValueError("row_params needs a batched controller (attribute batched = True)")
        sub = lambda tid, st, act, key, kw: vsub(tid, st, act)
    row_params = {k: np.asarray(v) for k, v in (row_params or {}).items()}
    for k, v in row_params.items():
        if v.shape != (len(chains),):
            raise ValueError(f"row_params[{k!r}] must have shape [{len(chains)}] (one per chain), got {v.shape}")
    task_ids = chains_lib.chain_task_ids(chains)
    n, length = task_ids.shape
    conds = [InitialCondition.from_numeric(chains_lib.numeric_state(c.initial_state)) for c in chains]
    successes = np.zeros(n, np.int32)
    steps = np.zeros((n, length), np.int32)
    failure_records = []
    chain_ids = np.arange(n) if chain_ids is None else np.asarray(chain_ids)
    if chain_ids.shape != (n,):
        raise ValueError(f"chain_ids must have shape [{n}], got {chain_ids.shape}")
    keys = jax.vmap(lambda i: jax.random.fold_in(rng, i))(jnp.asarray(chain_ids, jnp.uint32))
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
            ctrl_keys = jax.vmap(lambda key: jax.random.fold_in(key, 1 + k))(keys[pad])
            res = sub(jnp.asarray(task_ids[pad, k]), st, jnp.asarray(alive), ctrl_keys,
                      {name: jnp.asarray(v[pad]) for name, v in row_params.items()})
            ok = np.asarray(res.success)
            if on_subtask is not None:
                on_subtask(res, alive.copy(), pad)
            steps[idx, k] = np.where(alive[: len(idx)], np.asarray(res.steps)[: len(idx)], 0)
            if track:
                failure_records += _failure_records(res, alive[: len(idx)] & ~ok[: len(idx)], idx, k,
                                                    task_ids, env)
            alive = alive & ok
            successes[idx] += alive[: len(idx)]
            st = res.final
            bar.update(len(idx))
            bar.set_postfix(avg_len=f"{successes[:hi].mean():.2f}")
    bar.close()
    metrics = chains_lib.chain_metrics(successes)
    out = {"num_successes": successes, "sr": np.asarray(metrics["sr"]), "avg_len": float(metrics["avg_len"]),
           "steps": steps}
    if track:
        out["failures"] = failure_records
    return out


def _failure_records(res: SubtaskResult, failed: np.ndarray, idx: np.ndarray, k: int, task_ids: np.ndarray,
                     env: PlayTableEnv) -> list[dict]:
    """One dict per failed row: chain index, subtask position, task, failure mode, wrong_object."""
    from clover_jax.evaluation import failures

    if not failed.any():
        return []
    tracks = jax.device_get(res.tracks)
    final = jax.device_get(jax.vmap(env.oracle_info)(res.final))
    out = []
    for row in np.nonzero(failed)[0]:
        name = tasks.TASK_NAMES[int(task_ids[idx[row], k])]
        mode, wrong = failures.classify_failure(name, jax.tree.map(lambda x: x[row], tracks),
                                                jax.tree.map(lambda x: x[row], final))
        out.append({"chain": int(idx[row]), "subtask": k, "task": name, "mode": mode, "wrong_object": wrong})
    return out
