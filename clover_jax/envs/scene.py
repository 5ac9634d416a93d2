"""MJCF of the CALVIN-like play table: desk, sliding door, drawer, button + LED, switch + bulb,
three blocks, and a 7-DoF arm with the Franka Panda's kinematics built from primitives.

World frame: x to the right (seen from the robot), y away from the robot, z up; the desk top is
z = 0. The robot stands in front of the desk at `ROBOT_BASE`. Everything is built from boxes,
capsules and spheres so that MJX collision and ray casting stay cheap.

Contacts are filtered by contype/conaffinity bits so that only these pairs are ever checked:
blocks vs (desk top, shelf floor, drawer floor/walls, other blocks, fingers) and
fingers vs (desk top, drawer handle, door handle, button, switch knob).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import warnings

import numpy as np

from clover_jax.envs import layout

# --- contact bits -------------------------------------------------------------------------
_SURFACE = 1  # static/moving surfaces blocks rest on
_BLOCK = 2
_FINGER = 4
_MECHANISM = 8  # handles, button, switch knob: touched by fingers only
_DESK = 16  # the desk top is also touched by fingers

ROBOT_BASE = np.array([0.0, -0.46, 0.0])
DESK_HALF = np.array([0.56, 0.23, 0.02])  # desk top box half sizes; centred at y=+0.01
DESK_CENTER = np.array([0.0, 0.01, -0.02])
DESK_FRONT_Y = DESK_CENTER[1] - DESK_HALF[1]  # -0.22

# Table region where blocks are placed at reset (block centres), [x_lo, x_hi], [y_lo, y_hi].
TABLE_REGION = np.array([[-0.20, 0.16], [-0.17, -0.03]])
BUTTON_Y = 0.12
LED_Y = 0.05
SWITCH_Y = 0.03
SHELF_TOP_Z = 0.04  # floor of the slider compartments
SHELF_Y = (0.08, 0.23)
COMPARTMENT_HALF_WIDTH = 0.09
DRAWER_FLOOR_Z = -0.12
DRAWER_INNER_HALF = np.array([0.12, 0.10])  # interior half sizes x, y
DRAWER_CLOSED_CENTER_Y = -0.13  # interior centre y when closed
DRAWER_HANDLE_OFFSET = 0.065  # handle bar in front of the drawer's face

# Franka Panda, Craig's modified DH: a_{i-1}, d_i, alpha_{i-1}
PANDA_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
PANDA_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
PANDA_ALPHA = (0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2)
PANDA_FLANGE = 0.107
PANDA_TCP = 0.1034
PANDA_LIMITS = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ]
)
PANDA_LINK_MASS = (3.0, 3.0, 2.5, 2.5, 2.5, 1.5, 0.6)
FINGER_RANGE = 0.04  # each finger opens 0.04 m
# A ready pose: gripper pointing down, about 0.3 m in front of the base.
HOME_QPOS = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
JOINT_KP = (900.0, 900.0, 700.0, 700.0, 400.0, 300.0, 200.0)

BLOCK_SIZES = {  # full extents (x, y, z) in m, CALVIN's
    "small": (0.05, 0.05, 0.05),
    "middle": (0.07, 0.05, 0.05),
    "big": (0.10, 0.05, 0.05),
}
BLOCK_RGBA = {
    "red": (0.85, 0.10, 0.10, 1.0),
    "blue": (0.10, 0.25, 0.90, 1.0),
    "pink": (0.95, 0.45, 0.75, 1.0),
}
LED_OFF_RGBA = (0.15, 0.25, 0.15, 1.0)
LED_ON_RGBA = (0.10, 1.00, 0.10, 1.0)
BULB_OFF_RGBA = (0.45, 0.45, 0.40, 1.0)
BULB_ON_RGBA = (1.00, 0.95, 0.20, 1.0)
# The hand's bar spans the finger axis (20 cm), so its colour makes the gripper's yaw visible at
# low resolution; the fingers' colour makes the opening visible.
HAND_RGBA = (0.10, 0.80, 0.85, 1.0)
FINGER_RGBA = (1.00, 0.60, 0.05, 1.0)
# Optional yaw marker (Appearance.hand_marker): a visual-only bar across the hand's bar (along the
# hand's x), so that from the high static camera the hand reads as a cross whose arms stick out
# past the wrist at every yaw; without it the wrist's capsules hide most of the hand from above.
HAND_MARKER_RGBA = (0.55, 0.95, 0.10, 1.0)
HAND_MARKER_HALF = (0.11, 0.012, 0.006)


@dataclasses.dataclass(frozen=True)
class SceneVariant:
    """What differs between CALVIN's scenes A-D: desk colour, fixture x-positions, block sizes."""

    name: str
    desk_rgba: tuple[float, float, float, float]
    slider_x: float  # centre of the shelf (between the two compartments)
    drawer_x: float
    button_x: float
    switch_x: float
    block_sizes: tuple[str, str, str]  # sizes of red, blue, pink


