"""The 34 CALVIN tasks and their success oracle, as pure, batched JAX functions.

A task succeeds when a specific change happened between a *start* info (taken when the subtask
began) and an *end* info (the current step). The conditions follow CALVIN's
``calvin_env/envs/tasks.py`` + ``new_playtable_tasks.yaml`` (the CALVIN benchmark, Mees et al., arXiv:2112.03227), mapped onto
this project's state layout (``layout.py``).

An *info* is a dict of arrays sharing leading batch dims ``...``:

    scene_obs       float [..., 24]    layout.py's scene_obs
    robot_obs       float [..., 15]    layout.py's robot_obs (not used by any condition; accepted)
    block_contacts  bool  [..., 3, 7]  row = block (red, blue, pink), column = contact category
                                       (robot, table, slider floor, drawer, red, blue, pink)
    block_lin_vel   float [..., 3, 3]  world linear velocity of each block (m/s)
    block_quat      float [..., 3, 4]  world orientation of each block, (w, x, y, z)

Block positions are read from ``scene_obs`` (xyz of each block), orientations from
``block_quat`` (so no euler wrap-around issues). A block's diagonal "touches itself" column is
ignored.

Everything here is shape-polymorphic and has no Python branching on array values: it jits, vmaps
and works on any number of leading batch dims.

Conventions chosen where CALVIN and the issue's wording differ (``strict=False`` is CALVIN's):
  * rotate: roll/pitch are those of the *relative* rotation end * start^-1 (CALVIN), which equals
    "end roll/pitch relative to upright" for a block that started upright; the block must still
    touch a non-robot surface at the end. ``strict=True`` additionally requires the robot to
    have let go at the end.
  * lift: CALVIN deliberately does not require the robot to be off the block at the start (its
    check is commented out): in a chain, a lift may follow a push/rotate of the same block that
    ended with a finger still touching it, and such a lift would otherwise be unachievable.
    ``strict=True`` adds the "not touching the robot at the start" check.
  * unstack: CALVIN succeeds as soon as the top block touches no block (e.g. lifted off in the
    gripper). ``strict=True`` additionally requires the robot to have let go at the end.
  * stack / unstack velocity: CALVIN uses |v_i| < 1 m/s per component on the stacked block, which
    constrains almost nothing at 30 Hz (a block at 1 m/s moves 3 cm per control step). Here:
    the speed (norm) of *every* block must be < ``STACK_MAX_SPEED`` = 0.1 m/s at the end (stack)
    / at the start (unstack). A settled block moves at ~1e-3 m/s, so since the oracle is polled
    every control step this only delays success until the stack has settled, and rejects a
    block that merely bounces across another one.
"""
from __future__ import annotations

import math
from typing import Mapping, Union

import jax.numpy as jnp
import numpy as np

from clover_jax.envs import layout

TASK_NAMES: tuple[str, ...] = (
    "rotate_red_block_right",
    "rotate_red_block_left",
    "rotate_blue_block_right",
    "rotate_blue_block_left",
    "rotate_pink_block_right",
    "rotate_pink_block_left",
    "push_red_block_right",
    "push_red_block_left",
    "push_blue_block_right",
    "push_blue_block_left",
    "push_pink_block_right",
    "push_pink_block_left",
    "move_slider_left",
    "move_slider_right",
    "open_drawer",
    "close_drawer",
    "lift_red_block_table",
    "lift_red_block_slider",
    "lift_red_block_drawer",
    "lift_blue_block_table",
    "lift_blue_block_slider",
    "lift_blue_block_drawer",
    "lift_pink_block_table",
    "lift_pink_block_slider",
    "lift_pink_block_drawer",
    "place_in_slider",
    "place_in_drawer",
    "push_into_drawer",
    "stack_block",
    "unstack_block",
    "turn_on_lightbulb",
    "turn_off_lightbulb",
    "turn_on_led",
    "turn_off_led",
)
NUM_TASKS = len(TASK_NAMES)
_TASK_TO_ID = {name: i for i, name in enumerate(TASK_NAMES)}

