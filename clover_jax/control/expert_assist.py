"""A diagnostic beyond the paper: half of each action from the scripted expert, half from the policy.

`ExpertAssist(controller, expert, source)` wraps a batched controller (the FeedbackController of
Algorithm 1, any method row) and replaces one part of its action with what the task's scripted
expert commands in the same state:

  source "gripper"  arm (6-D relative pose) from the controller, gripper from the expert
  source "arm"      arm from the expert, gripper from the controller
  source "position" the arm's x, y, z from the expert, its rotation and the gripper from the controller
  source "rotation" the arm's roll, pitch, yaw from the expert, the rest from the controller
  source "yaw" / "roll_pitch"  those rotation channels alone from the expert

The expert runs its own waypoint program alongside the controller, started at each subtask's first
state (`init`) and stepped on every state the episode actually visits, so its gripper command is
the one its program holds at the arm's real position (a phase advances when the arm, whoever
moves it, reaches the phase's waypoint, or after the phase's step limit). It answers which half of
the action caps the closed loop: if the policy's arm with the expert's gripper reaches the
expert's average length, the gripper decisions are what fails, and the other way round.

The wrapped state is `AssistState(loop, expert)`; `loop_state(cs)` gives the inner controller's
state of either (the evaluation reads its counters from it).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

# each source: (the action channels it takes from the expert, what they are in words)
EXPERT_CHANNELS = {"gripper": ((6,), "gripper command"), "arm": (tuple(range(6)), "6-D arm action"),
                   "position": ((0, 1, 2), "arm position (x, y, z)"),
                   "rotation": ((3, 4, 5), "arm rotation (roll, pitch, yaw)"),
                   "yaw": ((5,), "arm yaw"), "roll_pitch": ((3, 4), "arm roll and pitch")}
SOURCES = tuple(EXPERT_CHANNELS)


@struct.dataclass
class AssistState:
    """loop: the wrapped controller's state; expert: the expert's per-episode state (leading axis [B])."""

    loop: Any
    expert: Any


def loop_state(cs):
    """The wrapped controller's state of an AssistState, anything else unchanged."""
    return cs.loop if isinstance(cs, AssistState) else cs


def check_source(source: str) -> str:
    if source not in SOURCES:
        raise ValueError(f"expert_assist must be one of {SOURCES} (or empty: off), got {source!r}")
    return source


class ExpertAssist:
    """See the module docstring. controller: batched (`init(params, task_ids, states, rng, **kw)`,
    `act(params, cs, states, running)`); expert: per-episode (`init(task_id, state)`,
    `act(es, state) -> (action [7], es)`, clover_jax.envs.experts.ScriptedExpert)."""

    batched = True

    def __init__(self, controller, expert, source: str):
        if not getattr(controller, "batched", False):
            raise ValueError("ExpertAssist wraps a batched controller (attribute batched = True)")
        self.controller, self.expert, self.source = controller, expert, check_source(source)
        self.params = controller.params
        self.planner = getattr(controller, "planner", None)  # what a report reads of the loop it wraps

    def init(self, params, task_ids, states, rng, **kwargs) -> AssistState:
        loop = self.controller.init(params, task_ids, states, rng, **kwargs)
        return AssistState(loop=loop, expert=jax.vmap(self.expert.init)(jnp.asarray(task_ids, jnp.int32), states))

    def act(self, params, cs: AssistState, states, running=None) -> tuple[jax.Array, AssistState]:
        action, loop = self.controller.act(params, cs.loop, states, running)
        expert_action, expert = jax.vmap(self.expert.act)(cs.expert, states)
        from_expert = jnp.isin(jnp.arange(action.shape[-1]), jnp.asarray(EXPERT_CHANNELS[self.source][0]))
        action = jnp.where(from_expert, expert_action.astype(action.dtype), action)
        return action, AssistState(loop=loop, expert=expert)