SCENES = {
    "A": SceneVariant("A", (0.78, 0.63, 0.45, 1.0), -0.04, 0.36, -0.34, 0.31, ("middle", "big", "small")),
    "B": SceneVariant("B", (0.55, 0.60, 0.68, 1.0), 0.02, 0.33, -0.28, 0.34, ("small", "big", "middle")),
    "C": SceneVariant("C", (0.62, 0.70, 0.55, 1.0), -0.07, 0.38, -0.36, 0.28, ("big", "small", "middle")),
    "D": SceneVariant("D", (0.70, 0.68, 0.62, 1.0), 0.0, 0.35, -0.31, 0.32, ("middle", "small", "big")),
}


def get_scene(name: str) -> SceneVariant:
    """The scene variant called `name` (one of A, B, C, D)."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; valid scenes are {sorted(SCENES)}")
    return SCENES[name]


def block_half_sizes(variant: SceneVariant) -> np.ndarray:
    """[3, 3] half extents of the red, blue, pink blocks in this scene."""
    return np.array([BLOCK_SIZES[s] for s in variant.block_sizes]) / 2.0


def compartment_centers(variant: SceneVariant) -> np.ndarray:
    """[2, 2] xy centres of the left and right slider compartments."""
    y = 0.5 * (SHELF_Y[0] + SHELF_Y[1])
    dx = COMPARTMENT_HALF_WIDTH + 0.01
    return np.array([[variant.slider_x - dx, y], [variant.slider_x + dx, y]])


def drawer_interior_center(variant: SceneVariant, drawer_q: float) -> np.ndarray:
    """xyz of the drawer floor's centre (top surface) when the drawer joint is at `drawer_q`."""
    return np.array([variant.drawer_x, DRAWER_CLOSED_CENTER_Y - drawer_q, DRAWER_FLOOR_Z])


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _box(name, pos, half, rgba, contype=0, conaffinity=0, extra="") -> str:
    return (
        f'<geom name="{name}" type="box" pos="{_fmt(pos)}" size="{_fmt(half)}" rgba="{_fmt(rgba)}" '
        f'contype="{contype}" conaffinity="{conaffinity}" {extra}/>'
    )


def _rot_x_quat(alpha: float) -> np.ndarray:
    return np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])


