"""A diagnostic beyond the paper: per-channel gains on a controller's 6-D arm action.

`ArmGain(controller, gains)` wraps a batched controller and multiplies channel i of every arm action
(x, y, z, roll, pitch, yaw) by gains[i], clipped to [-1, 1]; the gripper passes through. A gain of
0 drops a channel (the env then holds that part of its target pose), which asks whether the
policy's output on it helps at all, e.g. the yaw that the IDM barely sees at 64 px. The wrapped
controller's state is returned unchanged, so reports read its counters as without the wrapper.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def check_gains(gains) -> tuple:
    """`gains` as 6 finite floats, else a ValueError naming what was wrong."""
    g = tuple(float(x) for x in gains)
    if len(g) != 6 or not all(np.isfinite(g)):
        raise ValueError(f"control.arm_gain must be 6 finite numbers (x, y, z, roll, pitch, yaw), got {tuple(gains)}")
    return g


class ArmGain:
    """See the module docstring. controller: batched (`init(params, task_ids, states, rng, **kw)`,
    `act(params, cs, states, running) -> (action [B,7], cs)`)."""

    batched = True

    def __init__(self, controller, gains):
        if not getattr(controller, "batched", False):
            raise ValueError("ArmGain wraps a batched controller (attribute batched = True)")
        self.controller, self.gains = controller, check_gains(gains)
        self.params = controller.params
        self.planner = getattr(controller, "planner", None)  # what a report reads of the loop it wraps

    def init(self, params, task_ids, states, rng, **kwargs):
        return self.controller.init(params, task_ids, states, rng, **kwargs)

    def act(self, params, cs, states, running=None):
        action, cs = self.controller.act(params, cs, states, running)
        arm = jnp.clip(action[:, :6] * jnp.asarray(self.gains, action.dtype), -1.0, 1.0)
        return jnp.concatenate([arm, action[:, 6:]], axis=-1), cs
