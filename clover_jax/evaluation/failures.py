"""Why a subtask failed: per-step tracks of what the robot touched and moved, and a classifier.

While a subtask runs, `update_tracks` folds every step's oracle info (batched, leading axis [B])
into a few running aggregates (`init_tracks` starts them from the subtask's start info):

  touched          bool    [B, 3]  the robot touched block i at some step (red, blue, pink)
  max_rise         float32 [B, 3]  max height gain of block i over its start (m)
  max_disp         float32 [B, 3]  max distance of block i from its start position (m)
  min_tcp_dist     float32 [B, 3]  min distance of the tool centre point to block i (m)
  max_joint_change float32 [B, 4]  max |q - q_start| of slider, drawer, button, switch (m)

`classify_failure(task_name, tracks, final_info)` (numpy, one episode) names the failure mode of
a subtask that did not succeed, one of FAILURE_MODES, and says whether a non-target object was
disturbed (`wrong_object`). The thresholds below are chosen against the task oracle's (a lift needs
5 cm, a push 10 cm, the drawer 12 cm): they separate "never got there" from "got there and
botched it", not success from failure, which the oracle already decided.
"""
from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from clover_jax.envs import layout, tasks

FAILURE_MODES = (
    "never_reached_object",   # the robot never touched the object (block tasks)
    "grasp_missed",           # touched the block but never lifted it
    "dropped_or_misplaced",   # lifted the block, then let go of it without success
    "held_out_of_budget",     # still holding the lifted block when the budget ran out
    "pushed_too_little",      # touched / moved the block, not far enough or the wrong way
    "mechanism_untouched",    # slider / drawer / button / switch never moved
    "mechanism_partial",      # moved it, not far enough or the wrong way
)

_JOINTS = (layout.SLIDER, layout.DRAWER, layout.BUTTON, layout.SWITCH)
_JOINT_RANGE = np.array([layout.SLIDER_RANGE, layout.DRAWER_RANGE, layout.BUTTON_RANGE, layout.SWITCH_RANGE])
_MECH_OF_TASK = {"move_slider": 0, "open_drawer": 1, "close_drawer": 1, "turn_on_led": 2, "turn_off_led": 2,
                 "turn_on_lightbulb": 3, "turn_off_lightbulb": 3}
TOUCH_RISE = 0.02  # m: a block this far above its start was lifted
MOVED = 0.03  # m: a block displaced this far was disturbed
MECH_MOVED = 0.1  # fraction of a joint's range: the mechanism was moved
MECH_DISTURBED = 0.3  # fraction of range: a non-target mechanism was disturbed


def _blocks_xyz(scene_obs):
    return jnp.stack([scene_obs[..., layout.block_slice(i)][..., :3] for i in range(3)], axis=-2)


def init_tracks(start: dict) -> dict:
    """Aggregates at the start of a subtask (start: batched oracle info, leading axis [B])."""
    scene, robot = start["scene_obs"], start["robot_obs"]
    b = scene.shape[:-1]
    tcp = robot[..., layout.TCP_POS]
    return {
        "touched": start["block_contacts"][..., layout.CONTACT_ROBOT],
        "max_rise": jnp.zeros(b + (3,), jnp.float32),
        "max_disp": jnp.zeros(b + (3,), jnp.float32),
        "min_tcp_dist": jnp.linalg.norm(_blocks_xyz(scene) - tcp[..., None, :], axis=-1),
        "max_joint_change": jnp.zeros(b + (4,), jnp.float32),
    }


def update_tracks(acc: dict, start: dict, info: dict) -> dict:
    """Fold one step's oracle info into the aggregates (all arrays with leading axis [B])."""
    p0, p = _blocks_xyz(start["scene_obs"]), _blocks_xyz(info["scene_obs"])
    tcp = info["robot_obs"][..., layout.TCP_POS]
    q0 = jnp.stack([start["scene_obs"][..., j] for j in _JOINTS], axis=-1)
    q = jnp.stack([info["scene_obs"][..., j] for j in _JOINTS], axis=-1)
    return {
        "touched": acc["touched"] | info["block_contacts"][..., layout.CONTACT_ROBOT],
        "max_rise": jnp.maximum(acc["max_rise"], p[..., 2] - p0[..., 2]),
        "max_disp": jnp.maximum(acc["max_disp"], jnp.linalg.norm(p - p0, axis=-1)),
        "min_tcp_dist": jnp.minimum(acc["min_tcp_dist"], jnp.linalg.norm(p - tcp[..., None, :], axis=-1)),
        "max_joint_change": jnp.maximum(acc["max_joint_change"], jnp.abs(q - q0)),
    }


def _target_blocks(name: str) -> list[int]:
    for i, color in enumerate(layout.BLOCKS):
        if f"_{color}_" in name:
            return [i]
    return [0, 1, 2]  # place / stack / unstack / push_into_drawer: whichever block


def _mechanism(name: str) -> int | None:
    for prefix, j in _MECH_OF_TASK.items():
        if name.startswith(prefix):
            return j
    return None


def classify_failure(task_name: str, tracks: dict, final_info: dict) -> tuple[str, bool]:
    """(mode, wrong_object) for one failed subtask. tracks: one episode's aggregates (numpy, no
    batch axis); final_info: its oracle info at the end. Unknown task names raise ValueError."""
    tasks.task_index(task_name)
    mech = _mechanism(task_name)
    change = np.asarray(tracks["max_joint_change"]) / _JOINT_RANGE
    disp = np.asarray(tracks["max_disp"])
    if mech is not None:
        targets, other_mech = [], [j for j in range(4) if j != mech]
        mode = "mechanism_untouched" if change[mech] < MECH_MOVED else "mechanism_partial"
    else:
        targets, other_mech = _target_blocks(task_name), list(range(4))
        touched = np.asarray(tracks["touched"])[targets].any()
        lifted = (np.asarray(tracks["max_rise"])[targets] >= TOUCH_RISE).any()
        held_now = np.asarray(final_info["block_contacts"])[targets, layout.CONTACT_ROBOT].any()
        pushing = task_name.startswith("push_")
        if not touched and not (disp[targets] >= MOVED).any():
            mode = "never_reached_object"
        elif pushing:
            mode = "pushed_too_little"
        elif not lifted:
            mode = "grasp_missed"
        elif held_now:
            mode = "held_out_of_budget"
        else:
            mode = "dropped_or_misplaced"
    others = [i for i in range(3) if i not in targets]
    wrong = bool((disp[others] >= MOVED).any() or (change[other_mech] >= MECH_DISTURBED).any())
    return mode, wrong


def failure_table(records: list[tuple[str, str, bool]]) -> dict:
    """records: (task_name, mode, wrong_object) per failed subtask -> JSON-able counts:
    {"total": n, "by_mode": {mode: n}, "wrong_object": n, "by_task": {task: {mode: n}}}."""
    by_mode = {m: 0 for m in FAILURE_MODES}
    by_task: dict[str, dict[str, int]] = {}
    wrong = 0
    for name, mode, w in records:
        if mode not in by_mode:
            raise ValueError(f"unknown failure mode {mode!r}; valid: {FAILURE_MODES}")
        by_mode[mode] += 1
        by_task.setdefault(name, {})
        by_task[name][mode] = by_task[name].get(mode, 0) + 1
        wrong += bool(w)
    return {"total": len(records), "by_mode": by_mode, "wrong_object": wrong,
            "by_task": dict(sorted(by_task.items()))}
