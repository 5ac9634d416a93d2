"""Oracle visual planner: sub-goal frames rendered from the scripted expert's future.

The planner interface the closed-loop controller uses (the video-diffusion planner implements the
same one):

    plan(params, task_ids int32 [B], states State [B], rng [B, 2] per-episode keys)
        -> {"rgb": uint8 [B, K, H, W, 3], "depth": float32 [B, K, H, W] (metres)}

This one also returns "tool_state": float32 [B, K, 4], the expert's tool position and gripper
opening at each sub-goal (`gives_tool_state = True`; closed_loop.tool_state), which only the
controller's oracle reach test (reach_query "tool", a diagnostic) reads.

with `planner.params` the planner's own parameters (None here: the oracle has none).

`OraclePlanner` rolls a copy of each episode's env state forward with the task's scripted expert
for K * stride control steps and keeps the frames at steps stride, 2 stride, ..., K stride (the
same spacing as the planner's training clips). Env states are immutable pytrees, so "copying" is
free and the episodes themselves do not move. After the expert reaches oracle success its state is
frozen, so the remaining sub-goals repeat the finished scene. It is the upper bound for a learned
planner and what tests the policy and the controller without one.

Program memory (`memory=True`, beyond the paper; off by default here, on in experiments.evaluate's
config, `control.oracle_memory`). Without it every plan starts
the expert's waypoint program afresh from the plan's state (phase 0: e.g. "above the block, gripper
open"), so a plan made mid-subtask (every K sub-goals, or on D_R) shows the expert start the
task over: a block already in the hand is let go and approached again. With memory the planner
keeps one shadow expert per episode, started at the subtask's first state and stepped on every
state the episode really visits (`update_memory`, called by the controller each step; its action is
discarded, its phases advance when the arm, whoever moves it, reaches their waypoints or after
their step limits), and each plan continues that program from the current state. The protocol
the controller uses for a planner with memory:

    has_memory = True
    init_memory(task_ids [B], states [B]) -> memory (pytree, leading axis [B])
    update_memory(memory, states [B]) -> memory
    plan(params, task_ids, states, rng, memory=memory)

A planner whose `has_memory` is false or absent (the diffusion planner, this one with
memory=False) is called without it.

Plan requests (`replan_on_retry=True`, beyond the paper, off; needs memory): when a shadow expert
starts its program over (its lift ended without success, or with the expert's regrasp_on_miss a
grasp closed on nothing), the frames of the plan in force show a future that program no longer
follows. The planner then asks the controller for a new plan at the next step:

    requests_plans = True
    plan_requested(memory_before, memory_after) -> bool [B]
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from clover_jax.control.closed_loop import tool_state
from clover_jax.envs.env import PlayTableEnv, State
from clover_jax.envs.experts import ScriptedExpert
from clover_jax.envs.rollout import rollout_subtask


class OraclePlanner:
    """Expert-rollout sub-goals; see the module docstring. `env` must render images."""

    params = None
    gives_tool_state = True

    def __init__(self, env: PlayTableEnv, num_frames: int = 8, stride: int = 5, expert: ScriptedExpert | None = None,
                 memory: bool = False, replan_on_retry: bool = False):
        if env.camera is None:
            raise ValueError("OraclePlanner needs an env with a camera (EnvConfig(image_size=...))")
        if num_frames < 1 or stride < 1:
            raise ValueError(f"num_frames and stride must be >= 1, got {num_frames}, {stride}")
        if replan_on_retry and not memory:
            raise ValueError("replan_on_retry needs memory=True: the shadow experts' retries are what it reacts to")
        self.env, self.num_frames, self.stride = env, int(num_frames), int(stride)
        self.expert = expert or ScriptedExpert(env)
        self.has_memory = bool(memory)
        self.requests_plans = bool(replan_on_retry)

    def init_memory(self, task_ids: jax.Array, states: State):
        """The shadow experts' programs [B], started at the subtask's first states."""
        return jax.vmap(self.expert.init)(jnp.asarray(task_ids, jnp.int32), states)

    def update_memory(self, memory, states: State):
        """The shadow experts stepped on the states the episodes visit now (actions discarded)."""
        return jax.vmap(self.expert.act)(memory, states)[1]

    def plan_requested(self, memory_before, memory_after) -> jax.Array:
        """bool [B]: the shadow expert started its program over on this step (a retry)."""
        return memory_after.replans > memory_before.replans

    def plan(self, params, task_ids: jax.Array, states: State, rng: jax.Array | None = None, memory=None) -> dict:
        """Batched: task_ids [B], states [B] -> rgb [B, K, H, W, 3], depth [B, K, H, W], tool_state
        [B, K, 4]: the expert's frames (and tool states) after steps stride, 2 stride, ...,
        K stride (frozen after its success); with
        `memory` (the shadow experts' programs [B]) the expert continues those programs instead of
        starting its own."""
        del params, rng  # no parameters; deterministic
        if memory is not None and not self.has_memory:
            raise ValueError("plan got an expert memory, but this OraclePlanner was built with memory=False")
        if memory is None and self.has_memory:
            raise ValueError("this OraclePlanner has program memory: pass memory= (from init_memory / update_memory)")
        frames = lambda before, action, after, run, cs: (after.obs["rgb"], after.obs["depth"],
                                                         tool_state(after.info["robot_obs"]))
        expert, kwargs = (self.expert, None) if memory is None else (_ResumedExpert(self.expert), {"memory": memory})
        _, (rgb, depth, tool) = rollout_subtask(self.env, expert, jnp.asarray(task_ids, jnp.int32), states,
                                          budget=self.num_frames * self.stride, loop="scan", record=frames,
                                          init_kwargs=kwargs)
        pick = jnp.arange(1, self.num_frames + 1) * self.stride - 1
        return {"rgb": jnp.swapaxes(rgb[pick], 0, 1), "depth": jnp.swapaxes(depth[pick], 0, 1),
                "tool_state": jnp.swapaxes(tool[pick], 0, 1)}


class _ResumedExpert:
    """A batched controller that continues given expert programs (ExpertState [B]) instead of
    starting new ones."""

    batched = True
    params = None

    def __init__(self, expert: ScriptedExpert):
        self.expert = expert

    def init(self, params, task_ids, states, rng, memory):
        del params, task_ids, states, rng
        return memory

    def act(self, params, es, states, running=None):
        del params, running
        return jax.vmap(self.expert.act)(es, states)
