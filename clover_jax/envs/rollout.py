"""The one rollout primitive (a masked batched loop) and CALVIN's chain protocol, for any controller.

`rollout_subtask(env, controller, task_ids, states, budget=...)` runs a batch [B] of episodes on
one subtask each: every step the controller acts, the env steps, the oracle checks success;
an episode that succeeded, ran out of budget or is inactive is frozen (its state, controller
state and step count stop changing), so each episode's result equals a run alone. It is a
`lax.while_loop` that stops when no episode runs (loop="while"), or a fixed-length `lax.scan`
that also returns a per-step record (loop="scan"); `ChunkedRollout` drives the same loop from the
host in jitted chunks and restarts finished rows on their next subtask. The chain protocol
(`evaluate_chains`), the oracle planner, the evaluation methods, the expert benchmark, the DAgger
collector and the demonstration recorder (`clover_jax.envs.sequences`) all run on it.

Controllers are *batched* and take their parameters as arguments (brax's make_policy(params)
shape): `init(params, task_ids [B], states [B], rng, **settings) -> cstate` and
`act(params, cstate, states [B], running bool [B]) -> (actions [B, 7], cstate)`, called on the
whole batch so they can branch on batch-level conditions (plan only when some running episode
needs a plan). `controller.params` holds the parameters it was built with (a pytree; None when it
has none), which `rollout_subtask` passes unless given others: jitted with the parameters as an
argument, a new checkpoint of the same architecture is not a retrace.
A per-episode controller (`init(task_id, state)`, `act(cstate, state)`: the scripted experts) is
made batched by vmapping it: `as_batched(controller)`.
A subtask runs until the oracle reports success or the step budget (CALVIN: 360) runs out; a chain
of 5 subtasks stops at its first failure, and nothing is reset between subtasks.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.envs import chains as chains_lib
from clover_jax.envs import tasks
from clover_jax.envs.env import InitialCondition, PlayTableEnv, State


class _Vmapped:
    """A per-episode controller, vmapped over the batch (see `as_batched`)."""

    batched = True
    params = None

    def __init__(self, controller):
        self.controller = controller

    def __eq__(self, other):  # two wrappers of one controller are one program (jit's static arguments)
        return isinstance(other, _Vmapped) and other.controller is self.controller

    def __hash__(self):
        return hash((_Vmapped, id(self.controller)))

    def init(self, params, task_ids, states, rng=None):
        return jax.vmap(self.controller.init)(task_ids, states)

    def act(self, params, cstate, states, running=None):
        return jax.vmap(self.controller.act)(cstate, states)


def as_batched(controller):
    """`controller` if it is batched (attribute batched = True), else its vmapped version."""
    return controller if getattr(controller, "batched", False) else _Vmapped(controller)


@struct.dataclass
class SubtaskResult:
    """success: bool [B]; steps: int32 [B] steps taken (until success, else the budget); final: the
    States after the subtask (at the success step); controller: the controller's final state;
    tracks: clover_jax.evaluation.failures aggregates (track=True)."""

    success: jax.Array
    steps: jax.Array
    final: State
    controller: Any = None
    tracks: Any = None


def rollout_subtask(env: PlayTableEnv, controller, task_ids: jax.Array, states: State, budget: int | jax.Array = 360,
                    active: jax.Array | bool = True, rng: jax.Array | None = None, *, track: bool = False,
                    init_kwargs: dict | None = None, loop: str = "while",
                    record: Callable | None = None, params: Any = None) -> SubtaskResult | tuple[SubtaskResult, Any]:
    """Run one subtask for a batch [B] of episodes (see the module docstring).

    controller: batched or per-episode (wrapped with `as_batched`); active: which episodes run at
    all; rng: the controller's key (one, or per-episode keys [B, 2]); init_kwargs: per-episode
    controller settings for `init` (e.g. FeedbackController's d_s / d_r / timeout arrays [B]);
    track: fold every step into the failure-analysis aggregates (SubtaskResult.tracks);
    params: the controller's parameters (default: controller.params).
    budget: an int, or (loop "while" only) per-episode budgets int [B].
    loop "while" returns the SubtaskResult; loop "scan" runs exactly `budget` steps and returns
    (SubtaskResult, trajectory), the trajectory stacking `record(states_before, actions,
    states_after, running, controller_state_after)` over the steps ([budget, B, ...]; the "after"
    values already frozen; default record: (observation before the step, action, running))."""
    if loop not in ("while", "scan"):
        raise ValueError(f"loop must be 'while' or 'scan', got {loop!r}")
    if record is not None and loop != "scan":
        raise ValueError("record needs loop='scan' (a while loop has no per-step outputs)")
    controller = as_batched(controller)
    params = controller.params if params is None else params
    task_ids = jnp.asarray(task_ids, jnp.int32)
    b = task_ids.shape[0]
    if jnp.ndim(budget) != 0:
        if loop != "while":
            raise ValueError("per-episode budgets [B] need loop='while' (a scan has one length)")
        if jnp.shape(budget) != (b,):
            raise ValueError(f"budget must be an int or an int array [{b}], got shape {jnp.shape(budget)}")
        budget = jnp.asarray(budget, jnp.int32)
    active = jnp.broadcast_to(jnp.asarray(active), (b,))
    rng = jax.random.PRNGKey(0) if rng is None else rng
    init, start = _loop_init(env, controller, params, task_ids, states, rng, init_kwargs, track)
    running, advance = _loop_step(env, controller, params, task_ids, start, budget, active, track)
    if loop == "while":
        carry = jax.lax.while_loop(lambda c: jnp.any(running(c[2], c[3])), lambda c: advance(c)[0], init)
        traj = None
    else:
        record = record or default_record

        def body(c, _):
            c, (before, action, after, run, cs) = advance(c)
            return c, record(before, action, after, run, cs)

        carry, traj = jax.lax.scan(body, init, None, length=budget)
    result = _result(carry, active)
    return result if loop == "while" else (result, traj)


def default_record(before: State, action, after: State, run, cstate):
    """What a recording keeps per step by default: (observation before the step, action, running)."""
    return before.obs, action, run


def _loop_init(env, controller, params, task_ids, states, rng, init_kwargs, track):
    """The masked loop's carry (states, controller state, done, steps, tracks) before the first
    step, and the oracle's view of the start (what success is judged against)."""
    from clover_jax.evaluation import failures

    cstate = controller.init(params, task_ids, states, rng, **(init_kwargs or {}))
    start = jax.vmap(env.oracle_info)(states)
    tracks = failures.init_tracks(start) if track else None
    b = task_ids.shape[0]
    return (states, cstate, jnp.zeros((b,), bool), jnp.zeros((b,), jnp.int32), tracks), start


def _loop_step(env, controller, params, task_ids, start, budget, active, track):
    """(running(done, steps) -> bool [B], advance(carry) -> (carry, (before, action, after, run,
    cstate_after))): one step of the masked loop; rows not running are frozen."""
    from clover_jax.evaluation import failures

    oracle = jax.vmap(env.oracle_info)
    step = jax.vmap(env.step)
    success = jax.vmap(tasks.task_success)

    def running(done, steps):
        return active & ~done & (steps < budget)

    def advance(carry):
        st, cs, done, steps, tr = carry
        run = running(done, steps)
        action, cs_new = controller.act(params, cs, st, run)
        st_new = step(st, action)
        info = oracle(st_new)
        ok = success(task_ids, start, info)
        keep = lambda new, old: _where_rows(run, new, old)
        tr_new = failures.update_tracks(tr, start, info) if track else tr
        new = (keep(st_new, st), keep(cs_new, cs), done | (run & ok), steps + run.astype(jnp.int32), keep(tr_new, tr))
        return new, (st, action, new[0], run, new[1])

    return running, advance


def _where_rows(mask, new, old):
    """Per row of the batch: `new` where mask [B] holds, else `old` (pytrees of [B, ...] leaves)."""
    return jax.tree.map(lambda x, o: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, o), new, old)


