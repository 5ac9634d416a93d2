"""Oracle visual planner: sub-goal frames rendered from the scripted expert's future.

The planner interface the closed-loop controller uses (the video-diffusion planner implements the
same one):

    plan(params, task_ids int32 [B], states State [B], rng [B, 2] per-episode keys)
        -> {"rgb": uint8 [B, K, H, W, 3], "depth": float32 [B, K, H, W] (metres)}

with `planner.params` the planner's own parameters (None here: the oracle has none).

`OraclePlanner` rolls a copy of each episode's env state forward with the task's scripted expert
for K * stride control steps and keeps the frames at steps stride, 2 stride, ..., K stride (the
same spacing as the planner's training clips). Env states are immutable pytrees, so "copying" is
free and the episodes themselves do not move. After the expert reaches oracle success its state is
frozen, so the remaining sub-goals repeat the finished scene. It is the upper bound for a learned
planner and what tests the policy and the controller without one.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from clover_jax.envs.env import PlayTableEnv, State
from clover_jax.envs.experts import ScriptedExpert
from clover_jax.envs.rollout import rollout_subtask


class OraclePlanner:
    """Expert-rollout sub-goals; see the module docstring. `env` must render images."""

    params = None

    def __init__(self, env: PlayTableEnv, num_frames: int = 8, stride: int = 5, expert: ScriptedExpert | None = None):
        if env.camera is None:
            raise ValueError("OraclePlanner needs an env with a camera (EnvConfig(image_size=...))")
        if num_frames < 1 or stride < 1:
            raise ValueError(f"num_frames and stride must be >= 1, got {num_frames}, {stride}")
        self.env, self.num_frames, self.stride = env, int(num_frames), int(stride)
        self.expert = expert or ScriptedExpert(env)

    def plan(self, params, task_ids: jax.Array, states: State, rng: jax.Array | None = None) -> dict:
        """Batched: task_ids [B], states [B] -> rgb [B, K, H, W, 3], depth [B, K, H, W]: the expert's
        frames after steps stride, 2 stride, ..., K stride (frozen after its success)."""
        del params, rng  # no parameters; deterministic
        frames = lambda before, action, after, run, cs: (after.obs["rgb"], after.obs["depth"])
        _, (rgb, depth) = rollout_subtask(self.env, self.expert, jnp.asarray(task_ids, jnp.int32), states,
                                          budget=self.num_frames * self.stride, loop="scan", record=frames)
        pick = jnp.arange(1, self.num_frames + 1) * self.stride - 1
        return {"rgb": jnp.swapaxes(rgb[pick], 0, 1), "depth": jnp.swapaxes(depth[pick], 0, 1)}
