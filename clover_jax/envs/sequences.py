"""Recorded multi-task sequences: a controller runs a list of subtasks back to back without reset
(moving to the next when the oracle reports success, giving up after a per-subtask budget), and
every step's observation and action is recorded. This is what demonstration data is made of.

One jitted `lax.scan` chunk advances a whole batch of sequences by `chunk` steps; the host loops
over chunks until every sequence has finished.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.envs import tasks
from clover_jax.envs.env import PlayTableEnv, State


@struct.dataclass
class SequenceState:
    """Per-episode progress. tasks: int32 [L] task ids (padded with -1); num_tasks: int32;
    segment: index of the current subtask; seg_steps: steps spent on it; done: finished (all
    subtasks succeeded, or one failed); failed: a subtask ran out of budget; noise_rng: key for
    action noise."""

    env: State
    controller: object
    start_info: dict
    tasks: jax.Array
    num_tasks: jax.Array
    segment: jax.Array
    seg_steps: jax.Array
    done: jax.Array
    failed: jax.Array
    noise_scale: jax.Array
    noise_rng: jax.Array


class SequenceRecorder:
    """Runs and records task sequences for one env with a controller (e.g. ScriptedExpert).

    Action noise: for episodes with noise_scale > 0, Gaussian noise of that std is added to the
    position/rotation part of the controller's action during the first `noise_fraction` of each
    subtask's budget, so the data contains states off the expert's path and the recoveries
    (the experts are closed-loop over waypoints and steer back). The executed (noisy) action is
    what gets recorded."""

    def __init__(self, env: PlayTableEnv, controller, budget: int = 240, chunk: int = 30, noise_steps: int = 40):
        self.env, self.controller = env, controller
        self.budget, self.chunk, self.noise_steps = budget, chunk, noise_steps
        self._init = jax.jit(jax.vmap(self._init_one))
        self._run_chunk = jax.jit(jax.vmap(self._chunk_one))

    def _init_one(self, rng, condition, task_list, num_tasks, noise_scale) -> SequenceState:
        k_reset, k_noise = jax.random.split(rng)
        st = self.env.reset(k_reset, condition)
        first = jnp.maximum(task_list[0], 0)
        return SequenceState(
            env=st, controller=self.controller.init(first, st), start_info=self.env.oracle_info(st),
            tasks=task_list, num_tasks=num_tasks, segment=jnp.int32(0), seg_steps=jnp.int32(0),
            done=num_tasks <= 0, failed=jnp.bool_(False), noise_scale=jnp.float32(noise_scale), noise_rng=k_noise,
        )

    def _step_one(self, s: SequenceState, _):
        task = jnp.maximum(s.tasks[s.segment], 0)
        action, cs = self.controller.act(s.controller, s.env)
        k, rng = jax.random.split(s.noise_rng)
        noisy = s.seg_steps < self.noise_steps
        noise = s.noise_scale * noisy * jax.random.normal(k, (7,)) * jnp.array([1, 1, 1, 1, 1, 1, 0.0])
        action = jnp.clip(action + noise, -1.0, 1.0)
        st = self.env.step(s.env, action)
        ok = tasks.task_success(task, s.start_info, self.env.oracle_info(st))
        seg_steps = s.seg_steps + 1
        timeout = ~ok & (seg_steps >= self.budget)
        nxt = s.segment + ok.astype(jnp.int32)
        finished = (nxt >= s.num_tasks) | timeout
        # start the next subtask from here when this one succeeded
        next_task = jnp.maximum(s.tasks[jnp.minimum(nxt, s.tasks.shape[0] - 1)], 0)
        new_cs = jax.lax.cond(ok & ~finished, lambda: self.controller.init(next_task, st), lambda: cs)
        new_start = jax.tree.map(lambda a, b: jnp.where(ok, a, b), self.env.oracle_info(st), s.start_info)
        record = {"obs": s.env.obs, "action": action, "segment": s.segment, "valid": ~s.done}
        new = s.replace(
            env=st, controller=new_cs, start_info=new_start, segment=jnp.minimum(nxt, s.num_tasks),
            seg_steps=jnp.where(ok, 0, seg_steps), done=finished, failed=timeout, noise_rng=rng,
        )
        # a finished episode stays frozen
        new = jax.tree.map(lambda a, b: jnp.where(s.done, b, a), new, s)
        return new, record

    def _chunk_one(self, s: SequenceState):
        return jax.lax.scan(self._step_one, s, None, length=self.chunk)

    def run(self, rngs, conditions, task_lists, num_tasks, noise_scales) -> list[dict]:
        """Run a batch of sequences to the end. Returns per episode a dict with numpy arrays
        `obs` (dict of [T, ...]), `action` [T, 7], `segment` [T] (subtask index per step) and
        `num_success` (int: how many subtasks succeeded; steps of a failed subtask are dropped)."""
        s = self._init(rngs, conditions, task_lists, num_tasks, noise_scales)
        chunks = []
        max_chunks = int(np.ceil(self.budget * task_lists.shape[1] / self.chunk)) + 1
        for _ in range(max_chunks):
            s, rec = self._run_chunk(s)
            chunks.append(jax.tree.map(np.asarray, rec))
            if bool(np.all(np.asarray(s.done))):
                break
        rec = jax.tree.map(lambda *x: np.concatenate(x, axis=1), *chunks)  # [B, T, ...]
        segment_final = np.asarray(s.segment)
        out = []
        for b in range(len(segment_final)):
            n_ok = int(segment_final[b])
            keep = rec["valid"][b] & (rec["segment"][b] < n_ok)
            out.append({
                "obs": {k: v[b][keep] for k, v in rec["obs"].items()},
                "action": rec["action"][b][keep],
                "segment": rec["segment"][b][keep],
                "num_success": n_ok,
            })
        return out
