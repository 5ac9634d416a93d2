"""Task oracle: per-task success and failure cases on constructed start/end infos, batching."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.envs import layout
from clover_jax.envs import tasks as T

BLOCK = {c: i for i, c in enumerate(layout.BLOCKS)}
CAT = {
    "robot": layout.CONTACT_ROBOT,
    "table": layout.CONTACT_TABLE,
    "slider": layout.CONTACT_SLIDER,
    "drawer": layout.CONTACT_DRAWER,
    **{c: layout.CONTACT_BLOCK0 + i for i, c in enumerate(layout.BLOCKS)},
}
BASE_POS = {"red": (0.0, -0.1, 0.485), "blue": (0.15, -0.1, 0.485), "pink": (-0.15, -0.1, 0.485)}


def quat_rpy(roll=0.0, pitch=0.0, yaw=0.0):
    """(w,x,y,z) of R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees."""
    r, p, y = (math.radians(a) / 2 for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def make_info(slider=0.0, drawer=0.0, bulb=0.0, led=0.0, pos=None, rpy=None, contacts=None, vel=None):
    """A numpy info. Defaults: all blocks upright on the table, at rest, robot touching nothing.
    pos/rpy/vel/contacts: dict block -> value (contacts: iterable of category names)."""
    pos = {**BASE_POS, **(pos or {})}
    rpy = rpy or {}
    contacts = {**{c: ("table",) for c in layout.BLOCKS}, **(contacts or {})}
    vel = vel or {}
    scene = np.zeros(layout.SCENE_OBS_DIM, np.float32)
    scene[layout.SLIDER], scene[layout.DRAWER] = slider, drawer
    scene[layout.LIGHTBULB], scene[layout.LED] = bulb, led
    c = np.zeros((3, layout.N_CONTACT_CATEGORIES), bool)
    quat = np.zeros((3, 4), np.float32)
    lin_vel = np.zeros((3, 3), np.float32)
    for name, i in BLOCK.items():
        sl = layout.block_slice(i)
        scene[sl.start : sl.start + 3] = pos[name]
        scene[sl.start + 3 : sl.stop] = np.radians(rpy.get(name, (0.0, 0.0, 0.0)))
        quat[i] = quat_rpy(*rpy.get(name, (0.0, 0.0, 0.0)))
        for k in contacts[name]:
            c[i, CAT[k]] = True
        lin_vel[i] = vel.get(name, (0.0, 0.0, 0.0))
    return {
        "scene_obs": scene,
        "robot_obs": np.zeros(layout.ROBOT_OBS_DIM, np.float32),
        "block_contacts": c,
        "block_lin_vel": lin_vel,
        "block_quat": quat,
    }


def up(color, dz):
    x, y, z = BASE_POS[color]
    return {color: (x, y, z + dz)}


def shift(color, dx=0.0, dy=0.0):
    x, y, z = BASE_POS[color]
    return {color: (x + dx, y + dy, z)}


def cases(name):
    """(success (start, end), [failure (start, end), ...]) for task `name`."""
    s0 = make_info()
    parts = name.split("_")
    if parts[0] == "rotate":
        c, sign = parts[1], (1 if parts[3] == "left" else -1)
        ok = (s0, make_info(rpy={c: (0, 0, sign * 90)}))
        return ok, [
            (s0, make_info(rpy={c: (0, 0, sign * 45)})),  # too little
            (s0, make_info(rpy={c: (0, 0, -sign * 90)})),  # wrong way
            (s0, make_info(rpy={c: (40, 0, sign * 90)})),  # tipped over
            (s0, make_info(rpy={c: (0, 40, sign * 90)})),
            (s0, make_info(rpy={c: (0, 0, sign * 90)}, pos=shift(c, 0.2))),  # moved too far
            (s0, make_info(rpy={c: (0, 0, sign * 90)}, contacts={c: ("robot",)})),  # held in the air
        ]
    if parts[0] == "push" and name != "push_into_drawer":
        c, sign = parts[1], (1 if parts[3] == "right" else -1)
        ok = (s0, make_info(pos=shift(c, sign * 0.15), contacts={c: ("table", "robot")}))
        return ok, [
            (s0, make_info(pos=shift(c, sign * 0.05))),  # too short
            (s0, make_info(pos=shift(c, -sign * 0.15))),  # wrong way
            (s0, make_info(pos=shift(c, sign * 0.15), contacts={c: ("robot",)})),  # carried
            (make_info(contacts={c: ("robot",)}), make_info(pos=shift(c, sign * 0.15))),  # not on surface at start
            (s0, make_info(pos=shift(c, sign * 0.15), contacts={c: ("drawer",)})),  # left the table
        ]
    if name.startswith("move_slider"):
        if name.endswith("left"):
            return (make_info(slider=0.0), make_info(slider=0.2)), [
                (make_info(slider=0.0), make_info(slider=0.1)),
                (make_info(slider=0.28), make_info(slider=0.0)),
            ]
        return (make_info(slider=0.28), make_info(slider=0.05)), [
            (make_info(slider=0.28), make_info(slider=0.2)),
            (make_info(slider=0.0), make_info(slider=0.28)),
        ]
    if name.endswith("_drawer") and parts[0] in ("open", "close"):
        if parts[0] == "open":
            return (make_info(drawer=0.0), make_info(drawer=0.2)), [
                (make_info(drawer=0.0), make_info(drawer=0.1)),
                (make_info(drawer=0.2), make_info(drawer=0.0)),
            ]
        return (make_info(drawer=0.2), make_info(drawer=0.0)), [
            (make_info(drawer=0.2), make_info(drawer=0.1)),
            (make_info(drawer=0.0), make_info(drawer=0.2)),
        ]
    if parts[0] == "lift":
        c, surf = parts[1], parts[3]
        other = {"table": "slider", "slider": "drawer", "drawer": "table"}[surf]
        dz = 0.04 if surf == "slider" else 0.06
        start = make_info(contacts={c: (surf,)})
        ok = (start, make_info(pos=up(c, dz), contacts={c: ("robot",)}))
        return ok, [
            (start, make_info(pos=up(c, 0.02), contacts={c: ("robot",)})),  # not high enough
            (start, make_info(pos=up(c, dz), contacts={c: ("robot", surf)})),  # still on the surface
            (start, make_info(pos=up(c, dz), contacts={c: ()})),  # thrown, not held
            (make_info(contacts={c: (other,)}), make_info(pos=up(c, dz), contacts={c: ("robot",)})),  # wrong source
        ]
    if name.startswith("place_in_"):
        dest = parts[2]
        other = "drawer" if dest == "slider" else "slider"
        start = make_info(contacts={"blue": ("robot",)}, pos=up("blue", 0.1))
        ok = (start, make_info(contacts={"blue": (dest,)}))
        return ok, [
            (start, make_info(contacts={"blue": (dest, "robot")})),  # not released
            (start, make_info(contacts={"blue": (other,)})),  # wrong place
            (make_info(contacts={"blue": ("robot", "table")}), make_info(contacts={"blue": (dest,)})),  # not held
            (  # robot held two blocks at the start
                make_info(contacts={"blue": ("robot",), "red": ("robot", "table")}),
                make_info(contacts={"blue": (dest,)}),
            ),
        ]
    if name == "push_into_drawer":
        ok = (s0, make_info(contacts={"pink": ("drawer",)}))
        return ok, [
            (s0, make_info(contacts={"pink": ("drawer", "robot")})),  # robot touching at end
            (make_info(contacts={"pink": ("table", "robot")}), make_info(contacts={"pink": ("drawer",)})),
            (make_info(contacts={"pink": ("table", "red")}), make_info(contacts={"pink": ("drawer",)})),
            (s0, make_info()),
        ]
    if name == "stack_block":
        start = make_info(contacts={"red": ("robot",)}, pos=up("red", 0.1))
        end_contacts = {"red": ("blue",), "blue": ("table", "red")}
        ok = (start, make_info(contacts=end_contacts))
        return ok, [
            (start, make_info(contacts=end_contacts, vel={"red": (0.0, 0.0, -0.5)})),  # still bouncing
            (start, make_info(contacts={"red": ("blue", "robot"), "blue": ("table", "red")})),  # not released
            (start, make_info(contacts={"red": ("blue", "table"), "blue": ("table", "red")})),  # also on table
            (  # was already on a block
                make_info(contacts={"red": ("blue", "robot"), "blue": ("table", "red")}),
                make_info(contacts=end_contacts),
            ),
        ]
    if name == "unstack_block":
        start = make_info(contacts={"red": ("blue",), "blue": ("table", "red")}, pos=up("red", 0.05))
        ok = (start, make_info())
        return ok, [
            (start, make_info(contacts={"red": ("blue", "table"), "blue": ("table", "red")})),  # still on it
            (  # was also touching the table at the start
                make_info(contacts={"red": ("blue", "table"), "blue": ("table", "red")}),
                make_info(),
            ),
            (  # stack not at rest at the start
                make_info(contacts={"red": ("blue",), "blue": ("table", "red")}, vel={"red": (0.5, 0, 0)}),
                make_info(),
            ),
        ]
    if parts[0] == "turn":
        key = "bulb" if parts[2] == "lightbulb" else "led"
        a, b = (0.0, 1.0) if parts[1] == "on" else (1.0, 0.0)
        return (make_info(**{key: a}), make_info(**{key: b})), [
            (make_info(**{key: a}), make_info(**{key: a})),
            (make_info(**{key: b}), make_info(**{key: a})),
            (make_info(**{key: b}), make_info(**{key: b})),
        ]
    raise AssertionError(name)


_all_jit = jax.jit(T.all_task_success, static_argnames="strict")


def succeeded(start, end, **kw):
    out = np.asarray(_all_jit(start, end, **kw))
    assert out.shape == (T.NUM_TASKS,) and out.dtype == bool
    return {T.TASK_NAMES[i] for i in np.flatnonzero(out)}


_one_jit = jax.jit(T.task_success)


def test_task_names_and_categories():
    assert len(T.TASK_NAMES) == 34 == len(set(T.TASK_NAMES))
    assert T.TASK_NAMES[0] == "rotate_red_block_right" and T.TASK_NAMES[-1] == "turn_off_led"
    assert T.TASK_NAMES.index("place_in_slider") == 25 and T.TASK_NAMES.index("unstack_block") == 29
    assert len(T.CATEGORY_NAMES) == 11 and set(T.TASK_CATEGORY.values()) == set(range(11))
    assert T.task_category_name("rotate_pink_block_left") == T.task_category_name("push_red_block_right")
    assert T.task_category_name("lift_red_block_slider") == "lift_slider"
    assert T.task_category_name("place_in_drawer") == T.task_category_name("place_in_slider") == "place"
    assert T.task_category_name("turn_off_led") == T.task_category_name("turn_on_lightbulb") == "lights"
    assert [T.task_index(n) for n in T.TASK_NAMES] == list(range(34))


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown task 'open_door'.*valid tasks: rotate_red_block_right"):
        T.task_index("open_door")
    s = make_info()
    with pytest.raises(ValueError, match="unknown task"):
        T.task_success("lift_green_block_table", s, s)
    with pytest.raises(ValueError, match="out of range"):
        T.task_success(34, s, s)


def test_bad_info_shape_is_a_clear_error():
    s = make_info()
    bad = {**s, "block_contacts": np.zeros((3, 6), bool)}
    with pytest.raises(ValueError, match="block_contacts"):
        T.all_task_success(s, bad)
    with pytest.raises(KeyError, match="block_quat"):
        T.all_task_success({k: v for k, v in s.items() if k != "block_quat"}, s)


def test_nothing_happens_nothing_succeeds():
    s = make_info()
    assert succeeded(s, s) == set()


@pytest.mark.parametrize("name", T.TASK_NAMES)
def test_task_success_and_failure(name):
    ok, fails = cases(name)
    assert succeeded(*ok) == {name}
    assert bool(_one_jit(T.task_index(name), *ok))
    for k, (s, e) in enumerate(fails):
        assert name not in succeeded(s, e), f"failure case {k} of {name} succeeded"


def test_rotate_yaw_wraps_around():
    start = make_info(rpy={"red": (0, 0, 170)})
    assert succeeded(start, make_info(rpy={"red": (0, 0, -100)})) == {"rotate_red_block_left"}
    assert succeeded(start, make_info(rpy={"red": (0, 0, 100)})) == {"rotate_red_block_right"}


def test_rotate_relative_to_a_tilted_start():
    # a block lying on its side rotated about the world z axis: relative roll/pitch stay 0
    start = make_info(rpy={"blue": (90, 0, 0)})
    end = make_info(rpy={"blue": (90, 0, 90)})
    assert succeeded(start, end) == {"rotate_blue_block_left"}


def test_euler_matches_scipy():
    from scipy.spatial.transform import Rotation

    q = np.random.default_rng(0).normal(size=(64, 4))
    ours = np.asarray(T.quat_to_euler_xyz(jnp.asarray(q)))
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_euler("xyz")
    np.testing.assert_allclose(ours, ref, atol=1e-4)


def test_strict_release_checks():
    s0 = make_info()
    rot_held = make_info(rpy={"red": (0, 0, 90)}, contacts={"red": ("table", "robot")})
    assert "rotate_red_block_left" in succeeded(s0, rot_held)
    assert "rotate_red_block_left" not in succeeded(s0, rot_held, strict=True)

    lift_start = make_info(contacts={"red": ("table", "robot")})
    lift_end = make_info(pos=up("red", 0.1), contacts={"red": ("robot",)})
    assert "lift_red_block_table" in succeeded(lift_start, lift_end)
    assert "lift_red_block_table" not in succeeded(lift_start, lift_end, strict=True)

    st = make_info(contacts={"red": ("blue",), "blue": ("table", "red")}, pos=up("red", 0.05))
    lifted_off = make_info(contacts={"red": ("robot",)}, pos=up("red", 0.1))
    assert "unstack_block" in succeeded(st, lifted_off)
    assert "unstack_block" not in succeeded(st, lifted_off, strict=True)


def _all_pairs():
    pairs, labels = [], []
    for name in T.TASK_NAMES:
        ok, fails = cases(name)
        for p in [ok, *fails]:
            pairs.append(p)
            labels.append(name)
    return pairs, labels


def _stack(infos):
    return {k: np.stack([i[k] for i in infos]) for k in infos[0]}


def test_batched_equals_per_element_and_jit_vmap():
    pairs, labels = _all_pairs()
    starts, ends = _stack([p[0] for p in pairs]), _stack([p[1] for p in pairs])
    per = np.stack([np.asarray(_all_jit(s, e)) for s, e in pairs])
    batched = np.asarray(_all_jit(starts, ends))
    np.testing.assert_array_equal(batched, per)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(T.all_task_success))(starts, ends)), per)

    # two leading batch dims
    n = len(pairs) // 2 * 2
    s2 = {k: v[:n].reshape((2, n // 2) + v.shape[1:]) for k, v in starts.items()}
    e2 = {k: v[:n].reshape((2, n // 2) + v.shape[1:]) for k, v in ends.items()}
    np.testing.assert_array_equal(np.asarray(_all_jit(s2, e2)).reshape(n, -1), per[:n])

    # one (traced) task id per element
    tid = np.array([T.task_index(lab) for lab in labels], np.int32)
    one = np.asarray(jax.jit(T.task_success)(tid, starts, ends))
    np.testing.assert_array_equal(one, per[np.arange(len(tid)), tid])
    # a scalar task id broadcasts over the batch
    by_name = jax.jit(lambda s, e: T.task_success("open_drawer", s, e))
    np.testing.assert_array_equal(np.asarray(by_name(starts, ends)), per[:, 14])