# ---------------------------------------------------------------------------------------------
# Task categories (CALVIN's 11; a chain's 5 tasks have distinct categories)
# ---------------------------------------------------------------------------------------------
CATEGORY_NAMES: tuple[str, ...] = (
    "rotate_push",
    "slider",
    "drawer",
    "lift_table",
    "lift_slider",
    "lift_drawer",
    "place",
    "lights",
    "push_into_drawer",
    "stack",
    "unstack",
)
NUM_CATEGORIES = len(CATEGORY_NAMES)


def _category_of(name: str) -> str:
    if name.startswith(("rotate_", "push_")) and name.endswith(("_left", "_right")):
        return "rotate_push"
    if name.startswith("move_slider_"):
        return "slider"
    if name.endswith("_drawer") and name.startswith(("open", "close")):
        return "drawer"
    if name.startswith("lift_"):
        return "lift_" + name.rsplit("_", 1)[1]
    if name.startswith("place_in_"):
        return "place"
    if name.startswith("turn_"):
        return "lights"
    if name == "push_into_drawer":
        return "push_into_drawer"
    if name == "stack_block":
        return "stack"
    if name == "unstack_block":
        return "unstack"
    raise AssertionError(name)


# task name -> category index into CATEGORY_NAMES
TASK_CATEGORY: dict[str, int] = {n: CATEGORY_NAMES.index(_category_of(n)) for n in TASK_NAMES}
# int32 [34]: category index of each task, in TASK_NAMES order
TASK_CATEGORY_IDS = np.array([TASK_CATEGORY[n] for n in TASK_NAMES], dtype=np.int32)
LIFT_TASKS: tuple[str, ...] = tuple(n for n in TASK_NAMES if n.startswith("lift_"))

# ---------------------------------------------------------------------------------------------
# Thresholds (CALVIN's)
# ---------------------------------------------------------------------------------------------
ROTATE_MIN_YAW = math.radians(60.0)
ROTATE_MAX_TILT = math.radians(30.0)
ROTATE_MAX_MOVE = 0.1  # m
PUSH_MIN_DX = 0.1  # m
SLIDER_MIN_DELTA = 0.15  # m
DRAWER_MIN_DELTA = 0.12  # m
LIFT_MIN_DZ = 0.05  # m (table, drawer)
LIFT_MIN_DZ_SLIDER = 0.03  # m
LIGHT_ON = 0.5  # logical light state > 0.5 means on
STACK_MAX_SPEED = 0.1  # m/s (see module docstring)

_INFO_KEYS = ("scene_obs", "block_contacts", "block_lin_vel", "block_quat")

Info = Mapping[str, "jnp.ndarray"]


def task_index(name: str) -> int:
    """Index of task `name` in TASK_NAMES; ValueError listing the valid names if unknown."""
    try:
        return _TASK_TO_ID[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASK_NAMES)}") from None


def task_category(name: str) -> int:
    """Category index (into CATEGORY_NAMES) of task `name`; ValueError if the task is unknown."""
    return int(TASK_CATEGORY_IDS[task_index(name)])


def task_category_name(name: str) -> str:
    """Category name (one of CATEGORY_NAMES) of task `name`."""
    return CATEGORY_NAMES[task_category(name)]


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------
def _check_info(info: Info, which: str) -> None:
    """Trace-time shape checks (shapes are static, so this is no value branching)."""
    missing = [k for k in _INFO_KEYS if k not in info]
    if missing:
        raise KeyError(f"{which} info lacks {missing}; needs {list(_INFO_KEYS)}")
    expect = {
        "scene_obs": (layout.SCENE_OBS_DIM,),
        "block_contacts": (len(layout.BLOCKS), layout.N_CONTACT_CATEGORIES),
        "block_lin_vel": (len(layout.BLOCKS), 3),
        "block_quat": (len(layout.BLOCKS), 4),
    }
    for k, tail in expect.items():
        shape = tuple(jnp.shape(info[k]))
        if shape[len(shape) - len(tail):] != tail:
            raise ValueError(f"{which} info[{k!r}] has shape {shape}; expected (..., {', '.join(map(str, tail))})")


def quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Hamilton product of (w, x, y, z) quaternions [..., 4] x [..., 4] -> [..., 4]."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_euler_xyz(q: jnp.ndarray) -> jnp.ndarray:
    """(w, x, y, z) quaternion [..., 4] -> euler (roll, pitch, yaw) [..., 3] with
    R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (layout.py's / scipy's extrinsic "xyz"). Sign of q is
    irrelevant; q need not be normalised."""
    q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    roll = jnp.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], axis=-1)


def _block_pos(scene_obs: jnp.ndarray) -> jnp.ndarray:
    """scene_obs [..., 24] -> block xyz [..., 3, 3]."""
    b = scene_obs[..., 6:24].reshape(scene_obs.shape[:-1] + (3, 6))
    return b[..., :3]


class _Contacts:
    """Per-block contact predicates, each bool [..., 3]."""

    def __init__(self, c: jnp.ndarray):
        c = jnp.asarray(c).astype(bool)
        self.robot = c[..., layout.CONTACT_ROBOT]
        self.table = c[..., layout.CONTACT_TABLE]
        self.slider = c[..., layout.CONTACT_SLIDER]
        self.drawer = c[..., layout.CONTACT_DRAWER]
        n = len(layout.BLOCKS)
        blocks = c[..., layout.CONTACT_BLOCK0 : layout.CONTACT_BLOCK0 + n]  # [..., 3, 3]
        self.blocks = blocks & ~jnp.eye(n, dtype=bool)  # a block never touches itself
        self.any_block = jnp.any(self.blocks, axis=-1)
        self.nonrobot = jnp.concatenate(
            [c[..., layout.CONTACT_TABLE : layout.CONTACT_BLOCK0], self.blocks], axis=-1
        )  # [..., 3, 6]
        self.any_nonrobot = jnp.any(self.nonrobot, axis=-1)
        self.fixed = self.table | self.slider | self.drawer
        # touching the robot and nothing else (held in the air)
        self.only_robot = self.robot & ~self.any_nonrobot
        # touching one or more blocks and nothing else
        self.only_blocks = self.any_block & ~self.robot & ~self.fixed
        # exactly the table and nothing else
        self.only_table = self.table & ~self.robot & ~self.slider & ~self.drawer & ~self.any_block


