"""The CALVIN-like play-table environment on MuJoCo MJX, in the MuJoCo Playground shape.

    env = PlayTableEnv("A")
    state = env.reset(rng, initial_condition)      # jit/vmap-able
    state = env.step(state, action)                # action [7] in [-1, 1]

Actions follow CALVIN's `rel_actions`: world-frame position delta x `pos_scale` (0.02 m by
default) and euler delta x `rot_scale` (0.05 rad) added to the previous *target* pose (CALVIN's `use_target_pose=True`; with
EnvConfig(action_frame="tool") they are added to the tool's current pose instead, CALVIN's
`use_target_pose=False`: a zero action then stops the arm where it is, instead of letting it run
on to a target that may lead it by centimetres); gripper >= 0 opens, < 0 closes. The target pose
is turned into joint targets by damped-least-squares differential IK on the MJX Jacobian, and
the joint position servos run for `n_substeps` physics steps (240 Hz physics, 30 Hz control).

Bad actions: a wrong shape is an error at trace time; NaN/inf entries turn the step into "no
motion, keep the gripper" and are counted in `metrics["nonfinite_actions"]`; values outside
[-1, 1] are clipped and counted in `metrics["clipped_actions"]`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from clover_jax.envs import layout, scene
from clover_jax.envs.rotations import euler_to_mat, mat_to_euler, quat_to_euler, wrap_angle

POS_SCALE = 0.02
ROT_SCALE = 0.05
ACTION_DIM = 7
# target positions are kept inside this box (world, m) and within MAX_TARGET_LEAD of the tcp
WORKSPACE = np.array([[-0.55, 0.58], [-0.62, 0.30], [-0.13, 0.50]])
MAX_TARGET_LEAD = 0.08
# joint speeds (rad/s or m/s) no body of this scene reaches physically: a step above it has blown
# up (in a replayed episode the largest speed grew from 1e5 to 6.8e8 over 5 steps, gripper closed
# and in contact, then the step turned NaN)
MAX_QVEL = 1e3
ACTION_FRAMES = ("target", "tool")
HOME_TCP = np.array([0.0, -0.10, 0.28])
HOME_EULER = np.array([np.pi, 0.0, 0.0])

# Location codes of a block in an initial condition.
LOC_TABLE, LOC_SLIDER_LEFT, LOC_SLIDER_RIGHT, LOC_DRAWER = 0, 1, 2, 3


@struct.dataclass
class InitialCondition:
    """A symbolic start state in numbers (CALVIN's initial conditions); reset randomises the
    continuous details (block poses in their region, small joint offsets) around it.

    Fields (scalars, or [B] / [B, 3] when batched):
        led, lightbulb: 0/1 logical states (the switch is placed on the bulb's side).
        slider: 0 = door at the right, 1 = door at the left.
        drawer: 0 = closed, 1 = open.
        block_location: int [3], LOC_* code of the red, blue, pink blocks.
    """

    led: jax.Array
    lightbulb: jax.Array
    slider: jax.Array
    drawer: jax.Array
    block_location: jax.Array

    @staticmethod
    def default() -> "InitialCondition":
        return InitialCondition(
            led=jnp.float32(0), lightbulb=jnp.float32(0), slider=jnp.float32(0),
            drawer=jnp.float32(0), block_location=jnp.zeros(3, jnp.int32),
        )

    @staticmethod
    def from_numeric(d: dict) -> "InitialCondition":
        """From a dict with keys led, lightbulb, slider ("left"/"right" or 0/1), drawer
        ("open"/"closed" or 0/1), block_location (3 ints)."""
        missing = {"led", "lightbulb", "slider", "drawer", "block_location"} - set(d)
        if missing:
            raise ValueError(f"initial condition misses keys {sorted(missing)}")
        slider = {"right": 0.0, "left": 1.0}.get(d["slider"], d["slider"])
        drawer = {"closed": 0.0, "open": 1.0}.get(d["drawer"], d["drawer"])
        loc = np.asarray(d["block_location"], np.int32)
        if loc.shape != (3,) or loc.min() < 0 or loc.max() > LOC_DRAWER:
            raise ValueError(f"block_location must be 3 codes in 0..{LOC_DRAWER}, got {loc}")
        return InitialCondition(
            led=jnp.float32(d["led"]), lightbulb=jnp.float32(d["lightbulb"]), slider=jnp.float32(slider),
            drawer=jnp.float32(drawer), block_location=jnp.asarray(loc),
        )


@struct.dataclass
class State:
    """One environment's state. `data` is the MJX physics state; `obs` the observations;
    `info` the controller and oracle quantities; `metrics` counters."""

    data: mjx.Data
    obs: dict[str, jax.Array]
    info: dict[str, Any]
    metrics: dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    n_substeps: int = 4  # physics steps per 30 Hz control step (timestep = 1 / (30 n_substeps))
    finger_speed: float = 0.006  # m per control step that each finger's target may move
    max_geom_pairs: int = 12  # MJX broad phase: nearest pairs per collision function (-1: all 40)
    ik_damping: float = 0.05
    ik_nullspace_gain: float = 0.3
    ik_max_dq: float = 0.25
    init_joint_noise: float = 0.02
    block_yaw_range: float = 0.45  # rad, table blocks get a yaw in [-r, r]
    min_block_gap: float = 0.015  # m, minimum clearance between table blocks at reset
    contact_dist: float = 0.002  # m, a contact slot with dist below this counts as touching
    image_size: int = 0  # RGB-D camera resolution (square); 0 = no images in the observations
    supersample: int = 1  # rays per pixel along each axis, averaged (RGBDCamera.create)
    hand_marker: bool = False  # the hand's visual-only yaw marker (scene.HAND_MARKER_RGBA)
    action_frame: str = "target"  # relative actions add to the previous target pose, or to the "tool"'s current pose
    pos_scale: float = POS_SCALE  # m of target motion per unit of action[:3]
    rot_scale: float = ROT_SCALE  # rad of target rotation per unit of action[3:6]
    camera_name: str = "static"
    camera: Any = None  # a prebuilt camera (render(mjx_model, mjx_data, geom_rgba) -> (rgb, depth)); overrides image_size

    def appearance(self) -> scene.Appearance:
        """How the frames look (supersampling, hand marker); recorded through the scene signature."""
        return scene.Appearance(self.supersample, self.hand_marker)


def action_space(config: EnvConfig) -> dict:
    """The meaning of an action in an env built with `config` (JSON-able): its frame and scales.
    Recorded with the demonstrations, so a policy is rolled out in the action space it learned."""
    return {"frame": check_action_frame(config.action_frame), "pos_scale": float(config.pos_scale),
            "rot_scale": float(config.rot_scale)}


# data written before action spaces were recorded used these
LEGACY_ACTION_SPACE = {"frame": "target", "pos_scale": POS_SCALE, "rot_scale": ROT_SCALE}


def recorded_action_space(stats: dict | None) -> dict:
    """The action space in dataset metadata or a checkpoint's dataset statistics (policy loaders
    nest the dataset's figures under "dataset"); LEGACY_ACTION_SPACE when none is recorded."""
    s = stats or {}
    return dict(s.get("action_space") or (s.get("dataset") or {}).get("action_space") or LEGACY_ACTION_SPACE)


def env_config_for(stats: dict | None, **kwargs) -> EnvConfig:
    """An EnvConfig (other fields from kwargs) in the action space recorded in `stats`, rendering
    as its frames were rendered (supersampling and hand marker, read from the scene signature)."""
    a = recorded_action_space(stats)
    look = scene.recorded_look(stats)
    kwargs.setdefault("supersample", look.supersample)
    kwargs.setdefault("hand_marker", look.hand_marker)
    return EnvConfig(action_frame=a["frame"], pos_scale=a["pos_scale"], rot_scale=a["rot_scale"], **kwargs)


def check_action_frame(frame: str) -> str:
    """`frame` if it is one of ACTION_FRAMES, else a ValueError naming the valid ones."""
    if frame not in ACTION_FRAMES:
        raise ValueError(f"EnvConfig.action_frame must be one of {ACTION_FRAMES}, got {frame!r}")
    return frame


class PlayTableEnv:
    """Batched-friendly env: pure `reset`/`step` functions of (rng, condition) / (state, action)."""

    def __init__(self, scene_name: str = "A", config: EnvConfig | None = None):
        self.config = config or EnvConfig()
        check_action_frame(self.config.action_frame)
        self.variant = scene.get_scene(scene_name)
        self.scene_name = scene_name
        look = self.config.appearance()  # checks supersample and hand_marker
        self.mj_model = mujoco.MjModel.from_xml_string(scene.build_scene_xml(
            self.variant, max_geom_pairs=self.config.max_geom_pairs, timestep=1.0 / (30.0 * self.config.n_substeps),
            hand_marker=look.hand_marker))
        self.mjx_model = mjx.put_model(self.mj_model)
        self._build_tables()
        self.camera = self.config.camera
        if self.camera is None and self.config.image_size:
            from clover_jax.render import RGBDCamera

            if self.config.image_size < 0:
                raise ValueError(f"image_size must be positive (or 0 for no camera), got {self.config.image_size}")
            self.camera = RGBDCamera.create(self.mj_model, self.config.camera_name, self.config.image_size,
                                            self.config.image_size, supersample=look.supersample)

    # ------------------------------------------------------------------ construction tables
    def _build_tables(self) -> None:
        m = self.mj_model
        jnt = lambda n: m.joint(n)
        self._arm_qadr = np.array([jnt(f"joint{i + 1}").qposadr[0] for i in range(7)])
        self._arm_dadr = np.array([jnt(f"joint{i + 1}").dofadr[0] for i in range(7)])
        self._finger_qadr = np.array([jnt("finger_left").qposadr[0], jnt("finger_right").qposadr[0]])
        self._mech_qadr = np.array([jnt(n).qposadr[0] for n in ("slider", "drawer", "button", "switch")])
        self._block_qadr = np.array([jnt(f"{c}_block").qposadr[0] for c in layout.BLOCKS])
        self._block_dadr = np.array([jnt(f"{c}_block").dofadr[0] for c in layout.BLOCKS])
        self._tcp_site = m.site("tcp").id
        self._hand_body = m.body("hand").id
        self._arm_limits = scene.PANDA_LIMITS.astype(np.float32)
        self._block_half = scene.block_half_sizes(self.variant).astype(np.float32)
        self._led_geom = m.geom("led").id
        self._bulb_geom = m.geom("bulb").id
        self._home_qpos = self._solve_home().astype(np.float32)

        # Contact slot -> (block row, category column) tables, from the static pair list.
        # geom id -> contact category / block index (-1: neither); contacts are mapped through
        # these tables every step because MJX's broad phase (max_geom_pairs) fills slots dynamically.
        category = np.full(m.ngeom, -1)
        for g in ("finger_left_geom", "finger_right_geom"):
            category[m.geom(g).id] = layout.CONTACT_ROBOT
        category[m.geom("desk").id] = layout.CONTACT_TABLE
        category[m.geom("shelf_floor").id] = layout.CONTACT_SLIDER
        for g in ("drawer_floor", "drawer_wall_front", "drawer_wall_back", "drawer_wall_left", "drawer_wall_right"):
            category[m.geom(g).id] = layout.CONTACT_DRAWER
        block_of_geom = np.full(m.ngeom, -1)
        for i, c in enumerate(layout.BLOCKS):
            block_of_geom[m.geom(f"{c}_block").id] = i
            category[m.geom(f"{c}_block").id] = layout.CONTACT_BLOCK0 + i
        self._geom_category = category.astype(np.int32)
        self._geom_block = block_of_geom.astype(np.int32)
        self._geom_rgba = np.asarray(m.geom_rgba, np.float32)

    def _solve_home(self) -> np.ndarray:
        """Joint angles that put the tcp at HOME_TCP pointing down (native MuJoCo DLS IK)."""
        m = self.mj_model
        d = mujoco.MjData(m)
        d.qpos[self._arm_qadr] = scene.HOME_QPOS
        target_r = np.asarray(euler_to_mat(jnp.asarray(HOME_EULER)))
        for _ in range(200):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            jp = np.zeros((3, m.nv))
            jr = np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, jr, self._tcp_site)
            j = np.concatenate([jp, jr])[:, self._arm_dadr]
            r = d.site_xmat[self._tcp_site].reshape(3, 3)
            err = np.concatenate([HOME_TCP - d.site_xpos[self._tcp_site], 0.5 * sum(np.cross(r[:, k], target_r[:, k]) for k in range(3))])
            dq = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), err)
            d.qpos[self._arm_qadr] = np.clip(d.qpos[self._arm_qadr] + dq, *scene.PANDA_LIMITS.T)
        if np.linalg.norm(err) > 1e-3:
            raise RuntimeError(f"home pose IK did not converge (residual {np.linalg.norm(err):.3g})")
        return d.qpos[self._arm_qadr].copy()

    # ------------------------------------------------------------------ reset
    def reset(self, rng: jax.Array, condition: InitialCondition | None = None) -> State:
        """A new episode from a symbolic start; continuous details drawn from `rng`."""
        if condition is None:
            condition = InitialCondition.default()
        cfg = self.config
        k_joint, k_table, k_yaw, k_comp, k_mech = jax.random.split(rng, 5)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        arm_q = jnp.asarray(self._home_qpos) + cfg.init_joint_noise * jax.random.uniform(k_joint, (7,), minval=-1, maxval=1)
        qpos = qpos.at[self._arm_qadr].set(arm_q)
        qpos = qpos.at[self._finger_qadr].set(scene.FINGER_RANGE)

        u = jax.random.uniform(k_mech, (4,))
        slider_q = jnp.where(condition.slider > 0.5, layout.SLIDER_RANGE - 0.03 * u[0], 0.03 * u[0])
        drawer_q = jnp.where(condition.drawer > 0.5, layout.DRAWER_RANGE - 0.04 * u[1], 0.02 * u[1])
        switch_q = jnp.where(condition.lightbulb > 0.5, layout.SWITCH_RANGE - 0.015 * u[2], 0.015 * u[2])
        qpos = qpos.at[self._mech_qadr].set(jnp.stack([slider_q, drawer_q, 0.0, switch_q]))

        pos, yaw = self._sample_block_poses(k_table, k_yaw, k_comp, condition, drawer_q)
        quat = jnp.stack([jnp.cos(yaw / 2), jnp.zeros(3), jnp.zeros(3), jnp.sin(yaw / 2)], axis=-1)
        for i in range(3):
            a = self._block_qadr[i]
            qpos = qpos.at[a : a + 3].set(pos[i]).at[a + 3 : a + 7].set(quat[i])

        data = mjx.make_data(self.mjx_model)
        ctrl = jnp.concatenate([arm_q, jnp.full(2, scene.FINGER_RANGE)])
        data = data.replace(qpos=qpos, ctrl=ctrl)
        data = mjx.forward(self.mjx_model, data)
        tcp_pos = data.site_xpos[self._tcp_site]
        info = {
            "target_pos": tcp_pos,
            "target_euler": jnp.asarray(HOME_EULER, jnp.float32),
            "gripper_action": jnp.float32(1.0),
            "led": condition.led.astype(jnp.float32),
            "button_down": jnp.bool_(False),
            "step": jnp.int32(0),
        }
        info.update(self._oracle_info(data, info))
        metrics = {"nonfinite_actions": jnp.int32(0), "clipped_actions": jnp.int32(0), "diverged_steps": jnp.int32(0)}
        return State(data=data, obs=self._observe(data, info), info=info, metrics=metrics)

    def _sample_block_poses(self, k_table, k_yaw, k_comp, condition, drawer_q):
        """[3, 3] block centres and [3] yaws for the condition's block locations."""
        cfg = self.config
        n_try = 32
        lo, hi = scene.TABLE_REGION[:, 0], scene.TABLE_REGION[:, 1]
        xy = jax.random.uniform(k_table, (n_try, 3, 2), minval=lo, maxval=hi)
        yaw_t = jax.random.uniform(k_yaw, (n_try, 3), minval=-cfg.block_yaw_range, maxval=cfg.block_yaw_range)
        # conservative footprint radius of each block, for the clearance check
        radius = jnp.linalg.norm(jnp.asarray(self._block_half[:, :2]), axis=-1)
        on_table = condition.block_location == LOC_TABLE
        dist = jnp.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1)
        need = radius[:, None] + radius[None, :] + cfg.min_block_gap
        both = on_table[:, None] & on_table[None, :] & ~jnp.eye(3, dtype=bool)
        ok = jnp.all(~both | (dist > need), axis=(1, 2))
        pick = jnp.argmax(ok)  # first valid try (try 0 if none, which the clearance test catches)
        table_xy, table_yaw = xy[pick], yaw_t[pick]

        comp = jnp.asarray(scene.compartment_centers(self.variant), jnp.float32)
        jit = jax.random.uniform(k_comp, (3, 3), minval=-1, maxval=1)
        slider_xy = comp[jnp.clip(condition.block_location - 1, 0, 1)] + jit[:, :2] * jnp.array([0.02, 0.015])
        drawer_c = jnp.asarray(scene.drawer_interior_center(self.variant, 0.0), jnp.float32)
        drawer_xy = jnp.stack([jnp.full(3, drawer_c[0]), jnp.full(3, drawer_c[1]) - drawer_q], -1) + jit[:, :2] * 0.02
        loc = condition.block_location
        xy = jnp.where((loc == LOC_TABLE)[:, None], table_xy,
                       jnp.where((loc == LOC_DRAWER)[:, None], drawer_xy, slider_xy))
        floor = jnp.where(loc == LOC_TABLE, 0.0, jnp.where(loc == LOC_DRAWER, scene.DRAWER_FLOOR_Z, scene.SHELF_TOP_Z))
        z = floor + jnp.asarray(self._block_half[:, 2]) - 0.0005  # touching, so contacts register at reset
        yaw = jnp.where(loc == LOC_TABLE, table_yaw, 0.3 * jit[:, 2])
        return jnp.concatenate([xy, z[:, None]], -1), yaw

    # ------------------------------------------------------------------ step
    def action_base(self, state: State) -> tuple[jax.Array, jax.Array]:
        """The pose ([3] position, [3] euler) that a relative action is added to in this env's
        action frame: the previous target pose, or the tool's current pose (its angles unwrapped
        next to the previous target's, since roll sits at +-pi)."""
        base_pos, base_euler = state.info["target_pos"], state.info["target_euler"]
        if self.config.action_frame == "tool":  # a static choice of the env, not a traced branch
            tool_euler = mat_to_euler(state.data.site_xmat[self._tcp_site].reshape(3, 3))
            base_pos, base_euler = state.data.site_xpos[self._tcp_site], base_euler + wrap_angle(tool_euler - base_euler)
        return base_pos, base_euler

    def step(self, state: State, action: jax.Array) -> State:
        """Advance one 30 Hz control step. action: [7] float in [-1, 1]."""
        action = jnp.asarray(action)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        action = action.astype(jnp.float32)
        finite = jnp.all(jnp.isfinite(action))
        prev_grip = state.info["gripper_action"]
        action = jnp.where(finite, action, jnp.concatenate([jnp.zeros(6), prev_grip[None]]))
        clipped = jnp.any(jnp.abs(action) > 1.0)
        action = jnp.clip(action, -1.0, 1.0)

        data = state.data
        tcp = data.site_xpos[self._tcp_site]
        base_pos, base_euler = self.action_base(state)
        target_pos = base_pos + self.config.pos_scale * action[:3]
        target_pos = tcp + jnp.clip(target_pos - tcp, -MAX_TARGET_LEAD, MAX_TARGET_LEAD)
        target_pos = jnp.clip(target_pos, WORKSPACE[:, 0], WORKSPACE[:, 1])
        target_euler = base_euler + self.config.rot_scale * action[3:6]
        grip = jnp.where(action[6] >= 0, 1.0, -1.0).astype(jnp.float32)

        q_cmd = self._ik(data, target_pos, target_euler)
        # The finger servo target moves at a limited speed (like the Panda hand's ~0.2 m/s):
        # snapping shut in one control step would tunnel the thin fingers through a block.
        finger_goal = jnp.where(grip > 0, scene.FINGER_RANGE, 0.0)
        prev = data.ctrl[7]
        finger = prev + jnp.clip(finger_goal - prev, -self.config.finger_speed, self.config.finger_speed)
        data = data.replace(ctrl=jnp.concatenate([q_cmd, jnp.stack([finger, finger])]))

        def substep(d, _):
            return mjx.step(self.mjx_model, d), None

        new_data, _ = jax.lax.scan(substep, data, None, length=self.config.n_substeps)
        # Never hand out blown-up physics: a diverged step (non-finite, or joint speeds above
        # MAX_QVEL) keeps the previous positions and is counted. Its velocities are zeroed: the
        # previous state already carried the growth, so keeping them would diverge again at
        # every later step and freeze the episode.
        physics_finite = jnp.all(jnp.isfinite(new_data.qpos)) & jnp.all(jnp.isfinite(new_data.qvel))
        diverged = ~(physics_finite & (jnp.max(jnp.abs(new_data.qvel)) <= MAX_QVEL))
        calm = data.replace(qvel=jnp.zeros_like(data.qvel), qacc_warmstart=jnp.zeros_like(data.qacc_warmstart))
        data = jax.tree.map(lambda a, b: jnp.where(diverged, b, a), new_data, calm)

        button_q = data.qpos[self._mech_qadr[2]]
        down = button_q > 0.5 * layout.BUTTON_RANGE
        led = jnp.where(down & ~state.info["button_down"], 1.0 - state.info["led"], state.info["led"])
        info = {
            "target_pos": target_pos,
            "target_euler": target_euler,
            "gripper_action": grip,
            "led": led,
            "button_down": down,
            "step": state.info["step"] + 1,
        }
        info.update(self._oracle_info(data, info))
        metrics = {
            "nonfinite_actions": state.metrics["nonfinite_actions"] + (~finite).astype(jnp.int32),
            "clipped_actions": state.metrics["clipped_actions"] + clipped.astype(jnp.int32),
            "diverged_steps": state.metrics["diverged_steps"] + diverged.astype(jnp.int32),
        }
        return State(data=data, obs=self._observe(data, info), info=info, metrics=metrics)

    def _ik(self, data: mjx.Data, target_pos: jax.Array, target_euler: jax.Array) -> jax.Array:
        """Damped least squares: joint targets [7] that move the tcp towards the target pose."""
        cfg = self.config
        tcp = data.site_xpos[self._tcp_site]
        rot = data.site_xmat[self._tcp_site].reshape(3, 3)
        target_rot = euler_to_mat(target_euler)
        err_rot = 0.5 * jnp.sum(jnp.cross(rot.T, target_rot.T), axis=0)
        err = jnp.concatenate([target_pos - tcp, err_rot])
        jacp, jacr = mjx.jac(self.mjx_model, data, tcp, self._hand_body)
        j = jnp.concatenate([jacp.T, jacr.T])[:, self._arm_dadr]  # [6, 7]
        jjt = j @ j.T + cfg.ik_damping**2 * jnp.eye(6)
        q = data.qpos[self._arm_qadr]
        dq = j.T @ jnp.linalg.solve(jjt, err)
        # The posture term uses an exact (undamped) null-space projector: a damped one would leak
        # the pull towards the home posture into the task and leave a steady tcp offset.
        # (1e-4 keeps it bounded at singular arm poses, where 1e-6 overflowed into NaN physics)
        null = jnp.eye(7) - j.T @ jnp.linalg.solve(j @ j.T + 1e-4 * jnp.eye(6), j)
        dq = dq + cfg.ik_nullspace_gain * null @ (jnp.asarray(self._home_qpos) - q)
        dq = jnp.clip(jnp.where(jnp.isfinite(dq), dq, 0.0), -cfg.ik_max_dq, cfg.ik_max_dq)
        return jnp.clip(q + dq, self._arm_limits[:, 0], self._arm_limits[:, 1])

    # ------------------------------------------------------------------ observations
    def _scene_obs(self, data: mjx.Data, led: jax.Array) -> jax.Array:
        mech = data.qpos[self._mech_qadr]
        bulb = (mech[3] > 0.5 * layout.SWITCH_RANGE).astype(jnp.float32)
        blocks = []
        for i in range(3):
            a = self._block_qadr[i]
            blocks += [data.qpos[a : a + 3], quat_to_euler(data.qpos[a + 3 : a + 7])]
        return jnp.concatenate([mech, jnp.stack([bulb, led])] + blocks).astype(jnp.float32)

    def _robot_obs(self, data: mjx.Data, grip: jax.Array) -> jax.Array:
        rot = data.site_xmat[self._tcp_site].reshape(3, 3)

        width = jnp.sum(data.qpos[self._finger_qadr])
        return jnp.concatenate(
            [data.site_xpos[self._tcp_site], mat_to_euler(rot), width[None], data.qpos[self._arm_qadr], grip[None]]
        ).astype(jnp.float32)

    def _oracle_info(self, data: mjx.Data, info: dict) -> dict:
        """What the task oracle compares between start and end (see envs/tasks.py)."""
        con = data._impl.contact
        touching = con.dist < self.config.contact_dist
        g1, g2 = con.geom[:, 0], con.geom[:, 1]
        valid = (g1 >= 0) & (g2 >= 0)
        blk, cat = jnp.asarray(self._geom_block), jnp.asarray(self._geom_category)
        # both orientations of each contact; rows/cols out of range (-1 -> dump cell) are dropped
        rows = jnp.concatenate([blk[g1], blk[g2]])
        cols = jnp.concatenate([cat[g2], cat[g1]])
        hit = jnp.concatenate([touching & valid] * 2) & (rows >= 0) & (cols >= 0)
        rows = jnp.where(hit, rows, 3)
        cols = jnp.where(hit, cols, layout.N_CONTACT_CATEGORIES)
        grid = jnp.zeros((4, layout.N_CONTACT_CATEGORIES + 1), bool).at[rows, cols].max(hit)
        contacts = grid[:3, : layout.N_CONTACT_CATEGORIES]
        quat = jnp.stack([data.qpos[a + 3 : a + 7] for a in self._block_qadr])
        vel = jnp.stack([data.qvel[a : a + 3] for a in self._block_dadr])
        return {
            "scene_obs": self._scene_obs(data, info["led"]),
            "robot_obs": self._robot_obs(data, info["gripper_action"]),
            "block_contacts": contacts,
            "block_lin_vel": vel,
            "block_quat": quat,
        }

    def geom_rgba(self, info: dict) -> jax.Array:
        """[ngeom, 4] colours with the LED and bulb following their logical state."""
        rgba = jnp.asarray(self._geom_rgba)
        led_on = info["scene_obs"][layout.LED] > 0.5
        bulb_on = info["scene_obs"][layout.LIGHTBULB] > 0.5
        rgba = rgba.at[self._led_geom].set(jnp.where(led_on, jnp.array(scene.LED_ON_RGBA), jnp.array(scene.LED_OFF_RGBA)))
        rgba = rgba.at[self._bulb_geom].set(jnp.where(bulb_on, jnp.array(scene.BULB_ON_RGBA), jnp.array(scene.BULB_OFF_RGBA)))
        return rgba

    def _observe(self, data: mjx.Data, info: dict) -> dict:
        obs = {"robot_obs": info["robot_obs"], "scene_obs": info["scene_obs"]}
        if self.camera is not None:
            rgb, depth = self.camera.render(self.mjx_model, data, self.geom_rgba(info))
            obs["rgb"], obs["depth"] = rgb, depth
        return obs

    # ------------------------------------------------------------------ helpers
    def qpos_groups(self) -> dict[str, np.ndarray]:
        """Named groups of qpos addresses (what a state's picture is made of): "arm" (7 joints),
        "fingers" (2), "mechanisms" (slider, drawer, button, switch), and one per block (7 each)."""
        groups = {"arm": self._arm_qadr, "fingers": self._finger_qadr, "mechanisms": self._mech_qadr}
        for c, a in zip(layout.BLOCKS, self._block_qadr):
            groups[f"{c}_block"] = np.arange(a, a + 7)
        return {k: np.asarray(v, np.int32) for k, v in groups.items()}

    def render_qpos(self, state: State, qpos: jax.Array, lights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """The camera's (rgb [S,S,3] uint8, depth [S,S,1]) of `state` with its joint positions replaced
        by qpos [nq] (kinematics only, no physics step), the LED and bulb as `lights` [2] (led, bulb;
        default the state's own). For counterfactual pictures, e.g. one state's objects beside
        another's arm."""
        if self.camera is None:
            raise ValueError("render_qpos needs a camera (EnvConfig.image_size > 0)")
        if qpos.shape != (self.mj_model.nq,):
            raise ValueError(f"qpos must have shape ({self.mj_model.nq},), got {qpos.shape}")
        data = mjx.kinematics(self.mjx_model, state.data.replace(qpos=qpos))
        scene_obs = state.info["scene_obs"]
        if lights is not None:
            scene_obs = scene_obs.at[layout.LED].set(lights[0]).at[layout.LIGHTBULB].set(lights[1])
        return self.camera.render(self.mjx_model, data, self.geom_rgba({"scene_obs": scene_obs}))

    def oracle_info(self, state: State) -> dict:
        """The oracle's view of a state: scene_obs, robot_obs, block_contacts, block_lin_vel, block_quat."""
        keys = ("scene_obs", "robot_obs", "block_contacts", "block_lin_vel", "block_quat")
        return {k: state.info[k] for k in keys}


class BatchedEnv:
    """jit(vmap(...)) of reset/step over a leading batch axis, compiled once per shape."""

    def __init__(self, env: PlayTableEnv):
        self.env = env
        self.reset = jax.jit(jax.vmap(env.reset))
        self.step = jax.jit(jax.vmap(env.step))
