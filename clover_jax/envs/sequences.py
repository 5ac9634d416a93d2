"""Recorded multi-task sequences: a controller runs a list of subtasks back to back without reset
(moving to the next when the oracle reports success, giving up after a per-subtask budget), and
every step's observation and action is recorded. This is what demonstration data is made of.

The batch runs on the rollout primitive (`clover_jax.envs.rollout.ChunkedRollout`: the masked loop
of `rollout_subtask` in jitted chunks of `chunk` steps); an episode that finished a subtask starts
its next one, from where it is, at the following chunk.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.envs.env import PlayTableEnv
from clover_jax.envs.rollout import ChunkedRollout, as_batched

# the arm dimensions action noise perturbs (x, y, z, roll, pitch, yaw; not the gripper)
_NOISE_MASK = np.array([1, 1, 1, 1, 1, 1, 0], np.float32)


@struct.dataclass
class NoisyState:
    """inner: the wrapped controller's state; rng: per-episode noise keys [B, 2] (carried from one
    subtask to the next); scale: noise std [B]; steps: steps taken on this subtask [B]."""

    inner: Any
    rng: jax.Array
    scale: jax.Array
    steps: jax.Array


class ActionNoise:
    """A batched controller: `controller`'s action plus Gaussian noise of per-episode std `scale`
    on the six arm dimensions during the first `noise_steps` steps of each subtask, clipped to
    [-1, 1]. init(params, task_ids, states, rng [B, 2], scale [B]); the keys advance one split per
    step the episode runs."""

    batched = True

    def __init__(self, controller, noise_steps: int):
        self.inner = as_batched(controller)
        self.params = self.inner.params
        self.noise_steps = int(noise_steps)

    def init(self, params, task_ids, states, rng, scale) -> NoisyState:
        inner = self.inner.init(params, task_ids, states, None)
        return NoisyState(inner=inner, rng=rng, scale=jnp.asarray(scale, jnp.float32),
                          steps=jnp.zeros(task_ids.shape, jnp.int32))

    def act(self, params, cs: NoisyState, states, running=None):
        action, inner = self.inner.act(params, cs.inner, states, running)
        keys = jax.vmap(jax.random.split)(cs.rng)  # [B, 2, 2]
        k, rng = keys[:, 0], keys[:, 1]
        gauss = jax.vmap(lambda key: jax.random.normal(key, (7,)))(k)
        on = (cs.steps < self.noise_steps).astype(jnp.float32)
        action = jnp.clip(action + cs.scale[:, None] * on[:, None] * gauss * jnp.asarray(_NOISE_MASK), -1.0, 1.0)
        return action, cs.replace(inner=inner, rng=rng, steps=cs.steps + 1)


class SequenceRecorder:
    """Runs and records task sequences for one env with a controller (e.g. ScriptedExpert).

    Action noise: for episodes with noise_scale > 0, Gaussian noise of that std is added to the
    position/rotation part of the controller's action during the first `noise_steps` steps of
    each subtask, so the data contains states off the expert's path and the recoveries (the
    experts are closed-loop over waypoints and steer back). The executed (noisy) action is what
    gets recorded."""

    def __init__(self, env: PlayTableEnv, controller, budget: int = 240, chunk: int = 10, noise_steps: int = 40):
        self.env, self.controller = env, ActionNoise(controller, noise_steps)
        self.budget, self.chunk, self.noise_steps = int(budget), int(chunk), int(noise_steps)
        # reset(rngs [B, 2], conditions batched) -> (states [B], noise keys [B, 2]): the batch's
        # initial states as `run` draws them (one jitted program, shared with replays of the data)
        self._rollout = ChunkedRollout(env, self.controller, chunk=chunk, record=_record)
        self.reset = jax.jit(jax.vmap(self._reset_one))

    def _reset_one(self, rng, condition):
        k_reset, k_noise = jax.random.split(rng)
        return self.env.reset(k_reset, condition), k_noise

    def run(self, rngs, conditions, task_lists, num_tasks, noise_scales) -> list[dict]:
        """Run a batch of sequences to the end. rngs [B, 2]; conditions: batched InitialCondition;
        task_lists int [B, L] task ids padded with -1; num_tasks int [B]; noise_scales float [B].
        Returns per episode a dict with numpy arrays `obs` (dict of [T, ...]), `action` [T, 7],
        `segment` [T] (subtask index per step) and `num_success` (int: how many subtasks
        succeeded in a row; steps of a failed subtask are dropped)."""
        task_lists, num_tasks = np.asarray(task_lists), np.asarray(num_tasks)
        b, length = task_lists.shape
        rows = np.arange(b)
        segment = np.zeros(b, np.int64)

        def current_tasks():
            return np.maximum(task_lists[rows, np.minimum(segment, length - 1)], 0)

        states, noise_rng = self.reset(rngs, conditions)
        settings = {"scale": jnp.asarray(noise_scales, jnp.float32)}
        task_ids = current_tasks()
        carry, start = self._rollout.init(task_ids, states, noise_rng, init_kwargs=settings)
        active = num_tasks > 0
        done_pieces: list[list[dict]] = [[] for _ in range(b)]  # one per succeeded subtask
        open_chunks: list[list[dict]] = [[] for _ in range(b)]  # the current subtask's steps so far
        obs_keys: tuple = ()
        for _ in range(length * -(-self.budget // self.chunk)):
            if not active.any():
                break
            carry, traj, running = self._rollout.advance(carry, task_ids, start, self.budget, active)
            obs_keys = tuple(traj["obs"])
            for i in np.flatnonzero(active):
                keep = traj["run"][:, i]
                if keep.any():
                    open_chunks[i].append({"obs": {n: v[keep, i] for n, v in traj["obs"].items()},
                                           "action": traj["action"][keep, i]})
            finished = active & ~running
            succeeded = finished & np.asarray(carry[2])
            for i in np.flatnonzero(finished):
                if succeeded[i]:
                    done_pieces[i].append(_concat(open_chunks[i], obs_keys))
                open_chunks[i] = []
            segment += succeeded
            more = succeeded & (segment < num_tasks)
            active = (active & ~finished) | more
            if more.any():  # their next subtask starts from here, at the next chunk
                task_ids = current_tasks()
                carry, start = self._rollout.restart(more, carry, start, task_ids, carry[1].rng, init_kwargs=settings)
        if active.any():
            raise RuntimeError("sequence recording did not finish within its step bound (a bug)")
        out = []
        for i in range(b):
            segs = done_pieces[i]
            out.append({
                "obs": {n: np.concatenate([p["obs"][n] for p in segs]) for n in obs_keys} if segs else {},
                "action": np.concatenate([p["action"] for p in segs]) if segs else np.zeros((0, 7), np.float32),
                "segment": np.concatenate([np.full(len(p["action"]), j, np.int32) for j, p in enumerate(segs)])
                if segs else np.zeros((0,), np.int32),
                "num_success": len(segs),
            })
        return out


def _concat(chunks: list[dict], obs_keys: tuple) -> dict:
    return {"obs": {n: np.concatenate([c["obs"][n] for c in chunks]) for n in obs_keys},
            "action": np.concatenate([c["action"] for c in chunks])}


def _record(before, action, after, run, cstate):
    return {"obs": before.obs, "action": action, "run": run}
