"""Index layout of the benchmark's state vectors, shared by the env, the task oracle and the experts.

`robot_obs` [15] (CALVIN order):
    0:3   tcp position (world, m)
    3:6   tcp orientation, euler xyz (R = Rz(yaw) @ Ry(pitch) @ Rx(roll)), rad
    6     gripper opening width (m, 0 .. 0.08)
    7:14  the 7 arm joint angles (rad)
    14    last gripper action (+1 open, -1 close)

`scene_obs` [24] (CALVIN order):
    0     sliding door joint (m, 0 .. SLIDER_RANGE; + moves the door left, i.e. -x)
    1     drawer joint (m, 0 closed .. DRAWER_RANGE open)
    2     button joint (m, 0 up .. BUTTON_RANGE pressed)
    3     switch joint (m, 0 .. SWITCH_RANGE; bulb on while past half)
    4     lightbulb logical state (0/1)
    5     green LED logical state (0/1)
    6:12  red block  xyz + euler xyz
    12:18 blue block xyz + euler xyz
    18:24 pink block xyz + euler xyz

Contacts, as `block_contacts` [3, N_CONTACT_CATEGORIES] bool: row = block (red, blue, pink),
column = what the block touches (see CONTACT_* below).
"""

BLOCKS = ("red", "blue", "pink")

# robot_obs slices
TCP_POS = slice(0, 3)
TCP_EULER = slice(3, 6)
GRIPPER_WIDTH = 6
GRIPPER_MAX_WIDTH = 0.08  # both fingers fully open (scene.FINGER_RANGE each)
# closed fingers stand further apart than this (m) only on an object: on a block ~0.045-0.05, on
# nothing they close to ~0
HOLD_MIN_WIDTH = 0.02
ARM_JOINTS = slice(7, 14)
GRIPPER_ACTION = 14
ROBOT_OBS_DIM = 15

# scene_obs slices
SLIDER = 0
DRAWER = 1
BUTTON = 2
SWITCH = 3
LIGHTBULB = 4
LED = 5
SCENE_OBS_DIM = 24


def block_slice(i: int) -> slice:
    """scene_obs slice of block i's xyz + euler."""
    return slice(6 + 6 * i, 12 + 6 * i)


# contact categories (columns of block_contacts)
CONTACT_ROBOT = 0  # hand or fingers
CONTACT_TABLE = 1  # desk top
CONTACT_SLIDER = 2  # the shelf floor behind the sliding door
CONTACT_DRAWER = 3  # drawer floor or walls
CONTACT_BLOCK0 = 4  # + block index: red 4, blue 5, pink 6
N_CONTACT_CATEGORIES = 7

# joint ranges (CALVIN's, scaled by CALVIN's 0.8 where it applies)
SLIDER_RANGE = 0.28
DRAWER_RANGE = 0.22
BUTTON_RANGE = 0.02
SWITCH_RANGE = 0.088