def _arm_xml(hand_quat: np.ndarray, hand_marker: bool = False) -> str:
    """Nested bodies link1..link7 (one hinge about each body's z), then hand, fingers, tcp site;
    with `hand_marker` a visual-only bar across the hand (HAND_MARKER_RGBA)."""
    white = (0.92, 0.92, 0.92, 1.0)
    dark = (0.25, 0.25, 0.28, 1.0)
    parts = []
    # Capsules that sketch the Panda's links (visual only; the arm does not collide).
    link_geoms = [
        f'<geom type="capsule" fromto="0 0 -0.14 0 0 0.05" size="0.06" rgba="{_fmt(white)}" contype="0" conaffinity="0"/>',
        f'<geom type="capsule" fromto="0 0 0 0 -0.12 0" size="0.06" rgba="{_fmt(white)}" contype="0" conaffinity="0"/>',
        f'<geom type="capsule" fromto="0 0 -0.2 0 0 0" size="0.055" rgba="{_fmt(white)}" contype="0" conaffinity="0"/>',
        f'<geom type="capsule" fromto="0 0 0 -0.0825 0.1 0" size="0.055" rgba="{_fmt(dark)}" contype="0" conaffinity="0"/>',
        f'<geom type="capsule" fromto="0 0 -0.25 0 0 -0.05" size="0.05" rgba="{_fmt(white)}" contype="0" conaffinity="0"/>',
        f'<geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045" rgba="{_fmt(white)}" contype="0" conaffinity="0"/>',
        f'<geom type="capsule" fromto="0 0 0 0 0 {PANDA_FLANGE - 0.02}" size="0.04" rgba="{_fmt(dark)}" contype="0" conaffinity="0"/>',
    ]
    for i in range(7):
        pos = np.array([PANDA_A[i], 0.0, 0.0]) + np.array(
            [0.0, -np.sin(PANDA_ALPHA[i]) * PANDA_D[i], np.cos(PANDA_ALPHA[i]) * PANDA_D[i]]
        )
        lo, hi = PANDA_LIMITS[i]
        parts.append(
            f'<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(_rot_x_quat(PANDA_ALPHA[i]))}" gravcomp="1">'
            f'<inertial pos="0 0 0" mass="{PANDA_LINK_MASS[i]}" diaginertia="0.02 0.02 0.02"/>'
            f'<joint name="joint{i + 1}" type="hinge" axis="0 0 1" range="{lo} {hi}" armature="0.1" damping="1"/>'
            + link_geoms[i]
        )
    # Hand at the flange: fingers slide along the hand's y axis; tcp 0.1034 beyond the flange.
    finger_half = np.array([0.012, 0.008, 0.025])
    finger_z = PANDA_TCP  # finger pads centred on the tcp
    hand = (
        f'<body name="hand" pos="0 0 {PANDA_FLANGE}" quat="{_fmt(hand_quat)}" gravcomp="1">'
        '<inertial pos="0 0 0.04" mass="0.7" diaginertia="0.003 0.003 0.003"/>'
        + _box("hand_geom", (0, 0, 0.045), (0.025, 0.1, 0.028), HAND_RGBA)
        + (_box("hand_marker", (0, 0, 0.02), HAND_MARKER_HALF, HAND_MARKER_RGBA) if hand_marker else "")
        + f'<site name="tcp" pos="0 0 {PANDA_TCP}" size="0.005"/>'
        + f'<body name="finger_left" pos="0 0 0" gravcomp="1">'
        '<inertial pos="0 0 0.1" mass="0.3" diaginertia="1e-4 1e-4 1e-4"/>'
        f'<joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_RANGE}" armature="0.01" damping="5"/>'
        + _box(
            "finger_left_geom", (0, finger_half[1], finger_z), finger_half, FINGER_RGBA,
            _FINGER, _BLOCK | _MECHANISM | _DESK, 'condim="4" friction="1.5 0.02 0.002" priority="1" solref="0.017 1" solimp="0.95 0.99 0.001"',
        )
        + "</body>"
        + f'<body name="finger_right" pos="0 0 0" gravcomp="1">'
        '<inertial pos="0 0 0.1" mass="0.3" diaginertia="1e-4 1e-4 1e-4"/>'
        f'<joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_RANGE}" armature="0.01" damping="5"/>'
        + _box(
            "finger_right_geom", (0, -finger_half[1], finger_z), finger_half, FINGER_RGBA,
            _FINGER, _BLOCK | _MECHANISM | _DESK, 'condim="4" friction="1.5 0.02 0.002" priority="1" solref="0.017 1" solimp="0.95 0.99 0.001"',
        )
        + "</body></body>"
    )
    return "".join(parts) + hand + "</body>" * 7