def _result(carry, active) -> SubtaskResult:
    final, cs, done, steps, tracks = carry
    return SubtaskResult(success=done & active, steps=steps, final=final, controller=cs, tracks=tracks)


class ChunkedRollout:
    """`rollout_subtask`'s masked loop driven from the host in jitted chunks of `chunk` steps, with
    rows restartable on a new subtask between chunks: recordings of unknown length without a
    fixed-length scan's idle steps, and sequences of subtasks in which an episode that finished one
    starts its next at the following chunk instead of waiting for the slowest episode of the batch
    (the demonstration recorder, clover_jax.envs.sequences). Per row, the steps taken, the freezing
    and the results are those of rollout_subtask; a row that finished mid-chunk stays frozen until
    the chunk ends.

        roll = ChunkedRollout(env, controller, chunk=10, record=fn)
        carry, start = roll.init(task_ids, states, rng, init_kwargs={...})
        carry, traj, running = roll.advance(carry, task_ids, start, budget, active)
        carry, start = roll.restart(rows, carry, start, new_task_ids, rng, init_kwargs={...})

    carry: (states, controller state, done [B], steps [B], tracks); traj: the record pytree as
    numpy arrays [chunk, B, ...] (default record: observation before the step, action, running);
    running: bool [B] after the chunk. The three jitted programs compile once per batch shape."""

    def __init__(self, env: PlayTableEnv, controller, chunk: int = 10, record: Callable | None = None,
                 track: bool = False):
        if int(chunk) < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        self.env, self.controller = env, as_batched(controller)
        self.chunk, self.record, self.track = int(chunk), record or default_record, bool(track)
        self._init = jax.jit(self._init_impl)
        self._advance = jax.jit(self._chunk_impl)
        self._restart = jax.jit(self._restart_impl)

    def _init_impl(self, params, task_ids, states, rng, init_kwargs):
        return _loop_init(self.env, self.controller, params, task_ids, states, rng, init_kwargs, self.track)

    def _chunk_impl(self, params, carry, task_ids, start, budget, active):
        running, advance = _loop_step(self.env, self.controller, params, task_ids, start, budget, active, self.track)

        def body(c, _):
            c, (before, action, after, run, cs) = advance(c)
            return c, self.record(before, action, after, run, cs)

        carry, traj = jax.lax.scan(body, carry, None, length=self.chunk)
        return carry, traj, running(carry[2], carry[3])

    def _restart_impl(self, params, rows, carry, start, task_ids, rng, init_kwargs):
        fresh, fresh_start = self._init_impl(params, task_ids, carry[0], rng, init_kwargs)
        return _where_rows(rows, fresh, carry), _where_rows(rows, fresh_start, start)

    def _params(self, params):
        return self.controller.params if params is None else params

    def init(self, task_ids, states: State, rng=None, *, params=None, init_kwargs: dict | None = None):
        """(carry, start) for a batch beginning subtasks `task_ids` int [B] in `states`."""
        rng = jax.random.PRNGKey(0) if rng is None else rng
        return self._init(self._params(params), jnp.asarray(task_ids, jnp.int32), states, rng, init_kwargs or {})

    def advance(self, carry, task_ids, start, budget: int, active, *, params=None):
        """`chunk` more steps: (carry, traj numpy [chunk, B, ...], running numpy bool [B])."""
        task_ids = jnp.asarray(task_ids, jnp.int32)
        active = jnp.broadcast_to(jnp.asarray(active, bool), task_ids.shape)
        carry, traj, running = self._advance(self._params(params), carry, task_ids, start, jnp.int32(budget), active)
        return carry, jax.device_get(traj), np.asarray(running)

    def restart(self, rows, carry, start, task_ids, rng=None, *, params=None, init_kwargs: dict | None = None):
        """Rows `rows` (bool [B]) begin subtask task_ids[row] from where they are (controller
        re-initialised, step count 0, success judged from here); the other rows are unchanged."""
        rng = jax.random.PRNGKey(0) if rng is None else rng
        return self._restart(self._params(params), jnp.asarray(rows, bool), carry, start,
                             jnp.asarray(task_ids, jnp.int32), rng, init_kwargs or {})


