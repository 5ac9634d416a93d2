"""The MJX play-table env: construction, reset conditions, control, bad actions, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.envs import layout, scene
from clover_jax.envs.env import LOC_DRAWER, LOC_SLIDER_LEFT, LOC_SLIDER_RIGHT, LOC_TABLE, InitialCondition, PlayTableEnv


@pytest.fixture(scope="session")
def env():
    return PlayTableEnv("A")


@pytest.fixture(scope="session")
def batched(env):
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    return reset, step


@pytest.fixture(scope="session")
def scan_random(env):
    """jit of a lax.scan of random actions (scaled by `scale`) over a batch of envs."""

    def run(states, rng, scale, n):
        def body(st, k):
            a = scale * jax.random.uniform(k, (st.obs["robot_obs"].shape[0], 7), minval=-1, maxval=1)
            return jax.vmap(env.step)(st, a), st.obs["robot_obs"][:, :3]

        return jax.lax.scan(body, states, jax.random.split(rng, n))

    return jax.jit(run, static_argnums=3)


def _cond(**kw):
    base = dict(led=0, lightbulb=0, slider="right", drawer="closed", block_location=[0, 0, 0])
    base.update(kw)
    return InitialCondition.from_numeric(base)


def _stack(conds):
    return jax.tree.map(lambda *x: jnp.stack(x), *conds)


def test_unknown_scene_lists_valid():
    with pytest.raises(ValueError, match=r"valid scenes are \['A', 'B', 'C', 'D'\]"):
        PlayTableEnv("E")


def test_scenes_differ_as_calvin():
    sizes = {n: scene.get_scene(n).block_sizes for n in "ABCD"}
    assert sizes["A"] == ("middle", "big", "small") and sizes["D"] == ("middle", "small", "big")
    xs = {n: (scene.get_scene(n).slider_x, scene.get_scene(n).drawer_x) for n in "ABCD"}
    assert len(set(xs.values())) == 4


def test_reset_follows_condition(env, batched):
    reset, _ = batched
    conds = [
        _cond(),
        _cond(led=1, lightbulb=1, slider="left", drawer="open", block_location=[LOC_TABLE, LOC_SLIDER_LEFT, LOC_TABLE]),
        _cond(block_location=[LOC_SLIDER_RIGHT, LOC_TABLE, LOC_SLIDER_LEFT]),
        _cond(drawer="open", block_location=[LOC_TABLE, LOC_TABLE, LOC_DRAWER]),
    ]
    # two batches of 2: every test here resets B = 2 envs, one compiled program
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    halves = [reset(keys[i : i + 2], _stack(conds[i : i + 2])) for i in (0, 2)]
    st = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), *halves)
    so = np.asarray(st.obs["scene_obs"])
    ro = np.asarray(st.obs["robot_obs"])
    assert so.shape == (4, layout.SCENE_OBS_DIM) and ro.shape == (4, layout.ROBOT_OBS_DIM)
    assert so[0, layout.SLIDER] < 0.05 and so[1, layout.SLIDER] > 0.2
    assert so[0, layout.DRAWER] < 0.05 and so[1, layout.DRAWER] > 0.15
    np.testing.assert_array_equal(so[:2, layout.LED], [0, 1])
    np.testing.assert_array_equal(so[:2, layout.LIGHTBULB], [0, 1])
    z = lambda row, i: so[row, layout.block_slice(i)][2]
    half = scene.block_half_sizes(env.variant)[:, 2]
    assert abs(z(1, 1) - (scene.SHELF_TOP_Z + half[1])) < 0.005  # blue in the shelf
    comp = scene.compartment_centers(env.variant)
    assert abs(so[2, layout.block_slice(0)][0] - comp[1, 0]) < 0.03  # red in the right compartment
    assert abs(so[2, layout.block_slice(2)][0] - comp[0, 0]) < 0.03  # pink in the left one
    assert abs(z(3, 2) - (scene.DRAWER_FLOOR_Z + half[2])) < 0.005  # pink in the drawer
    contacts = np.asarray(st.info["block_contacts"])
    assert contacts[0, :, layout.CONTACT_TABLE].all()  # all three on the table
    assert contacts[1, 1, layout.CONTACT_SLIDER] and contacts[3, 2, layout.CONTACT_DRAWER]
    # table blocks keep their clearance
    for row in range(4):
        loc = np.asarray(conds[row].block_location)
        xy = np.stack([so[row, layout.block_slice(i)][:2] for i in range(3)])
        for i in range(3):
            for j in range(i + 1, 3):
                if loc[i] == loc[j] == LOC_TABLE:
                    assert np.linalg.norm(xy[i] - xy[j]) > 0.06
    # gripper starts open, pointing down
    np.testing.assert_allclose(ro[:, layout.GRIPPER_WIDTH], 2 * scene.FINGER_RANGE, atol=2e-3)
    assert np.all(np.abs(np.abs(ro[:, 3]) - np.pi) < 0.05)


def test_bad_initial_condition():
    with pytest.raises(ValueError, match="misses keys"):
        InitialCondition.from_numeric({"led": 0})
    with pytest.raises(ValueError, match="block_location"):
        _cond(block_location=[0, 7, 0])


def test_action_moves_tcp_and_gripper(env, batched):
    reset, step = batched
    st = reset(jax.random.split(jax.random.PRNGKey(1), 2), _stack([_cond(), _cond()]))
    p0 = np.asarray(st.obs["robot_obs"][:, :3])
    a = jnp.array([[1.0, 0, 0, 0, 0, 0, 1], [0, 0, 1.0, 0, 0, 0, -1]])
    for _ in range(10):
        st = step(st, a)
    p1 = np.asarray(st.obs["robot_obs"][:, :3])
    d = p1 - p0
    assert d[0, 0] > 0.12 and abs(d[0, 1]) < 0.02 and abs(d[0, 2]) < 0.02  # +x, 10 x 0.02 m commanded
    assert d[1, 2] > 0.12 and abs(d[1, 0]) < 0.02
    width = np.asarray(st.obs["robot_obs"][:, layout.GRIPPER_WIDTH])
    assert width[0] > 0.07 and width[1] < 0.01
    np.testing.assert_array_equal(np.asarray(st.obs["robot_obs"][:, layout.GRIPPER_ACTION]), [1, -1])


def test_wrong_action_shape_is_an_error(env):
    st = jax.eval_shape(env.reset, jax.random.PRNGKey(0))  # shapes suffice; an eager MJX reset is slow
    with pytest.raises(ValueError, match=r"action must have shape \(7,\)"):
        jax.eval_shape(env.step, st, jnp.zeros(6))


def test_nonfinite_and_out_of_range_actions(env, batched):
    reset, step = batched
    st0 = reset(jax.random.split(jax.random.PRNGKey(2), 2), _stack([_cond(), _cond()]))
    a = jnp.array([[jnp.nan, 0, 0, 0, 0, jnp.inf, 1], [5.0, 0, 0, 0, 0, 0, 1]])
    st = step(st0, a)
    assert np.isfinite(np.asarray(st.data.qpos)).all()
    np.testing.assert_array_equal(np.asarray(st.metrics["nonfinite_actions"]), [1, 0])
    np.testing.assert_array_equal(np.asarray(st.metrics["clipped_actions"]), [0, 1])
    t0, t1 = np.asarray(st0.info["target_pos"]), np.asarray(st.info["target_pos"])
    # the NaN step is "no motion": the target pose did not move
    np.testing.assert_allclose(t1[0], t0[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(st.info["target_euler"][0]), np.asarray(st0.info["target_euler"][0]))
    # the out-of-range step moved the target by exactly one full step (0.02 m), not 5 x 0.02
    np.testing.assert_allclose(t1[1] - t0[1], [0.02, 0, 0], atol=1e-6)


def test_a_blown_up_step_keeps_the_positions_and_calms_the_velocities(env, batched):
    """A step whose physics blows up (here: a block given a non-physical spin) is counted as
    diverged, keeps the previous positions with zero velocities, and the episode goes on: the next
    step is a normal one (before, the kept state carried the blow-up into every later step)."""
    from clover_jax.envs.env import MAX_QVEL

    reset, step = batched
    st0 = reset(jax.random.split(jax.random.PRNGKey(2), 2), _stack([_cond(), _cond()]))
    qvel = np.asarray(st0.data.qvel).copy()
    qvel[0, -1] = 50 * MAX_QVEL  # episode 0: the last dof (a block's free joint) spins
    st0 = st0.replace(data=st0.data.replace(qvel=jnp.asarray(qvel)))
    hold = jnp.asarray([[0, 0, 0, 0, 0, 0, 1.0]] * 2)
    st1 = step(st0, hold)
    np.testing.assert_array_equal(np.asarray(st1.metrics["diverged_steps"]), [1, 0])
    np.testing.assert_array_equal(np.asarray(st1.data.qpos[0]), np.asarray(st0.data.qpos[0]))
    assert not np.asarray(st1.data.qvel[0]).any()
    assert np.abs(np.asarray(st1.data.qvel[1])).max() <= MAX_QVEL
    st2 = step(st1, hold)
    np.testing.assert_array_equal(np.asarray(st2.metrics["diverged_steps"]), [1, 0])
    assert np.isfinite(np.asarray(st2.data.qpos)).all()


def test_same_seed_same_trajectory(env, batched, scan_random):
    reset, _ = batched
    conds = _stack([_cond()] * 2)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    a = scan_random(reset(keys, conds), jax.random.PRNGKey(4), 1.0, 20)
    b = scan_random(reset(keys, conds), jax.random.PRNGKey(4), 1.0, 20)
    np.testing.assert_array_equal(np.asarray(a[0].data.qpos), np.asarray(b[0].data.qpos))
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    c = scan_random(reset(keys, conds), jax.random.PRNGKey(5), 1.0, 20)
    assert not np.allclose(np.asarray(a[0].data.qpos), np.asarray(c[0].data.qpos))


def _random_stress(env, batched, scan_random, n_steps, batch):
    reset, _ = batched
    conds = _stack([
        _cond(drawer="open", slider="left", block_location=[LOC_TABLE, LOC_SLIDER_RIGHT, LOC_TABLE]),
        _cond(block_location=[LOC_SLIDER_LEFT, LOC_TABLE, LOC_TABLE]),
    ] * (batch // 2))
    st = reset(jax.random.split(jax.random.PRNGKey(6), batch), conds)
    chunk = 20  # the scan length test_same_seed_same_trajectory compiles
    for k in range(n_steps // chunk):
        st, tcp = scan_random(st, jax.random.PRNGKey(100 + k), 1.0, chunk)
        assert np.isfinite(np.asarray(st.data.qpos)).all() and np.isfinite(np.asarray(st.data.qvel)).all()
        assert np.isfinite(np.asarray(st.obs["scene_obs"])).all()
    return st


def test_random_actions_stay_finite(env, batched, scan_random):
    st = _random_stress(env, batched, scan_random, 200, 2)
    # blocks stay on or near the desk (none tunnels through or flies off)
    for i in range(3):
        z = np.asarray(st.obs["scene_obs"][:, layout.block_slice(i)][:, 2])
        assert np.all(z > -0.2) and np.all(z < 0.6)


@pytest.mark.slow
def test_random_actions_stay_finite_10k(env, batched, scan_random):
    st = _random_stress(env, batched, scan_random, 10_000, 4)
    # the divergence guard is a last resort, not the normal path
    assert np.asarray(st.metrics["diverged_steps"]).max() <= 10, np.asarray(st.metrics["diverged_steps"])


def test_appearance_signature_tracks_what_the_camera_sees(monkeypatch):
    base = scene.appearance_signature()
    assert len(base) == 16
    try:
        monkeypatch.setattr(scene, "FINGER_RGBA", (0.2, 0.9, 0.2, 1.0))
        scene.appearance_signature.cache_clear()
        assert scene.appearance_signature() != base
        monkeypatch.undo()
        monkeypatch.setattr(scene, "FINGER_RANGE", 0.03)  # physics only: the joint's range
        scene.appearance_signature.cache_clear()
        assert scene.appearance_signature() == base
    finally:
        monkeypatch.undo()
        scene.appearance_signature.cache_clear()
    assert scene.appearance_signature() == base


def test_check_appearance_refuses_other_scenes_and_warns_when_unknown():
    sig = scene.appearance_signature()
    scene.check_appearance({"scene_signature": sig}, "m")
    scene.check_appearance({"dataset": {"scene_signature": sig}}, "m")  # loaders nest the dataset's figures
    with pytest.raises(ValueError, match="IDM ckpt was trained on frames of a scene that looks different.*0000"):
        scene.check_appearance({"dataset": {"scene_signature": "0000"}}, "IDM ckpt")
    with pytest.warns(UserWarning, match="no scene appearance signature"):
        scene.check_appearance({}, "old ckpt")


def test_unknown_action_frame_is_refused():
    from clover_jax.envs.env import EnvConfig

    with pytest.raises(ValueError, match="action_frame must be one of"):
        PlayTableEnv("A", EnvConfig(action_frame="world"))


@pytest.mark.slow
def test_tool_frame_actions_stop_where_the_tool_is(env, batched):
    """After 8 steps of full +x actions then zero actions, the default (target) frame runs on to its
    leading target; the tool frame stops near where the tool was when the commands stopped. Both
    move +x while commanded."""
    from clover_jax.envs.env import EnvConfig

    tool_env = PlayTableEnv("A", EnvConfig(action_frame="tool"))
    reset, step = batched
    tool_step = jax.jit(jax.vmap(tool_env.step))
    st0 = reset(jax.random.split(jax.random.PRNGKey(1), 1), _stack([_cond()]))
    push = jnp.array([[1.0, 0, 0, 0, 0, 0, 1]])
    rest = jnp.array([[0.0, 0, 0, 0, 0, 0, 1]])
    coast = {}
    for name, stepper in (("target", step), ("tool", tool_step)):
        st = st0
        for _ in range(8):
            st = stepper(st, push)
        x_stop = float(st.obs["robot_obs"][0, 0])
        assert x_stop - float(st0.obs["robot_obs"][0, 0]) > 0.03
        for _ in range(20):
            st = stepper(st, rest)
        coast[name] = float(st.obs["robot_obs"][0, 0]) - x_stop
        assert np.all(np.isfinite(np.asarray(st.obs["robot_obs"])))
    assert coast["tool"] < 0.01, coast
    assert coast["target"] > coast["tool"] + 0.01, coast


def test_action_space_is_recorded_and_rebuilt():
    from clover_jax.envs.env import LEGACY_ACTION_SPACE, EnvConfig, action_space, env_config_for, recorded_action_space

    tool = EnvConfig(action_frame="tool", pos_scale=0.07, rot_scale=0.2)
    rec = action_space(tool)
    assert rec == {"frame": "tool", "pos_scale": 0.07, "rot_scale": 0.2}
    # dataset metadata, or a checkpoint's dataset statistics (nested under "dataset")
    for stats in ({"action_space": rec}, {"dataset": {"action_space": rec}}):
        assert recorded_action_space(stats) == rec
        cfg = env_config_for(stats, image_size=16)
        assert (cfg.action_frame, cfg.pos_scale, cfg.rot_scale, cfg.image_size) == ("tool", 0.07, 0.2, 16)
    # data written before the record: the target frame at the module's scales
    assert recorded_action_space({"dataset": {"action_space": None}}) == LEGACY_ACTION_SPACE == action_space(EnvConfig())


def test_the_look_is_recorded_in_the_signature_and_rebuilt():
    from clover_jax.envs.env import EnvConfig, env_config_for

    base = scene.appearance_signature()
    two, marker = scene.Appearance(supersample=2), scene.Appearance(hand_marker=True)
    sig2, sigm = scene.appearance_signature(two), scene.appearance_signature(marker)
    assert base == scene.appearance_signature(scene.Appearance(1, False)) and len({base, sig2, sigm}) == 3
    for stats, look in (({"scene_signature": base}, scene.Appearance()), ({"dataset": {"scene_signature": sig2}}, two),
                        ({"scene_signature": sigm}, marker), ({}, scene.Appearance())):
        assert scene.recorded_look(stats) == look
        assert env_config_for(stats, image_size=16).appearance() == look
    assert env_config_for({"scene_signature": sig2}, supersample=1).supersample == 1  # an explicit choice wins
    assert EnvConfig().appearance() == scene.Appearance()
    scene.check_appearance({"scene_signature": sig2}, "m")  # this scene, any look
    scene.check_appearance({"scene_signature": sigm}, "m", marker)
    with pytest.raises(ValueError, match="IDM ckpt was trained on frames rendered with supersample 2, hand marker off, "
                                         "but the env renders with supersample 1, hand marker on"):
        scene.check_appearance({"scene_signature": sig2}, "IDM ckpt", scene.Appearance(1, True))
    with pytest.raises(ValueError, match="looks different"):
        scene.recorded_look({"scene_signature": "0000"})
    for bad in (dict(supersample=5), dict(supersample=True), dict(hand_marker=1)):
        with pytest.raises(ValueError, match="supersample must be one of|hand_marker must be a bool"):
            scene.Appearance(**bad)


def test_the_hand_marker_is_visual_only():
    """The marker adds one geom without contact bits and changes no mass, inertia or dof, so the
    physics of an env with it is the physics without it."""
    import mujoco

    plain = mujoco.MjModel.from_xml_string(scene.build_scene_xml("A"))
    marked = mujoco.MjModel.from_xml_string(scene.build_scene_xml("A", hand_marker=True))
    g = marked.geom("hand_marker")
    assert (int(g.contype[0]), int(g.conaffinity[0])) == (0, 0) and marked.ngeom == plain.ngeom + 1
    np.testing.assert_allclose(marked.body_mass, plain.body_mass)
    np.testing.assert_allclose(marked.body_inertia, plain.body_inertia)
    assert (marked.nq, marked.nv, marked.nu, marked.nbody) == (plain.nq, plain.nv, plain.nu, plain.nbody)
    d0, d1 = mujoco.MjData(plain), mujoco.MjData(marked)
    for d, m in ((d0, plain), (d1, marked)):
        d.ctrl[:] = 0.3 * m.actuator_ctrlrange[:, 1]
        for _ in range(50):
            mujoco.mj_step(m, d)
    np.testing.assert_allclose(d1.qpos, d0.qpos, atol=1e-9)


def test_frames_of_another_look_are_refused_for_scoring():
    sig, sig2 = scene.appearance_signature(), scene.appearance_signature(scene.Appearance(supersample=2))
    scene.check_frames_match(sig, {"dataset": {"scene_signature": sig}}, "m", "d")
    scene.check_frames_match(None, {"dataset": {"scene_signature": sig}}, "m", "d")  # unknown: no check
    scene.check_frames_match(sig2, {}, "m", "d")
    with pytest.raises(ValueError, match=f"--ckpt x was trained on frames with appearance signature {sig}, but the "
                                         f"data at 'data/other' was rendered with {sig2}"):
        scene.check_frames_match(sig2, {"scene_signature": sig}, "--ckpt x", "data/other")


def test_a_planner_of_another_look_is_refused_beside_the_env():
    from types import SimpleNamespace

    from clover_jax.control.diffusion_planner import check_planner_matches_policy

    two = scene.Appearance(supersample=2)
    planner = SimpleNamespace(image_size=16, dataset_stats={"dataset": {"scene_signature": scene.appearance_signature(two)}})
    check_planner_matches_policy(planner, 16, two)
    check_planner_matches_policy(planner, 16)  # no env look given: only the image size is checked
    with pytest.raises(ValueError, match="the planner was trained on frames rendered with supersample 2"):
        check_planner_matches_policy(planner, 16, scene.Appearance())
    with pytest.raises(ValueError, match="the planner generates 16 px frames but the policy takes 32 px"):
        check_planner_matches_policy(planner, 32, two)


@pytest.mark.slow
def test_render_qpos_redraws_a_state_with_other_joint_positions():
    """env.render_qpos(state, state's own qpos) is the state's own picture; with the arm joints
    moved the depth changes; the lights follow `lights`; the groups cover every joint once."""
    from clover_jax.envs.env import EnvConfig

    env16 = PlayTableEnv("A", EnvConfig(image_size=16))
    reset = jax.jit(jax.vmap(env16.reset))
    st = reset(jax.random.split(jax.random.PRNGKey(3), 2), None)
    one = jax.tree.map(lambda x: x[0], st)
    render = jax.jit(env16.render_qpos)
    rgb, depth = render(one, one.data.qpos)
    np.testing.assert_allclose(np.asarray(rgb, np.float32), np.asarray(one.obs["rgb"], np.float32), atol=1)
    np.testing.assert_allclose(np.asarray(depth), np.asarray(one.obs["depth"]), rtol=1e-4)
    groups = env16.qpos_groups()
    assert set(groups) == {"arm", "fingers", "mechanisms", "red_block", "blue_block", "pink_block"}
    assert sum(len(v) for v in groups.values()) == env16.mj_model.nq  # every joint in exactly one group
    assert len(np.unique(np.concatenate(list(groups.values())))) == env16.mj_model.nq
    other_arm = one.data.qpos.at[groups["arm"]].set(one.data.qpos[groups["arm"]] + 0.4)
    _, d_arm = render(one, other_arm)
    assert np.abs(np.asarray(d_arm) - np.asarray(one.obs["depth"])).max() > 0.01
    lit = np.asarray(render(one, one.data.qpos, jnp.array([1.0, 1.0]))[0], np.float32)
    dark = np.asarray(render(one, one.data.qpos, jnp.array([0.0, 0.0]))[0], np.float32)
    assert np.abs(lit - dark).max() > 0  # the LED or bulb shows at 16 px
    with pytest.raises(ValueError, match="qpos must have shape"):
        env16.render_qpos(one, one.data.qpos[:5])
    with pytest.raises(ValueError, match="needs a camera"):
        PlayTableEnv("A").render_qpos(one, one.data.qpos)