def _world_xml(v: SceneVariant) -> str:
    """Desk, shelf with sliding door, drawer, button + LED, switch + bulb, three blocks."""
    grey = (0.55, 0.55, 0.58, 1.0)
    wood = tuple(np.clip(np.array(v.desk_rgba) * 0.8, 0, 1)[:3]) + (1.0,)
    g = []
    # Desk top (blocks rest on it; fingers may touch it) and a visual front skirt/legs.
    g.append(_box("desk", DESK_CENTER, DESK_HALF, v.desk_rgba, _SURFACE | _DESK, 0, 'material="matte"'))
    for sx in (-1, 1):
        g.append(_box(f"desk_leg_{sx}", (sx * 0.53, -0.19, -0.35), (0.025, 0.025, 0.33), wood))
    # Shelf (slider compartments) at the back: floor platform collides; walls are visual.
    sy0, sy1 = SHELF_Y
    shelf_w = 2 * COMPARTMENT_HALF_WIDTH + 0.03
    g.append(
        _box("shelf_floor", (v.slider_x, 0.5 * (sy0 + sy1), SHELF_TOP_Z / 2),
             (shelf_w, 0.5 * (sy1 - sy0), SHELF_TOP_Z / 2), wood, _SURFACE, 0)
    )
    g.append(_box("shelf_back", (v.slider_x, sy1 + 0.01, 0.12), (shelf_w, 0.01, 0.12), wood))
    g.append(_box("shelf_divider", (v.slider_x, 0.5 * (sy0 + sy1), 0.09), (0.008, 0.5 * (sy1 - sy0), 0.05), wood))
    for sx in (-1, 1):
        g.append(_box(f"shelf_side_{sx}", (v.slider_x + sx * shelf_w, 0.5 * (sy0 + sy1), 0.1),
                      (0.01, 0.5 * (sy1 - sy0) + 0.01, 0.1), wood))
    # Sliding door in front of the shelf: q=0 door covers the right compartment, +q moves it left.
    door_x0 = v.slider_x + COMPARTMENT_HALF_WIDTH + 0.01
    g.append(
        f'<body name="slider" pos="{_fmt((door_x0, sy0 - 0.015, 0.0))}">'
        f'<joint name="slider" type="slide" axis="-1 0 0" range="0 {layout.SLIDER_RANGE}" damping="20" frictionloss="2"/>'
        + _box("door_panel", (0, 0, 0.11), (COMPARTMENT_HALF_WIDTH + 0.005, 0.006, 0.075), (0.35, 0.55, 0.75, 1.0))
        + _box("door_handle", (0, -0.03, 0.10), (0.012, 0.012, 0.04), (0.2, 0.2, 0.22, 1.0), _MECHANISM, 0)
        + _box("door_handle_bar", (0, -0.017, 0.10), (0.006, 0.012, 0.01), (0.2, 0.2, 0.22, 1.0))
        + "</body>"
    )
    # Drawer under the desk top, opening towards the robot (+q = open = -y).
    dx, dy = DRAWER_INNER_HALF
    wall = 0.008
    wall_h = 0.03
    fz = DRAWER_FLOOR_Z
    drawer_rgba = (0.65, 0.45, 0.30, 1.0)
    g.append(
        f'<body name="drawer" pos="{_fmt((v.drawer_x, DRAWER_CLOSED_CENTER_Y, 0.0))}">'
        f'<joint name="drawer" type="slide" axis="0 -1 0" range="0 {layout.DRAWER_RANGE}" damping="30" frictionloss="3"/>'
        + _box("drawer_floor", (0, 0, fz - 0.005), (dx + wall, dy + wall, 0.005), drawer_rgba, _SURFACE, 0)
        + _box("drawer_wall_front", (0, -dy - wall, fz + wall_h), (dx + wall, wall, wall_h + 0.005), drawer_rgba, _SURFACE, 0)
        + _box("drawer_wall_back", (0, dy + wall, fz + wall_h), (dx + wall, wall, wall_h), drawer_rgba, _SURFACE, 0)
        + _box("drawer_wall_left", (-dx - wall, 0, fz + wall_h), (wall, dy, wall_h), drawer_rgba, _SURFACE, 0)
        + _box("drawer_wall_right", (dx + wall, 0, fz + wall_h), (wall, dy, wall_h), drawer_rgba, _SURFACE, 0)
        + _box("drawer_face", (0, -dy - 2 * wall - 0.004, -0.075), (dx + 0.02, 0.004, 0.07), drawer_rgba)
        + _box("drawer_handle", (0, -dy - 2 * wall - DRAWER_HANDLE_OFFSET, -0.05), (0.07, 0.008, 0.01), (0.2, 0.2, 0.22, 1.0), _MECHANISM, 0)
        + _box("drawer_handle_post_l", (-0.06, -dy - 2 * wall - DRAWER_HANDLE_OFFSET / 2, -0.05), (0.006, DRAWER_HANDLE_OFFSET / 2, 0.006), (0.2, 0.2, 0.22, 1.0))
        + _box("drawer_handle_post_r", (0.06, -dy - 2 * wall - DRAWER_HANDLE_OFFSET / 2, -0.05), (0.006, DRAWER_HANDLE_OFFSET / 2, 0.006), (0.2, 0.2, 0.22, 1.0))
        + "</body>"
    )
    # Button (spring-returning, pressed along -z) and the green LED beside it.
    g.append(_box("button_base", (v.button_x, BUTTON_Y, 0.004), (0.04, 0.04, 0.004), grey))
    g.append(
        f'<body name="button" pos="{_fmt((v.button_x, BUTTON_Y, 0.0))}">'
        f'<joint name="button" type="slide" axis="0 0 -1" range="0 {layout.BUTTON_RANGE}" stiffness="300" springref="0" damping="3"/>'
        + _box("button_cap", (0, 0, 0.024), (0.025, 0.025, 0.016), (0.9, 0.9, 0.9, 1.0), _MECHANISM, 0)
        + "</body>"
    )
    g.append(_box("led", (v.button_x, LED_Y, 0.006), (0.02, 0.02, 0.006), LED_OFF_RGBA))
    # Switch: a knob that slides along +x on a rail; the bulb behind it is on past half way.
    g.append(_box("switch_rail", (v.switch_x, SWITCH_Y, 0.004), (0.075, 0.012, 0.004), grey))
    g.append(
        f'<body name="switch" pos="{_fmt((v.switch_x - layout.SWITCH_RANGE / 2, SWITCH_Y, 0.0))}">'
        f'<joint name="switch" type="slide" axis="1 0 0" range="0 {layout.SWITCH_RANGE}" damping="15" frictionloss="2"/>'
        + _box("switch_knob", (0, 0, 0.035), (0.014, 0.014, 0.035), (0.95, 0.95, 0.95, 1.0), _MECHANISM, 0)
        + "</body>"
    )
    g.append(_box("bulb_post", (v.switch_x, SWITCH_Y + 0.09, 0.06), (0.01, 0.01, 0.06), grey))
    g.append(f'<geom name="bulb" type="sphere" pos="{_fmt((v.switch_x, SWITCH_Y + 0.09, 0.15))}" size="0.035" '
             f'rgba="{_fmt(BULB_OFF_RGBA)}" contype="0" conaffinity="0"/>')
    # Blocks: free bodies; initial poses are set at reset.
    halves = block_half_sizes(v)
    for i, color in enumerate(layout.BLOCKS):
        g.append(
            f'<body name="{color}_block" pos="{_fmt((-0.1 + 0.1 * i, -0.1, halves[i][2]))}">'
            f'<freejoint name="{color}_block"/>'
            + _box(f"{color}_block", (0, 0, 0), halves[i], BLOCK_RGBA[color], _BLOCK, _SURFACE | _BLOCK | _FINGER,
                   'mass="1" friction="1.0 0.01 0.001"')
            + "</body>"
        )
    return "".join(g)


