"""Scripted experts for the 34 tasks: waypoint state machines over privileged object poses that
emit the same 7-D relative actions a learned policy would. jit/vmap-able.

An expert's plan is a fixed-size table of waypoints [N_PHASES, WP_DIM] computed from the state
at the moment the plan is made: (x, y, z, yaw, gripper, tolerance, min_steps, max_steps, speed).
Each step the expert's action moves the pose that the env adds actions to (the previous target
pose, or the tool's pose in the tool action frame: `PlayTableEnv.action_base`) towards the current
waypoint, by at most `speed` (a fraction of the maximal action), so in the target frame the target
advances at `speed` x pos_scale per step and in the tool frame it leads the tool by at most that.
A phase advances when the tcp is within `tolerance` of its waypoint (after at least
`min_steps`) or after `max_steps`. When the plan ends without the task oracle reporting
success, the expert re-plans from the current state (a retry), so a slipped grasp is recovered.

Early regrasp (`ScriptedExpert(env, regrasp_on_miss=True)`, off by default, so the demonstrations
are unchanged): in a task that grasps a block (lift, rotate, unstack, push_into_drawer), once the
grasp's close phase is over and while the program still holds the gripper closed, fingers shut on
nothing (closer than layout.HOLD_MIN_WIDTH) mean the grasp missed: the expert re-plans at once
instead of finishing the lift (or the turn) with an empty hand. It matters most where someone else
moves the arm: the oracle planner's shadow expert then shows the approach again as soon as the
policy's grasp misses, not only after the empty lift ends.

Programs (per task family):
    lift:      above block -> down -> close -> up
    place:     (holding) over target -> down -> open -> up
    stack:     place onto another table block
    unstack:   grasp the top block -> up -> place on a free table spot
    rotate:    grasp -> up 7 cm -> turn yaw by +-95 deg -> down -> open -> up
    push:      closed gripper beside the block -> down -> push 16 cm along x -> up
    slider:    closed gripper beside the door handle -> down -> push 21 cm along x -> up
    drawer:    open: grasp the handle and pull; close: push the handle with the closed gripper
    button:    closed gripper above the button -> press -> up (the LED toggles once)
    switch:    closed gripper beside the knob -> down -> push along x -> up
    push_into_drawer: carry the block over the open drawer and drop it in (a pick-and-drop; the
               oracle only asks that the robot does not touch the block at start and end)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.envs import env as env_lib
from clover_jax.envs import layout, scene, tasks
from clover_jax.envs.rotations import quat_to_mat, wrap_angle

N_PHASES = 10
WP_DIM = 9
X, Y, Z, YAW, GRIP, TOL, MIN_STEPS, MAX_STEPS, SPEED = range(WP_DIM)
OPEN, CLOSE = 1.0, -1.0
CARRY_Z = 0.14
ABOVE = 0.10


@struct.dataclass
class ExpertState:
    """Per-episode expert memory. plan: [N_PHASES, WP_DIM]; phase, phase_steps, task_id: int32;
    start_info: the oracle info at the subtask's start (for the success check that triggers retries)."""

    plan: jax.Array
    phase: jax.Array
    phase_steps: jax.Array
    task_id: jax.Array
    start_info: dict
    replans: jax.Array


def _wp(pos, yaw, grip, tol=0.012, min_steps=0, max_steps=60, speed=0.5):
    pos = jnp.asarray(pos, jnp.float32)
    return jnp.concatenate(
        [pos, jnp.stack([jnp.float32(yaw), jnp.float32(grip), jnp.float32(tol), jnp.float32(min_steps),
                         jnp.float32(max_steps), jnp.float32(speed)])]
    )


def _finish(rows):
    """Append a copy of the last row that holds forever, and pad to N_PHASES with it."""
    if len(rows) >= N_PHASES:
        raise ValueError(f"a plan has {len(rows)} phases; at most {N_PHASES - 1} fit")
    last = rows[-1].at[MAX_STEPS].set(1e6).at[MIN_STEPS].set(1e6)
    rows = list(rows) + [last] * (N_PHASES - len(rows))
    return jnp.stack(rows)


