"""Pair augmentation: the same shift and colour change for the current and the goal frame."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.data.augment import augment_policy_batch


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