# Static camera: position, look-at point and vertical field of view (degrees). High above the
# desk's front-right, framing the workspace (buttons to drawer) so that a 5 cm block covers about
# 4 px at 64 px; a farther, wider view (fovy 50 from 1.6 m) left the gripper's yaw invisible.
CAMERA_POS = np.array([0.45, -0.55, 1.45])
CAMERA_TARGET = np.array([-0.02, -0.06, 0.0])
CAMERA_FOVY = 38.0


def _camera_xml(pos=None, target=None, fovy=None) -> str:
    """The static third-person camera (defaults: CAMERA_POS, CAMERA_TARGET, CAMERA_FOVY), above
    the desk's front-right, so that the arm (standing at the front) hides little of the desk."""
    pos = np.asarray(CAMERA_POS if pos is None else pos, dtype=float)
    target = np.asarray(CAMERA_TARGET if target is None else target, dtype=float)
    fovy = CAMERA_FOVY if fovy is None else fovy
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return f'<camera name="static" pos="{_fmt(pos)}" xyaxes="{_fmt(right)} {_fmt(up)}" fovy="{fovy:g}"/>'


def build_scene_xml(variant: str | SceneVariant = "A", hand_quat: np.ndarray | None = None,
                    max_geom_pairs: int = -1, timestep: float = 1.0 / 240.0, hand_marker: bool = False) -> str:
    """MJCF text of the whole scene for a variant (A, B, C or D); `hand_marker` adds the
    visual-only yaw marker to the hand (no contact, no mass: the physics is unchanged).

    max_geom_pairs > 0 turns on MJX's broad phase: per collision function only the that many
    nearest geom pairs get a narrow phase and contact slots (native MuJoCo ignores it)."""
    v = get_scene(variant) if isinstance(variant, str) else variant
    if hand_quat is None:
        hand_quat = HAND_QUAT
    base_quat = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # robot x axis -> world +y
    kp = JOINT_KP
    actuators = "".join(
        f'<position name="act{i + 1}" joint="joint{i + 1}" kp="{kp[i]}" kv="{0.08 * kp[i]:.4g}" '
        f'ctrlrange="{PANDA_LIMITS[i, 0]} {PANDA_LIMITS[i, 1]}" forcerange="-150 150"/>'
        for i in range(7)
    )
    actuators += "".join(
        f'<position name="{n}" joint="{n}" kp="1000" kv="30" ctrlrange="0 {FINGER_RANGE}" forcerange="-30 30"/>'
        for n in ("finger_left", "finger_right")
    )
    return f"""<mujoco model="clover_play_table_{v.name}">
  <compiler angle="radian" autolimits="true"/>
  <custom><numeric name="max_geom_pairs" data="{int(max_geom_pairs)}"/></custom>
  <option timestep="{timestep:.8f}" integrator="implicitfast" cone="pyramidal" impratio="10" iterations="8" ls_iterations="8">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="256" offheight="256"/></visual>
  <asset><material name="matte" rgba="1 1 1 1"/></asset>
  <worldbody>
    <light pos="0 -0.5 1.5" dir="0 0.3 -1" directional="true"/>
    {_camera_xml()}
    <body name="robot_base" pos="{_fmt(ROBOT_BASE)}" quat="{_fmt(base_quat)}">
      <geom type="cylinder" pos="0 0 -0.2" size="0.08 0.2" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
      {_arm_xml(hand_quat, hand_marker)}
    </body>
    {_world_xml(v)}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""


def _compute_hand_quat() -> np.ndarray:
    """Hand orientation on the flange such that at HOME_QPOS the tcp frame is
    x = world +x, y = world -y, z = world -z (gripper down, fingers closing along world y)."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(build_scene_xml("A", hand_quat=np.array([1.0, 0, 0, 0])))
    d = mujoco.MjData(m)
    d.qpos[:7] = HOME_QPOS
    mujoco.mj_kinematics(m, d)
    flange_r = d.xmat[m.body("link7").id].reshape(3, 3)
    desired = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    rel = flange_r.T @ desired
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rel.reshape(-1))
    return q