# The chain protocol's programs, jitted once per (env, controller, settings) through JAX's own
# cache (static arguments hash by identity): a second evaluation with the same objects, e.g. a
# batched sweep beside its separate runs, neither retraces nor recompiles.
@partial(jax.jit, static_argnums=0)
def _reset_batch(env, keys, conditions):
    return jax.vmap(env.reset)(keys, conditions)


@partial(jax.jit, static_argnames=("env", "controller", "budget", "track", "loop", "record"))
def _chain_subtask(params, tid, st, act, key, kw, *, env, controller, budget, track, loop, record):
    return rollout_subtask(env, controller, tid, st, budget, act, key, track=track, init_kwargs=kw, loop=loop,
                           record=record, params=params)


def evaluate_chains(env: PlayTableEnv, controller: Controller, chains: list[chains_lib.Chain], rng: jax.Array,
                    budget: int = 360, batch_size: int = 64, progress: bool = True, on_subtask=None,
                    track: bool = False, row_params: dict | None = None,
                    chain_ids: np.ndarray | None = None, record=None) -> dict:
    """CALVIN's protocol over `chains`, batched. Returns dict(num_successes int[N], sr [5],
    avg_len, steps int[N, 5] (0 for subtasks never reached)), and with track=True also
    failures: one dict per failed subtask (chain, subtask, task, mode, wrong_object; modes in
    clover_jax.evaluation.failures.FAILURE_MODES).

    on_subtask(result, alive, idx): called after every batched subtask with its SubtaskResult
    (padded batch), alive bool [batch] (which rows ran it) and idx int [batch] (each row's chain;
    padding repeats the batch's last chain), e.g. to collect controller statistics.
    track: fill SubtaskResult.tracks for failure analysis.
    row_params: {name: array [N]} per-chain settings passed to the controller's init (the
    threshold sweep: chains x settings as one batch); each chain keeps its own reset key, so a
    chain repeated with several settings starts from the same state in every copy.
    Randomness is per chain, not per batch: chain i resets with fold_in(rng, chain_ids[i]) (default
    chain_ids = 0..N-1, so the first chains of a longer run start where a shorter run's do) and a
    batched controller gets per-episode keys [B, 2] derived from it and the subtask position.
    record: a `rollout_subtask` record function (before, action, after, run, cstate_after) ->
    pytree; the subtasks then run as fixed-length scans and out["recordings"][i] lists, per
    subtask chain i ran, its per-step pytree as numpy arrays [budget, ...] (for videos: keep the
    chains few)."""
    from tqdm import tqdm

    loop = "while" if record is None else "scan"
    controller = as_batched(controller)
    reset = partial(_reset_batch, env)
    sub = partial(_chain_subtask, env=env, controller=controller, budget=int(budget), track=bool(track), loop=loop,
                  record=record)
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
    recordings: list[list] = [[] for _ in range(n)]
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
            res = sub(controller.params, jnp.asarray(task_ids[pad, k]), st, jnp.asarray(alive), ctrl_keys,
                      {name: jnp.asarray(v[pad]) for name, v in row_params.items()})
            if record is not None:
                res, rec = res
                rec = jax.device_get(rec)
                for row in np.nonzero(alive[: len(idx)])[0]:
                    recordings[idx[row]].append(jax.tree.map(lambda x: x[:, row], rec))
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
    if record is not None:
        out["recordings"] = recordings
    return out


def _failure_records(res: SubtaskResult, failed: np.ndarray, idx: np.ndarray, k: int, task_ids: np.ndarray,
                     env: PlayTableEnv) -> list[dict]:
    """One dict per failed row: chain index, subtask position, task, failure mode, wrong_object."""
    from clover_jax.evaluation import failures

    if not failed.any():
        return []
    tracks = jax.device_get(res.tracks)
    final = jax.device_get(env.oracle_info(res.final))  # a selection of state.info: batched as it is
    out = []
    for row in np.nonzero(failed)[0]:
        name = tasks.TASK_NAMES[int(task_ids[idx[row], k])]
        mode, wrong = failures.classify_failure(name, jax.tree.map(lambda x: x[row], tracks),
                                                jax.tree.map(lambda x: x[row], final))
        out.append({"chain": int(idx[row]), "subtask": k, "task": name, "mode": mode, "wrong_object": wrong})
    return out
