"""Ray-cast RGB-D camera: analytic depth, colours at projected locations, LED override, batching."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from clover_jax.render import RGBDCamera, camera_names
from clover_jax.render.testscene import TEST_SCENE_XML

# A minimal scene with exactly known geometry: camera 1 m above a plane looking straight down,
# a box whose top face is 0.6 m from the camera, and a red block off to one side.
_ANALYTIC_XML = """
<mujoco>
  <asset><material name="m" rgba="0.5 0.5 0.5 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" material="m"/>
    <geom name="box" type="box" pos="-0.15 0 0.2" size="0.05 0.05 0.2" rgba="0.8 0.8 0.8 1"/>
    <geom name="red" type="box" pos="0.15 0.1 0.05" size="0.04 0.04 0.05" rgba="1 0 0 1"/>
    <geom name="led" type="sphere" pos="0.1 -0.15 0.02" size="0.03" rgba="0 0.2 0 1"/>
    <camera name="down" pos="0 0 1" xyaxes="1 0 0 0 1 0" fovy="60"/>
  </worldbody>
</mujoco>
"""

H = W = 24


def _setup(xml):
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d, mjx.put_model(m), mjx.put_data(m, d)


@pytest.fixture(scope="module")
def analytic():
    m, d, mm, dd = _setup(_ANALYTIC_XML)
    cam = RGBDCamera.create(m, "down", H, W)
    render = jax.jit(cam.render)
    rgb, depth = render(mm, dd)
    return dict(m=m, d=d, mm=mm, dd=dd, cam=cam, render=render, rgb=np.asarray(rgb),
                depth=np.asarray(depth))


def _pixel(cam, d, point):
    """(row, col) integer pixel containing the projection of a world point."""
    cid = cam.camera.cam_id
    rc = cam.camera.project(np.asarray(point)[None], d.cam_xpos[cid], d.cam_xmat[cid].reshape(3, 3))
    return tuple(int(v) for v in np.floor(rc[0]))


def test_shapes_dtypes_finite(analytic):
    rgb, depth = analytic["rgb"], analytic["depth"]
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert depth.shape == (H, W) and depth.dtype == np.float32
    assert np.isfinite(depth).all()


def test_plane_and_box_depth_analytic(analytic):
    cam, d, depth = analytic["cam"], analytic["d"], analytic["depth"]
    # the plane is 1 m below the camera: axis depth is exactly 1 wherever the floor is seen
    r, c = _pixel(cam, d, [0.0, 0.25, 0.0])
    assert depth[r, c] == pytest.approx(1.0, abs=1e-4)
    # the box top (z = 0.4) is 0.6 m from the camera
    r, c = _pixel(cam, d, [-0.15, 0.0, 0.4])
    assert depth[r, c] == pytest.approx(0.6, abs=1e-4)
    # every pixel sees the (infinite) floor or something above it
    assert depth.max() == pytest.approx(1.0, abs=1e-4) and depth.min() >= 0.6 - 1e-4


def test_no_hit_is_far():
    m, d, mm, dd = _setup(_ANALYTIC_XML.replace('<geom name="floor" type="plane" size="0 0 0.1" '
                                                'material="m"/>', ""))
    cam = RGBDCamera.create(m, "down", 16, 16, far=7.5, background=(0.0, 0.0, 0.0))
    rgb, depth = jax.jit(cam.render)(mm, dd)
    r, c = _pixel(cam, d, [0.0, 0.25, 0.0])  # floor gone: nothing there
    assert float(depth[r, c]) == 7.5 and np.all(np.asarray(rgb[r, c]) == 0)


def test_red_block_red_at_projection(analytic):
    cam, d, rgb = analytic["cam"], analytic["d"], analytic["rgb"]
    r, c = _pixel(cam, d, [0.15, 0.1, 0.1])  # top centre of the red block
    px = rgb[r, c].astype(int)
    assert px[0] > 100 and px[1] < 20 and px[2] < 20, px
    assert analytic["depth"][r, c] == pytest.approx(0.9, abs=1e-4)


def test_led_override_changes_only_its_pixels(analytic):
    cam, m, mm, dd = analytic["cam"], analytic["m"], analytic["mm"], analytic["dd"]
    led = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "led")
    rgba_on = cam.default_rgba.at[led].set(jnp.array([0.1, 1.0, 0.1, 1.0]))
    rgb_on, depth_on = analytic["render"](mm, dd, rgba_on)
    rgb_on = np.asarray(rgb_on)
    changed = np.any(rgb_on != analytic["rgb"], axis=-1)
    r, c = _pixel(cam, analytic["d"], [0.1, -0.15, 0.05])
    assert changed[r, c] and rgb_on[r, c, 1] > analytic["rgb"][r, c, 1] + 50
    assert 0 < changed.sum() < 0.1 * H * W
    np.testing.assert_array_equal(np.asarray(depth_on), analytic["depth"])


def test_deterministic(analytic):
    rgb, depth = analytic["render"](analytic["mm"], analytic["dd"])
    np.testing.assert_array_equal(np.asarray(rgb), analytic["rgb"])
    np.testing.assert_array_equal(np.asarray(depth), analytic["depth"])


def test_vmap_equals_unbatched_and_scan():
    m, d, mm, dd = _setup(TEST_SCENE_XML)
    cam = RGBDCamera.create(m, "static", 16, 20)
    qs = []
    for dx in (0.0, 0.1, -0.1):
        d.qpos[:3] = [dx, 0.05 * dx, 0.425]
        mujoco.mj_forward(m, d)
        qs.append(mjx.put_data(m, d))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *qs)
    rgb_b, dep_b = jax.jit(jax.vmap(cam.render, (None, 0)))(mm, batch)
    assert rgb_b.shape == (3, 16, 20, 3) and dep_b.shape == (3, 16, 20)
    single = jax.jit(cam.render)
    for i, di in enumerate(qs):
        rgb, dep = single(mm, di)
        np.testing.assert_array_equal(np.asarray(rgb_b[i]), np.asarray(rgb))
        np.testing.assert_allclose(np.asarray(dep_b[i]), np.asarray(dep), atol=1e-6)
    assert not np.array_equal(np.asarray(rgb_b[0]), np.asarray(rgb_b[1]))  # the block moved

    def body(carry, x):
        return carry, cam.render(mm, x)[1]

    _, deps = jax.jit(lambda b: jax.lax.scan(body, 0, b))(batch)
    np.testing.assert_allclose(np.asarray(deps), np.asarray(dep_b), atol=1e-6)


def test_matches_mjx_ray_on_supported_types():
    # same intersections as mujoco.mjx.ray (a per-pixel vmap) on a scene without cylinders
    xml = TEST_SCENE_XML.replace('type="cylinder"', 'type="capsule"')
    m, d, mm, dd = _setup(xml)
    cam = RGBDCamera.create(m, "static", 16, 16)
    rgb, dep = jax.jit(cam.render)(mm, dd)
    rgb2, dep2 = jax.jit(cam.render_mjx_ray)(mm, dd)
    np.testing.assert_allclose(np.asarray(dep), np.asarray(dep2), atol=1e-4)
    assert np.mean(np.any(np.abs(np.asarray(rgb, int) - np.asarray(rgb2, int)) > 2, -1)) < 0.02


def test_filters_and_culling():
    m = mujoco.MjModel.from_xml_string(TEST_SCENE_XML)
    cam = RGBDCamera.create(m, "static", 8, 8)
    ids = set(np.asarray(cam.geom_ids).tolist())
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    assert gid("hidden") not in ids  # group 3 is not a default visual group
    assert gid("far_away") not in ids and gid("far_away") in cam.culled_geoms  # behind the view
    assert gid("red_block") in ids and gid("floor") in ids
    explicit = RGBDCamera.create(m, "static", 8, 8, geom_ids=[gid("desk"), gid("red_block")],
                                 cull_static=False)
    assert sorted(np.asarray(explicit.geom_ids).tolist()) == sorted([gid("desk"), gid("red_block")])


@pytest.mark.parametrize("h,w", [(0, 16), (16, -1), (16, 2.5)])
def test_bad_resolution(h, w):
    m = mujoco.MjModel.from_xml_string(TEST_SCENE_XML)
    with pytest.raises(ValueError, match="positive"):
        RGBDCamera.create(m, "static", h, w)


def test_unknown_camera_lists_available():
    m = mujoco.MjModel.from_xml_string(TEST_SCENE_XML)
    assert camera_names(m) == ["static", "top"]
    with pytest.raises(ValueError, match=r"unknown camera 'nope'.*static.*top"):
        RGBDCamera.create(m, "nope", 16, 16)


def test_tiled_cast_matches_dense_without_overflow():
    m, d, mm, _ = _setup(TEST_SCENE_XML)
    datas = []
    for dx in (0.0, 0.12):
        d.qpos[:3] = [dx, 0.0, 0.425]
        mujoco.mj_forward(m, d)
        datas.append(mjx.put_data(m, d))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *datas)
    dense = RGBDCamera.create(m, "static", 16, 16, static_cache=False)
    tiled = RGBDCamera.create(m, "static", 16, 16, static_cache=False, tile=4, max_per_tile=4)
    # static cache + tiles (only the moving block is cast per tile)
    cached = RGBDCamera.create(m, "static", 16, 16, tile=4, max_per_tile=4)
    ref = jax.vmap(dense.render, (None, 0))(mm, batch)
    for cam in (tiled, cached):
        assert int(jax.vmap(cam.tile_overflow)(batch).max()) == 0
        out = jax.vmap(cam.render, (None, 0))(mm, batch)
        np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(ref[0]))
        np.testing.assert_allclose(np.asarray(out[1]), np.asarray(ref[1]), atol=1e-5)


def test_render_batch_per_env_colours_and_model_sizes(analytic):
    from clover_jax.render import render_batch

    cam, m, mm, dd = analytic["cam"], analytic["m"], analytic["mm"], analytic["dd"]
    led = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "led")
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), dd)
    rgba = jnp.stack([cam.default_rgba, cam.default_rgba.at[led].set(jnp.array([0.1, 1.0, 0.1, 1.0]))])
    rgb, depth = render_batch(cam, mm, batch, rgba)
    np.testing.assert_array_equal(np.asarray(rgb[0]), analytic["rgb"])
    assert np.any(np.asarray(rgb[1]) != analytic["rgb"])
    # sizes read from the mjx model (e.g. randomised) give the same picture for the same sizes
    rgb2, depth2 = jax.jit(lambda a, b: cam.render(a, b, use_model_sizes=True))(mm, dd)
    np.testing.assert_array_equal(np.asarray(rgb2), analytic["rgb"])
    np.testing.assert_allclose(np.asarray(depth2), analytic["depth"], atol=1e-5)


def test_supersampled_render_is_the_box_filtered_render_at_s_times_the_resolution(analytic):
    m, mm, dd = analytic["m"], analytic["mm"], analytic["dd"]
    s = 2
    cam2 = RGBDCamera.create(m, "down", H, W, supersample=s)
    assert (cam2.height, cam2.width, cam2.camera.height) == (H, W, s * H)
    rgb, depth = (np.asarray(x) for x in jax.jit(cam2.render)(mm, dd))
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8 and depth.shape == (H, W)
    fine = RGBDCamera.create(m, "down", s * H, s * W)
    frgb, fdepth = (np.asarray(x) for x in jax.jit(fine.render)(mm, dd))
    pool = lambda x: x.reshape(H, s, W, s, *x.shape[2:]).mean(axis=(1, 3))
    np.testing.assert_allclose(depth, pool(fdepth.astype(np.float64)), rtol=1e-5, atol=1e-5)
    # the fine render rounds each ray to uint8 before pooling, the supersampled one after: <= 1 apart
    assert np.abs(rgb.astype(np.float64) - pool(frgb.astype(np.float64))).max() <= 1.0
    # edges get in-between values: pixels where the box meets the floor mix both depths
    plain = analytic["depth"]
    assert not np.allclose(depth, plain) and np.isin(plain, depth).mean() < 1.0
    # away from edges the two renders agree
    same = (pool(fdepth) == fdepth[::s, ::s])
    np.testing.assert_allclose(depth[same], plain[same], atol=1e-5)


@pytest.mark.parametrize("s", [0, -1, 1.5, True])
def test_bad_supersample(s):
    m = mujoco.MjModel.from_xml_string(_ANALYTIC_XML)
    with pytest.raises(ValueError, match="supersample must be an integer >= 1"):
        RGBDCamera.create(m, "down", H, W, supersample=s)