HAND_QUAT = np.array([1.0, 0.0, 0.0, 0.0])
HAND_QUAT = _compute_hand_quat()


# --- appearance signature ------------------------------------------------------------------
SUPERSAMPLE_FACTORS = (1, 2, 3, 4)  # the renderer's rays per pixel along each axis that signatures know


@dataclasses.dataclass(frozen=True)
class Appearance:
    """The options that change what the static camera's frames look like beyond the scene itself:
    the renderer's supersampling (rays per pixel along each axis, averaged) and the hand's yaw
    marker. The defaults are the look of all data made before these options existed."""

    supersample: int = 1
    hand_marker: bool = False

    def __post_init__(self):
        s = self.supersample
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or int(s) not in SUPERSAMPLE_FACTORS:
            raise ValueError(f"supersample must be one of {SUPERSAMPLE_FACTORS} (rays per pixel along each axis), "
                             f"got {s!r}")
        if not isinstance(self.hand_marker, (bool, np.bool_)):
            raise ValueError(f"hand_marker must be a bool, got {self.hand_marker!r}")

    def describe(self) -> str:
        return f"supersample {self.supersample}, hand marker {'on' if self.hand_marker else 'off'}"


APPEARANCES = tuple(Appearance(s, m) for m in (False, True) for s in SUPERSAMPLE_FACTORS)


def _geometry_signature(hand_marker: bool) -> str:
    import mujoco

    h = hashlib.sha256()
    for name in sorted(SCENES):
        m = mujoco.MjModel.from_xml_string(build_scene_xml(name, hand_marker=hand_marker))
        for arr in (m.geom_type, m.geom_size, m.geom_pos, m.geom_quat, m.geom_bodyid, m.geom_rgba, m.geom_matid,
                    m.mat_rgba, m.body_pos, m.body_quat, m.body_parentid, m.cam_pos, m.cam_quat, m.cam_fovy):
            a = np.asarray(arr)
            h.update(np.ascontiguousarray(a.astype(np.float64) if a.dtype.kind == "f" else a.astype(np.int64)).tobytes())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=len(APPEARANCES))
