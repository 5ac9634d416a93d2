"""Oracle visual planner: sub-goal frames rendered from the scripted expert's future.

The planner interface the closed-loop controller uses (the video-diffusion planner implements the
same one):

    plan(task_ids int32 [B], states State [B], rng [B, 2] per-episode keys)
        -> {"rgb": uint8 [B, K, H, W, 3], "depth": float32 [B, K, H, W] (metres)}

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

from clover_jax.envs import tasks
from clover_jax.envs.env import PlayTableEnv, State
from clover_jax.envs.experts import ScriptedExpert


class OraclePlanner:
    """Expert-rollout sub-goals; see the module docstring. `env` must render images."""

    def __init__(self, env: PlayTableEnv, num_frames: int = 8, stride: int = 5, expert: ScriptedExpert | None = None):
        if env.camera is None:
            raise ValueError("OraclePlanner needs an env with a camera (EnvConfig(image_size=...))")
        if num_frames < 1 or stride < 1:
            raise ValueError(f"num_frames and stride must be >= 1, got {num_frames}, {stride}")
        self.env, self.num_frames, self.stride = env, int(num_frames), int(stride)
        self.expert = expert or ScriptedExpert(env)

    def plan_one(self, task_id: jax.Array, state: State) -> dict:
        """One episode: rgb uint8 [K, H, W, 3], depth float32 [K, H, W]."""
        env, expert = self.env, self.expert
        es = expert.init(task_id, state)
        start = env.oracle_info(state)

        def body(carry, _):
            st, es, done = carry
            action, es_new = expert.act(es, st)
            st_new = env.step(st, action)
            ok = tasks.task_success(task_id, start, env.oracle_info(st_new))
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
            st, es = keep(st_new, st), keep(es_new, es)
            return (st, es, done | ok), (st.obs["rgb"], st.obs["depth"])

        _, (rgb, depth) = jax.lax.scan(body, (state, es, jnp.bool_(False)), None,
                                       length=self.num_frames * self.stride)
        pick = jnp.arange(1, self.num_frames + 1) * self.stride - 1
        return {"rgb": rgb[pick], "depth": depth[pick]}

    def plan(self, task_ids: jax.Array, states: State, rng: jax.Array | None = None) -> dict:
        """Batched: task_ids [B], states [B] -> rgb [B, K, H, W, 3], depth [B, K, H, W]."""
        del rng  # deterministic
        return jax.vmap(self.plan_one)(jnp.asarray(task_ids, jnp.int32), states)