# ---------------------------------------------------------------------------------------------
# The oracle
# ---------------------------------------------------------------------------------------------
def all_task_success(start_info: Info, end_info: Info, *, strict: bool = False) -> jnp.ndarray:
    """Success of every task, bool [..., 34] in TASK_NAMES order.

    `start_info`, `end_info`: infos (see module docstring) with broadcast-compatible batch dims.
    `strict` (static Python bool): add the issue's stricter "robot let go" checks (rotate end,
    unstack end, lift start); default False = CALVIN's conditions.

    Conditions (b = the named block; "contacts" = block_contacts categories):
      rotate_{b}_block_{left,right}: with R_rel = R_end R_start^-1 as (roll, pitch, yaw):
          yaw > +60 deg (left) / < -60 deg (right), |roll| < 30 and |pitch| < 30 deg,
          |pos_end - pos_start| <= 0.1 m, and at the end b touches something other than the
          robot [strict: and not the robot].
      push_{b}_block_{left,right}: x_end - x_start < -0.1 m (left) / > +0.1 m (right); b touches a
          non-robot surface at start and at end, and every non-robot contact at the start is
          still there at the end (CALVIN: start_contacts <= end_contacts, robot excluded).
      move_slider_left / right: scene_obs[0] change > +0.15 / < -0.15 m.
      open_drawer / close_drawer: scene_obs[1] change > +0.12 / < -0.12 m.
      lift_{b}_block_{table,slider,drawer}: z rise > 0.05 m (> 0.03 m for slider); at the end b
          touches the robot and nothing else; at the start b touches the table / slider floor /
          drawer [strict: and not the robot].
      place_in_slider / place_in_drawer: some block touches only the robot at the start, and it
          is the only block the robot touches then; at the end it touches the slider floor /
          drawer and not the robot.
      push_into_drawer: some block touches exactly the table at the start, touches the drawer at
          the end, and the robot touches it neither at start nor end.
      stack_block: some block touches no block at the start and at the end touches one or more
          blocks and nothing else (no robot, no fixed surface); every block's speed at the end is
          < STACK_MAX_SPEED.
      unstack_block: some block touches blocks and nothing else at the start, every block's speed
          at the start is < STACK_MAX_SPEED, and at the end it touches no block [strict: and not
          the robot].
      turn_on/off_lightbulb (scene_obs[4]), turn_on/off_led (scene_obs[5]): the logical state goes
          from <= 0.5 to > 0.5 (on) / from > 0.5 to <= 0.5 (off).
    """
    _check_info(start_info, "start")
    _check_info(end_info, "end")
    s_scene = jnp.asarray(start_info["scene_obs"])
    e_scene = jnp.asarray(end_info["scene_obs"])
    cs = _Contacts(start_info["block_contacts"])
    ce = _Contacts(end_info["block_contacts"])

    # --- block motion, [..., 3] / [..., 3, 3]
    ps, pe = _block_pos(s_scene), _block_pos(e_scene)
    dpos = pe - ps
    moved = jnp.linalg.norm(dpos, axis=-1)
    dx, dz = dpos[..., 0], dpos[..., 2]
    q_rel = quat_mul(jnp.asarray(end_info["block_quat"]), _quat_conj(jnp.asarray(start_info["block_quat"])))
    rpy = quat_to_euler_xyz(q_rel)
    roll, pitch, yaw = rpy[..., 0], rpy[..., 1], rpy[..., 2]

    # --- rotate
    rot_ok = (
        (jnp.abs(roll) < ROTATE_MAX_TILT)
        & (jnp.abs(pitch) < ROTATE_MAX_TILT)
        & (moved <= ROTATE_MAX_MOVE)
        & ce.any_nonrobot
    )
    if strict:
        rot_ok = rot_ok & ~ce.robot
    rot_left = rot_ok & (yaw > ROTATE_MIN_YAW)
    rot_right = rot_ok & (yaw < -ROTATE_MIN_YAW)

    # --- push
    surface = cs.any_nonrobot & ce.any_nonrobot & jnp.all(~cs.nonrobot | ce.nonrobot, axis=-1)
    push_right = surface & (dx > PUSH_MIN_DX)
    push_left = surface & (dx < -PUSH_MIN_DX)

    # --- articulated
    d_slider = e_scene[..., layout.SLIDER] - s_scene[..., layout.SLIDER]
    d_drawer = e_scene[..., layout.DRAWER] - s_scene[..., layout.DRAWER]

    # --- lift, [..., 3] each
    lift_end = ce.only_robot
    lift_start_ok = ~cs.robot if strict else jnp.ones_like(cs.robot)
    lift_table = lift_end & lift_start_ok & cs.table & (dz > LIFT_MIN_DZ)
    lift_slider = lift_end & lift_start_ok & cs.slider & (dz > LIFT_MIN_DZ_SLIDER)
    lift_drawer = lift_end & lift_start_ok & cs.drawer & (dz > LIFT_MIN_DZ)

    # --- place
    one_held = jnp.sum(cs.robot, axis=-1, keepdims=True) == 1
    held = cs.only_robot & one_held & ~ce.robot
    place_slider = jnp.any(held & ce.slider, axis=-1)
    place_drawer = jnp.any(held & ce.drawer, axis=-1)

    # --- push into drawer
    push_into = jnp.any(cs.only_table & ~ce.robot & ce.drawer, axis=-1)

    # --- stack / unstack
    speed_s = jnp.linalg.norm(jnp.asarray(start_info["block_lin_vel"]), axis=-1)
    speed_e = jnp.linalg.norm(jnp.asarray(end_info["block_lin_vel"]), axis=-1)
    still_s = jnp.all(speed_s < STACK_MAX_SPEED, axis=-1, keepdims=True)
    still_e = jnp.all(speed_e < STACK_MAX_SPEED, axis=-1, keepdims=True)
    stack = jnp.any(~cs.any_block & ce.only_blocks & still_e, axis=-1)
    unstack_end = ~ce.any_block & ~ce.robot if strict else ~ce.any_block
    unstack = jnp.any(cs.only_blocks & still_s & unstack_end, axis=-1)

    # --- lights
    bulb_s = s_scene[..., layout.LIGHTBULB] > LIGHT_ON
    bulb_e = e_scene[..., layout.LIGHTBULB] > LIGHT_ON
    led_s = s_scene[..., layout.LED] > LIGHT_ON
    led_e = e_scene[..., layout.LED] > LIGHT_ON

    per_task = {
        "move_slider_left": d_slider > SLIDER_MIN_DELTA,
        "move_slider_right": d_slider < -SLIDER_MIN_DELTA,
        "open_drawer": d_drawer > DRAWER_MIN_DELTA,
        "close_drawer": d_drawer < -DRAWER_MIN_DELTA,
        "place_in_slider": place_slider,
        "place_in_drawer": place_drawer,
        "push_into_drawer": push_into,
        "stack_block": stack,
        "unstack_block": unstack,
        "turn_on_lightbulb": ~bulb_s & bulb_e,
        "turn_off_lightbulb": bulb_s & ~bulb_e,
        "turn_on_led": ~led_s & led_e,
        "turn_off_led": led_s & ~led_e,
    }
    for i, c in enumerate(layout.BLOCKS):
        per_task[f"rotate_{c}_block_right"] = rot_right[..., i]
        per_task[f"rotate_{c}_block_left"] = rot_left[..., i]
        per_task[f"push_{c}_block_right"] = push_right[..., i]
        per_task[f"push_{c}_block_left"] = push_left[..., i]
        per_task[f"lift_{c}_block_table"] = lift_table[..., i]
        per_task[f"lift_{c}_block_slider"] = lift_slider[..., i]
        per_task[f"lift_{c}_block_drawer"] = lift_drawer[..., i]
    cols = jnp.broadcast_arrays(*[jnp.asarray(per_task[n]) for n in TASK_NAMES])
    return jnp.stack(cols, axis=-1)


def _quat_conj(q: jnp.ndarray) -> jnp.ndarray:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def task_success(
    task_id: Union[int, str, jnp.ndarray], start_info: Info, end_info: Info, *, strict: bool = False
) -> jnp.ndarray:
    """Success of one task per batch element, bool [...].

    `task_id`: a task name, an int, or an int array broadcastable to the batch dims (e.g. one task
    per env, traced). Out-of-range int ids are a ValueError when concrete; traced ids are clamped
    by JAX's indexing, so validate them beforehand.
    """
    if isinstance(task_id, str):
        task_id = task_index(task_id)
    elif isinstance(task_id, (int, np.integer)):
        if not 0 <= int(task_id) < NUM_TASKS:
            raise ValueError(f"task id {task_id} out of range [0, {NUM_TASKS})")
    allsucc = all_task_success(start_info, end_info, strict=strict)
    tid = jnp.asarray(task_id, dtype=jnp.int32)
    tid = jnp.broadcast_to(tid, allsucc.shape[:-1])
    return jnp.take_along_axis(allsucc, tid[..., None], axis=-1)[..., 0]
