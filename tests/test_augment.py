"""Pair augmentation: the same shift and colour change for the current and the goal frame."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.data.augment import augment_clip_batch, augment_policy_batch


def _batch(b=4, s=8):
    r = np.random.default_rng(0)
    rgb = r.uniform(-1, 1, (b, s, s, 3)).astype(np.float32)
    depth = r.normal(size=(b, s, s, 1)).astype(np.float32)
    return {"rgb_cur": jnp.asarray(rgb), "depth_cur": jnp.asarray(depth), "rgb_goal": jnp.asarray(rgb[::-1]),
            "depth_goal": jnp.asarray(depth[::-1]), "action": jnp.ones((b, 7))}


def test_pairs_share_one_shift_and_one_colour_change():
    b = _batch()
    # a goal equal to the current frame stays equal to it: both got the same transform
    same = dict(b, rgb_goal=b["rgb_cur"], depth_goal=b["depth_cur"])
    out = jax.jit(lambda x, k: augment_policy_batch(x, k, shift=2, color_jitter=0.2))(same, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(out["rgb_cur"]), np.asarray(out["rgb_goal"]))
    np.testing.assert_array_equal(np.asarray(out["depth_cur"]), np.asarray(out["depth_goal"]))
    assert np.all(np.abs(np.asarray(out["rgb_cur"])) <= 1.0)
    np.testing.assert_array_equal(np.asarray(out["action"]), 1.0)
    assert not np.allclose(np.asarray(out["rgb_cur"]), np.asarray(b["rgb_cur"]))


def test_a_motion_idms_earlier_frame_gets_the_same_transform():
    b = _batch()
    same = dict(b, rgb_goal=b["rgb_cur"], depth_goal=b["depth_cur"], rgb_prev=b["rgb_cur"], depth_prev=b["depth_cur"])
    out = jax.jit(lambda x, k: augment_policy_batch(x, k, shift=2, color_jitter=0.2))(same, jax.random.PRNGKey(1))
    for key in ("rgb", "depth"):
        np.testing.assert_array_equal(np.asarray(out[f"{key}_prev"]), np.asarray(out[f"{key}_cur"]))
    assert not np.allclose(np.asarray(out["rgb_prev"]), np.asarray(b["rgb_cur"]))


def test_shift_moves_a_pixel_in_both_frames():
    z = jnp.zeros((1, 9, 9, 1))
    dot = z.at[0, 4, 4, 0].set(1.0)
    b = {"rgb_cur": jnp.zeros((1, 9, 9, 3)), "depth_cur": dot, "rgb_goal": jnp.zeros((1, 9, 9, 3)), "depth_goal": dot}
    out = augment_policy_batch(b, jax.random.PRNGKey(3), shift=2)
    p_cur = np.argwhere(np.asarray(out["depth_cur"])[0, ..., 0] == 1.0)
    p_goal = np.argwhere(np.asarray(out["depth_goal"])[0, ..., 0] == 1.0)
    assert len(p_cur) == 1 and (p_cur == p_goal).all() and np.abs(p_cur[0] - 4).max() <= 2


def test_off_is_identity_and_bad_values_raise():
    b = _batch()
    out = augment_policy_batch(b, jax.random.PRNGKey(0), shift=0, color_jitter=0.0)
    for k in b:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(b[k]))
    with pytest.raises(ValueError, match="shift"):
        augment_policy_batch(b, jax.random.PRNGKey(0), shift=-1)
    with pytest.raises(ValueError, match="rgb_cur"):
        augment_policy_batch({"rgb_goal": b["rgb_goal"]}, jax.random.PRNGKey(0))
    bc = {k: b[k] for k in ("rgb_cur", "depth_cur")}  # a BC batch
    assert augment_policy_batch(bc, jax.random.PRNGKey(0), shift=1)["rgb_cur"].shape == b["rgb_cur"].shape


def _clip(b=3, k=4, s=8):
    r = np.random.default_rng(1)
    cond = r.uniform(-1, 1, (b, s, s, 4)).astype(np.float32)
    return {"cond_rgbd": jnp.asarray(cond), "frames_rgbd": jnp.asarray(np.repeat(cond[:, None], k, axis=1)),
            "lang_tokens": jnp.ones((b, 2, 5))}


def test_clip_frames_share_one_transform_and_depth_keeps_its_values():
    c = _clip()
    out = jax.jit(lambda x, k: augment_clip_batch(x, k, shift=2, color_jitter=0.3))(c, jax.random.PRNGKey(2))
    cond, frames = np.asarray(out["cond_rgbd"]), np.asarray(out["frames_rgbd"])
    assert frames.shape == c["frames_rgbd"].shape and cond.shape == c["cond_rgbd"].shape
    for j in range(frames.shape[1]):  # future frames equal to the conditioning frame stay equal to it
        np.testing.assert_array_equal(frames[:, j], cond)
    assert not np.allclose(cond[..., :3], np.asarray(c["cond_rgbd"])[..., :3]) and np.abs(cond).max() <= 1.0
    np.testing.assert_array_equal(np.asarray(out["lang_tokens"]), 1.0)
    # colour jitter alone leaves depth (channel 3) exactly as it was
    col = augment_clip_batch(c, jax.random.PRNGKey(4), shift=0, color_jitter=0.3)
    np.testing.assert_array_equal(np.asarray(col["cond_rgbd"])[..., 3], np.asarray(c["cond_rgbd"])[..., 3])
    assert not np.allclose(np.asarray(col["cond_rgbd"])[..., :3], np.asarray(c["cond_rgbd"])[..., :3])


def test_clip_shift_moves_a_pixel_in_every_frame_and_bad_clips_raise():
    cond = jnp.zeros((1, 9, 9, 4)).at[0, 4, 4, 3].set(1.0)
    frames = jnp.zeros((1, 3, 9, 9, 4)).at[0, :, 4, 4, 3].set(1.0)
    out = augment_clip_batch({"cond_rgbd": cond, "frames_rgbd": frames}, jax.random.PRNGKey(5), shift=2)
    p = np.argwhere(np.asarray(out["cond_rgbd"])[0, ..., 3] == 1.0)
    assert len(p) == 1 and np.abs(p[0] - 4).max() <= 2
    for j in range(3):
        np.testing.assert_array_equal(np.argwhere(np.asarray(out["frames_rgbd"])[0, j, ..., 3] == 1.0), p)
    with pytest.raises(ValueError, match="frames_rgbd"):
        augment_clip_batch({"cond_rgbd": cond}, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"same B, H, W"):
        augment_clip_batch({"cond_rgbd": cond, "frames_rgbd": frames[:, :, :8]}, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="shift"):
        augment_clip_batch({"cond_rgbd": cond, "frames_rgbd": frames}, jax.random.PRNGKey(0), shift=-2)