class ScriptedExpert:
    """Experts for one env (scene): `init(task_id, state)`, `act(expert_state, state)`."""

    def __init__(self, env: env_lib.PlayTableEnv, regrasp_on_miss: bool = False):
        self.env = env
        self.regrasp_on_miss = bool(regrasp_on_miss)
        # per task: does its program grasp a block (where fingers shut on nothing mean a miss)?
        self._grasps_block = jnp.asarray([n.startswith(("lift_", "rotate_")) or n in ("unstack_block", "push_into_drawer")
                                          for n in tasks.TASK_NAMES])
        m = env.mj_model
        self._geom = {n: m.geom(n).id for n in ("door_handle", "drawer_handle", "button_cap", "switch_knob")}
        self._half = jnp.asarray(env._block_half)
        self._compartments = jnp.asarray(scene.compartment_centers(env.variant), jnp.float32)
        self._variant = env.variant
        # free spots on the table for unstack (block centres)
        gx = np.linspace(scene.TABLE_REGION[0, 0], scene.TABLE_REGION[0, 1], 4)
        gy = np.linspace(scene.TABLE_REGION[1, 0], scene.TABLE_REGION[1, 1], 2)
        self._spots = jnp.asarray(np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2), jnp.float32)
        self._builders = [self._builder(name) for name in tasks.TASK_NAMES]

    # -------------------------------------------------------------- state helpers
    @staticmethod
    def _block_pos(info):
        return jnp.stack([info["scene_obs"][layout.block_slice(i)][:3] for i in range(3)])

    @staticmethod
    def _block_yaw(info):
        mats = quat_to_mat(info["block_quat"])  # [3, 3, 3]
        return jnp.arctan2(mats[:, 1, 0], mats[:, 0, 0])

    def _grasp_yaw(self, block_yaw, prefer=0.0):
        """Gripper yaw that closes the fingers across the block's short (y) side, chosen among the
        two equivalent ones the one nearest `prefer`."""
        return prefer + wrap_angle(wrap_angle(block_yaw - prefer) * 2.0) / 2.0

    def _held_block(self, info):
        c = info["block_contacts"]
        score = c[:, layout.CONTACT_ROBOT].astype(jnp.float32) * 10 + self._block_pos(info)[:, 2]
        return jnp.argmax(score)

    # -------------------------------------------------------------- program pieces
    def _grasp(self, pos, yaw, lift_z):
        z = pos[2] + 0.004
        return [
            _wp(pos.at[2].set(pos[2] + ABOVE), yaw, OPEN, tol=0.02, speed=0.6),
            _wp(pos.at[2].set(z), yaw, OPEN, tol=0.008, speed=0.35, max_steps=40),
            _wp(pos.at[2].set(z), yaw, CLOSE, tol=1.0, min_steps=12, max_steps=12),
            _wp(pos.at[2].set(lift_z), yaw, CLOSE, tol=0.015, speed=0.4),
        ]

    def _place(self, target, yaw, carry_z=CARRY_Z):
        return [
            _wp(target.at[2].set(carry_z), yaw, CLOSE, tol=0.02, speed=0.5, max_steps=80),
            _wp(target.at[2].set(target[2] + 0.008), yaw, CLOSE, tol=0.01, speed=0.3, max_steps=40),
            _wp(target.at[2].set(target[2] + 0.008), yaw, OPEN, tol=1.0, min_steps=10, max_steps=10),
            _wp(target.at[2].set(target[2] + ABOVE), yaw, OPEN, tol=0.02, speed=0.5),
        ]

    def _poke(self, start, end, yaw=0.0, speed=0.35, down_z=None):
        """Closed gripper: above start -> start -> end -> up."""
        return [
            _wp(start.at[2].set(start[2] + ABOVE), yaw, CLOSE, tol=0.02, speed=0.6, max_steps=80),
            _wp(start, yaw, CLOSE, tol=0.01, speed=0.35, max_steps=40),
            _wp(end, yaw, CLOSE, tol=0.01, speed=speed, max_steps=60),
            _wp(end.at[2].set(end[2] + ABOVE), yaw, CLOSE, tol=0.02, speed=0.5),
        ]

    # -------------------------------------------------------------- per task
    def _builder(self, name: str):
        words = name.split("_")
        color = next((i for i, c in enumerate(layout.BLOCKS) if c in words), None)

        if name.startswith("lift_"):
            def build(st, info, i=color):
                pos = self._block_pos(info)[i]
                yaw = self._grasp_yaw(self._block_yaw(info)[i])
                return self._grasp(pos, yaw, pos[2] + 0.12)
        elif name.startswith("rotate_"):
            sign = 1.0 if words[-1] == "left" else -1.0

            def build(st, info, i=color, sign=sign):
                pos = self._block_pos(info)[i]
                yaw = self._grasp_yaw(self._block_yaw(info)[i], prefer=-sign * 0.785)
                turned = yaw + sign * 1.65
                up = pos.at[2].set(pos[2] + 0.07)  # clear of the neighbouring blocks while turning
                down = pos.at[2].set(pos[2] + 0.006)
                return self._grasp(pos, yaw, pos[2] + 0.07)[:3] + [
                    _wp(up, yaw, CLOSE, tol=0.01, speed=0.4),
                    _wp(up, turned, CLOSE, tol=0.01, speed=0.4, max_steps=60),
                    _wp(down, turned, CLOSE, tol=0.008, speed=0.3, max_steps=30),
                    _wp(down, turned, OPEN, tol=1.0, min_steps=10, max_steps=10),
                    _wp(down.at[2].set(pos[2] + ABOVE), turned, OPEN, tol=0.02),
                ]
        elif name.startswith("push_") and color is not None:
            sign = 1.0 if words[-1] == "right" else -1.0

            def build(st, info, i=color, sign=sign):
                pos = self._block_pos(info)[i]
                yaw = self._block_yaw(info)[i]
                hx, hy = self._half[i, 0], self._half[i, 1]
                ext = jnp.abs(hx * jnp.cos(yaw)) + jnp.abs(hy * jnp.sin(yaw)) + 0.012 + 0.02
                start = jnp.stack([pos[0] - sign * ext, pos[1], 0.027])
                end = start.at[0].add(sign * 0.17)
                return self._poke(start, end, yaw=jnp.pi / 2)
        elif name.startswith("move_slider_"):
            sign = -1.0 if words[-1] == "left" else 1.0

            def build(st, info, sign=sign):
                h = st.data.geom_xpos[self._geom["door_handle"]]
                start = jnp.stack([h[0] - sign * 0.04, h[1], 0.10])
                end = start.at[0].add(sign * 0.22)
                return self._poke(start, end, yaw=jnp.pi / 2)
        elif name == "open_drawer":
            def build(st, info):
                h = st.data.geom_xpos[self._geom["drawer_handle"]]
                pulled = h.at[1].add(-0.20)
                return [
                    _wp(h.at[2].add(ABOVE), 0.0, OPEN, tol=0.02, speed=0.6, max_steps=80),
                    _wp(h, 0.0, OPEN, tol=0.008, speed=0.35, max_steps=40),
                    _wp(h, 0.0, CLOSE, tol=1.0, min_steps=12, max_steps=12),
                    _wp(pulled, 0.0, CLOSE, tol=0.012, speed=0.3, max_steps=60),
                    _wp(pulled, 0.0, OPEN, tol=1.0, min_steps=10, max_steps=10),
                    _wp(pulled.at[2].add(ABOVE), 0.0, OPEN, tol=0.02),
                ]
        elif name == "close_drawer":
            def build(st, info):
                h = st.data.geom_xpos[self._geom["drawer_handle"]]
                start = h.at[1].add(-0.035)
                end = start.at[1].add(0.22)
                return self._poke(start, end, yaw=0.0, speed=0.35)
        elif name in ("turn_on_led", "turn_off_led"):
            def build(st, info):
                b = st.data.geom_xpos[self._geom["button_cap"]]
                top = b.at[2].add(ABOVE)
                return [
                    _wp(top, 0.0, CLOSE, tol=0.02, speed=0.6, max_steps=80),
                    _wp(b.at[2].set(0.028), 0.0, CLOSE, tol=0.004, speed=0.3, max_steps=25),
                    _wp(top, 0.0, CLOSE, tol=0.02, speed=0.5),
                ]
        elif name in ("turn_on_lightbulb", "turn_off_lightbulb"):
            sign = 1.0 if "on" in words else -1.0

            def build(st, info, sign=sign):
                k = st.data.geom_xpos[self._geom["switch_knob"]]
                start = jnp.stack([k[0] - sign * 0.042, k[1], 0.045])
                end = start.at[0].add(sign * 0.10)
                return self._poke(start, end, yaw=jnp.pi / 2)
        elif name in ("place_in_slider", "place_in_drawer", "stack_block"):
            def build(st, info, name=name):
                i = self._held_block(info)
                pos = self._block_pos(info)
                yaw_now = st.info["target_euler"][2]
                if name == "place_in_slider":
                    door_left = info["scene_obs"][layout.SLIDER] > 0.5 * layout.SLIDER_RANGE
                    xy = self._compartments[jnp.where(door_left, 1, 0)]
                    target = jnp.concatenate([xy, jnp.stack([scene.SHELF_TOP_Z + self._half[i, 2]])])
                    return self._place(target, yaw_now, carry_z=0.16)
                if name == "place_in_drawer":
                    target = self._drawer_target(st, self._half[i, 2])
                    return self._place(target, yaw_now)
                # stack: onto the table block nearest to the held one
                d = jnp.linalg.norm(pos[:, :2] - pos[i, :2], axis=-1)
                on_table = info["block_contacts"][:, layout.CONTACT_TABLE] & (jnp.arange(3) != i)
                j = jnp.argmin(jnp.where(on_table, d, 1e3))
                target = pos[j].at[2].add(self._half[j, 2] + self._half[i, 2] + 0.004)
                yaw = self._grasp_yaw(self._block_yaw(info)[j], prefer=yaw_now)
                return self._place(target, yaw, carry_z=0.16)
        elif name == "unstack_block":
            def build(st, info):
                pos = self._block_pos(info)
                on_block = jnp.any(info["block_contacts"][:, layout.CONTACT_BLOCK0:], axis=-1)
                i = jnp.argmax(jnp.where(on_block, pos[:, 2], -1e3))
                yaw = self._grasp_yaw(self._block_yaw(info)[i])
                others = jnp.where((jnp.arange(3) != i)[:, None], pos[:, :2], 1e3)
                clearance = jnp.min(jnp.linalg.norm(self._spots[:, None] - others[None], axis=-1), axis=1)
                spot = self._spots[jnp.argmax(clearance)]
                target = jnp.concatenate([spot, jnp.stack([self._half[i, 2]])])
                return self._grasp(pos[i], yaw, pos[i, 2] + 0.06) + self._place(target, yaw, carry_z=0.16)
        elif name == "push_into_drawer":
            def build(st, info):
                pos = self._block_pos(info)
                on_table = info["block_contacts"][:, layout.CONTACT_TABLE]
                i = jnp.argmax(jnp.where(on_table, pos[:, 0], -1e3))  # the table block nearest the drawer
                yaw = self._grasp_yaw(self._block_yaw(info)[i])
                target = self._drawer_target(st, self._half[i, 2])
                return self._grasp(pos[i], yaw, CARRY_Z) + self._place(target, yaw)
        else:
            raise ValueError(f"no expert for task {name!r}")
        return lambda st, info: _finish(build(st, info))

    def _drawer_target(self, st, half_z):
        floor = st.data.geom_xpos[self.env.mj_model.geom("drawer_floor").id]
        return jnp.stack([floor[0], floor[1], scene.DRAWER_FLOOR_Z + half_z])

    # -------------------------------------------------------------- public API
    def plan(self, task_id: jax.Array, state: env_lib.State) -> jax.Array:
        """[N_PHASES, WP_DIM] waypoint table for a task from the current state."""
        info = self.env.oracle_info(state)
        return jax.lax.switch(task_id, self._builders, state, info)

    def init(self, task_id, state: env_lib.State) -> ExpertState:
        task_id = jnp.asarray(task_id, jnp.int32)
        return ExpertState(
            plan=self.plan(task_id, state), phase=jnp.int32(0), phase_steps=jnp.int32(0), task_id=task_id,
            start_info=self.env.oracle_info(state), replans=jnp.int32(0),
        )

    def act(self, es: ExpertState, state: env_lib.State) -> tuple[jax.Array, ExpertState]:
        """One action [7] for the current state, and the updated expert state."""
        info = state.info
        w = es.plan[es.phase]
        cfg = self.env.config
        base_pos, base_euler = self.env.action_base(state)
        a_pos = jnp.clip((w[:3] - base_pos) / cfg.pos_scale, -w[SPEED], w[SPEED])
        desired_euler = jnp.stack([jnp.float32(np.pi), 0.0, w[YAW]])
        a_rot = jnp.clip((desired_euler - base_euler) / cfg.rot_scale, -0.8, 0.8)
        action = jnp.concatenate([a_pos, a_rot, w[GRIP][None]])

        tcp = info["robot_obs"][layout.TCP_POS]
        yaw_err = jnp.abs(wrap_angle(info["robot_obs"][layout.TCP_EULER][2] - w[YAW]))
        steps = es.phase_steps + 1
        reached = (jnp.linalg.norm(tcp - w[:3]) < w[TOL]) & (yaw_err < 0.08) & (steps >= w[MIN_STEPS])
        advance = reached | (steps >= w[MAX_STEPS])
        last = es.phase >= N_PHASES - 1
        phase = jnp.where(advance & ~last, es.phase + 1, es.phase)
        steps = jnp.where(advance & ~last, 0, steps)

        # A plan whose final (holding) waypoint is reached without success is made anew.
        at_final = es.phase >= self._plan_end(es.plan)
        plan_done = at_final & (jnp.linalg.norm(tcp - w[:3]) < w[TOL]) & (steps >= 5)
        success = tasks.task_success(es.task_id, es.start_info, self.env.oracle_info(state))
        retry = plan_done & ~success
        if self.regrasp_on_miss:
            retry = retry | (self._grasp_missed(es, info) & ~success)
        new_plan = jax.lax.cond(retry, lambda: self.plan(es.task_id, state), lambda: es.plan)
        phase = jnp.where(retry, 0, phase)
        steps = jnp.where(retry, 0, steps)
        es = es.replace(plan=new_plan, phase=phase, phase_steps=steps, replans=es.replans + retry.astype(jnp.int32))
        return action, es

    def _grasp_missed(self, es: ExpertState, info) -> jax.Array:
        """bool []: a block-grasping task's program is past a grasp's close phase (a CLOSE phase right
        after an OPEN one), every phase since has kept the gripper closed, and the fingers stand
        closer than HOLD_MIN_WIDTH: they closed on nothing."""
        grip = es.plan[:, GRIP]
        idx = jnp.arange(N_PHASES)
        onset = (grip == CLOSE) & (jnp.roll(grip, 1) == OPEN) & (idx > 0)
        last_onset = jnp.max(jnp.where(onset & (idx <= es.phase), idx, -1))
        closed_since = jnp.all(jnp.where((idx >= last_onset) & (idx <= es.phase), grip == CLOSE, True))
        carrying = (last_onset >= 0) & (es.phase > last_onset) & closed_since
        empty = info["robot_obs"][layout.GRIPPER_WIDTH] < layout.HOLD_MIN_WIDTH
        return self._grasps_block[es.task_id] & carrying & empty

    @staticmethod
    def _plan_end(plan):
        """Index of the first holding (padded) phase."""
        holding = plan[:, MAX_STEPS] >= 1e6
        return jnp.argmax(holding)