def appearance_signature(look: Appearance = Appearance()) -> str:
    """16 hex digits of sha256 over what the static camera sees in every scene variant: each geom's
    type, size, pose in its body, body, colour and material colour, the bodies' poses and tree, and
    the cameras' poses and fields of view, with the hand marker as `look` says; supersampling
    above 1 is mixed in (the default look gives the signature data had before these options).
    Physics-only settings (friction, gains, masses) do not enter. A dataset records it, and every
    model trained on that data inherits it through its checkpoint's dataset statistics, so a
    model trained on frames that looked different (another camera, other colours, extra geoms on
    the hand, other supersampling) is refused rather than silently evaluated on images it never
    saw (`check_appearance`), and an env built for a checkpoint renders as its data did
    (`recorded_look`)."""
    base = _geometry_signature(bool(look.hand_marker))
    s = look.supersample
    return base if s == 1 else hashlib.sha256(f"{base}/supersample={s}".encode()).hexdigest()[:16]


def recorded_look(dataset_stats: dict | None) -> Appearance:
    """The Appearance a checkpoint's (or dataset's) frames were rendered with, read from its
    appearance signature: the default look when none is recorded. A signature of another scene is
    an error (the one `check_appearance` gives)."""
    have = recorded_appearance(dataset_stats)
    if have is None:
        return Appearance()
    look = _look_of(have)
    if look is None:
        raise ValueError(_other_scene_message("the data", have))
    return look


def _look_of(signature: str) -> Appearance | None:
    """The Appearance of this code's scenes whose signature is `signature`, or None."""
    return next((look for look in APPEARANCES if appearance_signature(look) == signature), None)


def _other_scene_message(what: str, have: str) -> str:
    known = "; ".join(f"{appearance_signature(look)} [{look.describe()}]" for look in APPEARANCES)
    return (f"{what} was trained on frames of a scene that looks different from this env's "
            f"(appearance signature {have}; this code renders {known}: another camera, other colours "
            f"or geometry); regenerate the data with this version and retrain")


def recorded_appearance(dataset_stats: dict | None) -> str | None:
    """The appearance signature in a checkpoint's dataset statistics (policy and planner loaders
    nest the dataset's figures under "dataset"), or None when the data predates signatures or was
    not rendered from this scene (synthetic test data)."""
    s = dataset_stats or {}
    return s.get("scene_signature") or (s.get("dataset") or {}).get("scene_signature")


def check_appearance(dataset_stats: dict | None, what: str, look: Appearance | None = None) -> None:
    """Refuse a model (`what`, for the message) whose training data was rendered from scenes that
    look different from this code's, or (when `look` is given: the env it will act in) with
    another Appearance; warn when its data records no signature."""
    have = recorded_appearance(dataset_stats)
    if have is None:
        warnings.warn(f"{what}: its training data records no scene appearance signature (made before signatures "
                      f"existed, or not rendered from this scene); it may have seen frames that look different "
                      f"from this env's (signature {appearance_signature()})", stacklevel=2)
        return
    trained = _look_of(have)
    if trained is None:
        raise ValueError(_other_scene_message(what, have))
    if look is not None and trained != look:
        raise ValueError(f"{what} was trained on frames rendered with {trained.describe()}, but the env renders "
                         f"with {look.describe()}: build the env from that checkpoint's data (env_config_for) or "
                         f"retrain on data rendered like the env's")


def check_frames_match(data_signature: str | None, dataset_stats: dict | None, what: str, data: str) -> None:
    """Refuse to score a model (`what`) on frames (the dataset at `data`, signature
    `data_signature`) that were rendered differently from its training data (another scene
    version or supersampling). Either signature unknown: no check."""
    have = recorded_appearance(dataset_stats)
    if data_signature and have and data_signature != have:
        raise ValueError(f"{what} was trained on frames with appearance signature {have}, but the data at {data!r} "
                         f"was rendered with {data_signature} (another scene version or supersampling): pass "
                         f"the dataset it was trained on")
