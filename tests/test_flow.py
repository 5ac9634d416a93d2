"""Flow regulariser: bilinear backward warp, masked Charbonnier loss, correlation lookup, RAFT-style FlowHead."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from clover_jax.models.flow import (
    FlowHead,
    _bilinear_gather,
    _Conv,
    charbonnier,
    correlation_pyramid,
    count_params,
    flow_warp_loss,
    lookup_correlation,
    warp,
)


# Jitted once: eager mode would compile every primitive separately (slow on a busy 2-core machine).
_warp = jax.jit(warp)
_loss = jax.jit(flow_warp_loss)


def _const_flow(n, h, w, dx, dy):
    return jnp.broadcast_to(jnp.asarray([dx, dy], jnp.float32), (n, h, w, 2))


# ----------------------------------------------------------------------------------------------------------------------
# warp / loss
# ----------------------------------------------------------------------------------------------------------------------


def test_warp_integer_shift_is_a_roll_with_out_of_view_band_masked():
    n, h, w = 2, 10, 12
    img = np.random.default_rng(0).standard_normal((n, h, w, 3)).astype(np.float32)
    dx, dy = 2, -1
    warped, valid = _warp(jnp.asarray(img), _const_flow(n, h, w, dx, dy))
    warped, valid = np.asarray(warped), np.asarray(valid)
    # warped[i, j] = img[i + dy, j + dx] = np.roll(img, (-dy, -dx))[i, j] wherever i + dy, j + dx are in view.
    rolled = np.roll(img, (-dy, -dx), axis=(1, 2))
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    expected_valid = (ii + dy >= 0) & (ii + dy <= h - 1) & (jj + dx >= 0) & (jj + dx <= w - 1)
    assert valid.dtype == bool and valid.shape == (n, h, w)
    np.testing.assert_array_equal(valid, np.broadcast_to(expected_valid, (n, h, w)))
    assert expected_valid.sum() == (h - 1) * (w - 2)  # the band: the first row and the last two columns
    np.testing.assert_allclose(warped[:, expected_valid], rolled[:, expected_valid], atol=1e-6)
    np.testing.assert_array_equal(warped[:, ~expected_valid], 0.0)  # zero padding out of view


def test_warp_half_pixel_is_the_neighbour_average():
    img = np.random.default_rng(1).standard_normal((1, 5, 6, 2)).astype(np.float32)
    warped, valid = _warp(jnp.asarray(img), _const_flow(1, 5, 6, 0.5, 0.0))
    np.testing.assert_allclose(np.asarray(warped)[:, :, :-1], 0.5 * (img[:, :, :-1] + img[:, :, 1:]), atol=1e-6)
    assert np.asarray(valid)[:, :, :-1].all() and not np.asarray(valid)[:, :, -1].any()


def test_zero_flow_is_identity():
    img = jax.random.normal(jax.random.PRNGKey(0), (2, 7, 9, 4))
    warped, valid = _warp(img, jnp.zeros((2, 7, 9, 2)))
    np.testing.assert_allclose(np.asarray(warped), np.asarray(img), atol=1e-6)
    assert np.asarray(valid).all()


def test_warp_rejects_bad_shapes():
    img = jnp.zeros((2, 8, 8, 3))
    with pytest.raises(ValueError, match=r"\[N, H, W, 2\]"):
        warp(img, jnp.zeros((2, 8, 8, 3)))
    with pytest.raises(ValueError, match="disagree"):
        warp(img, jnp.zeros((2, 8, 6, 2)))
    with pytest.raises(ValueError, match="image must be"):
        warp(jnp.zeros((8, 8, 3)), jnp.zeros((2, 8, 8, 2)))
    with pytest.raises(ValueError, match="same shape"):
        flow_warp_loss(jnp.zeros((2, 8, 8, 2)), img, jnp.zeros((2, 8, 8, 1)))


def test_charbonnier_and_masked_loss():
    x = jnp.asarray([-2.0, -0.1, 0.0, 0.3, 5.0])
    np.testing.assert_allclose(charbonnier(x), np.sqrt(np.asarray(x) ** 2 + 1e-6), rtol=1e-6)
    np.testing.assert_allclose(charbonnier(x, eps=0.1, alpha=0.45), (np.asarray(x) ** 2 + 0.01) ** 0.45, rtol=1e-6)

    n, h, w = 2, 8, 10
    rng = np.random.default_rng(2)
    src = jnp.asarray(rng.standard_normal((n, h, w, 3)).astype(np.float32))
    flow = _const_flow(n, h, w, -1.0, 2.0)
    tgt, valid = _warp(src, flow)
    assert float(_loss(flow, src, tgt)) == pytest.approx(1e-3, rel=1e-3)  # charbonnier(0) = eps
    # Out-of-view pixels must not contribute, however wrong the target is there.
    corrupted = jnp.where(valid[..., None], tgt, 1e3)
    assert float(_loss(flow, src, corrupted)) == pytest.approx(1e-3, rel=1e-3)
    # ...while a wrong in-view target does.
    assert float(_loss(flow, src, tgt + 1.0)) == pytest.approx(np.sqrt(1 + 1e-6), rel=1e-4)
    # The mean is over valid pixels: an error on one in-view pixel counts 1 / (#valid * C) of it per channel.
    bump = jnp.zeros_like(tgt).at[0, 4, 4, :].set(3.0)
    expected = 1e-3 + (np.sqrt(9 + 1e-6) - 1e-3) / float(jnp.sum(valid))
    assert float(_loss(flow, src, tgt + bump)) == pytest.approx(expected, rel=1e-4)
    # No valid pixel: 0, finite gradient.
    far = _const_flow(n, h, w, 100.0, 0.0)
    loss, grad = jax.jit(jax.value_and_grad(flow_warp_loss))(far, src, tgt)
    assert float(loss) == 0.0 and np.isfinite(np.asarray(grad)).all()


# ----------------------------------------------------------------------------------------------------------------------
# correlation
# ----------------------------------------------------------------------------------------------------------------------


def test_lookup_matches_gather_sampling_of_each_level():
    n, h, w, d, r = 2, 8, 8, 5, 2
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(3), 3)
    ft, fs = jax.random.normal(k1, (n, h, w, d)), jax.random.normal(k2, (n, h, w, d))
    flow = 2.5 * jax.random.normal(k3, (n, h, w, 2))
    pyr = jax.jit(correlation_pyramid, static_argnums=2)(ft, fs, 3)
    assert [p.shape for p in pyr] == [(n * h * w, 8, 8), (n * h * w, 4, 4), (n * h * w, 2, 2)]
    got = np.asarray(jax.jit(lookup_correlation, static_argnums=2)(pyr, flow, r))
    assert got.shape == (n, h, w, 3 * (2 * r + 1) ** 2)

    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    y = (ii[None] + np.asarray(flow)[..., 1]).reshape(-1, 1)
    x = (jj[None] + np.asarray(flow)[..., 0]).reshape(-1, 1)
    dy, dx = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    for level, corr in enumerate(pyr):
        s = 2.0 ** level
        yl = (y + 0.5) / s - 0.5 + dy.reshape(1, -1)
        xl = (x + 0.5) / s - 0.5 + dx.reshape(1, -1)
        ref = np.asarray(jax.jit(_bilinear_gather)(corr[..., None], jnp.asarray(yl), jnp.asarray(xl)))[..., 0]
        win = (2 * r + 1) ** 2
        np.testing.assert_allclose(got.reshape(n * h * w, -1)[:, level * win:(level + 1) * win], ref, atol=1e-5)


def test_correlation_peaks_at_the_displacement_of_the_source():
    # source[u, v] = target[u - dy, v - dx], so target pixel p matches source pixel p + (dy, dx).
    n, h, w, d, r = 1, 10, 10, 16, 3
    ft = jax.random.normal(jax.random.PRNGKey(4), (n, h, w, d))
    dx, dy = 2, -1
    fs = jnp.roll(ft, (dy, dx), axis=(1, 2))
    win = np.asarray(jax.jit(lambda a, b: lookup_correlation(correlation_pyramid(a, b, 1), jnp.zeros((n, h, w, 2)), r))(ft, fs))
    peak = win[0, 3:-3, 3:-3].argmax(axis=-1)
    assert (peak == (dy + r) * (2 * r + 1) + (dx + r)).all()


# ----------------------------------------------------------------------------------------------------------------------
# FlowHead
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_head():
    """A small convex-upsampling head whose coarsest level is 1x1 at h = w = 8, and its (jitted) init params."""
    head = FlowHead(hidden=16, context=8, feature_dim=16, iters=2, corr_levels=4)
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    ft, fs = jax.random.normal(k1, (2, 8, 8, 24)), jax.random.normal(k2, (2, 8, 8, 24))
    params = jax.jit(head.init, static_argnums=3)(jax.random.PRNGKey(0), ft, fs, (32, 32))
    return head, params, ft, fs


def test_flow_head_shape_and_gradients_reach_both_feature_maps(small_head):
    head, params, ft, fs = small_head

    def loss_fn(ft, fs):
        flow = head.apply(params, ft, fs, (32, 32))
        img = jnp.sin(jnp.arange(32.0) / 2)[None, :, None, None] * jnp.cos(jnp.arange(32.0) / 3)[None, None, :, None]
        img = jnp.broadcast_to(img, (2, 32, 32, 1))
        return flow_warp_loss(flow, img, jnp.roll(img, 1, axis=2)), flow

    (loss, flow), (g_t, g_s) = jax.jit(jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True))(ft, fs)
    assert flow.shape == (2, 32, 32, 2) and flow.dtype == jnp.float32
    assert np.isfinite(float(loss)) and np.isfinite(np.asarray(flow)).all()
    assert float(jnp.abs(flow).max()) < 0.5  # the near-zero initial flow
    assert float(jnp.abs(g_t).sum()) > 0 and float(jnp.abs(g_s).sum()) > 0


def test_flow_head_bilinear_upsampling_to_a_non_multiple_size(small_head):
    head, params, ft, fs = small_head
    bilinear = head.clone(upsample="bilinear")
    # The bilinear head has the convex head's parameters minus the mask branch.
    sub = {"params": {k: v for k, v in params["params"].items() if not k.startswith("mask")}}
    out = jax.jit(bilinear.apply, static_argnums=3)(sub, ft, fs, (30, 20))
    assert out.shape == (2, 30, 20, 2) and np.isfinite(np.asarray(out)).all()


def test_flow_head_validates_inputs():
    head = FlowHead(hidden=8, context=4, feature_dim=8, iters=1)
    key = jax.random.PRNGKey(0)
    f = jnp.zeros((1, 8, 8, 4))
    with pytest.raises(ValueError, match="same shape"):
        head.init(key, f, jnp.zeros((1, 8, 4, 4)), (32, 32))
    with pytest.raises(ValueError, match=r"\[N, h, w, C\]"):
        head.init(key, f[0], f[0], (32, 32))
    with pytest.raises(ValueError, match="below 1x1"):
        head.clone(corr_levels=5).init(key, f, f, (32, 32))
    with pytest.raises(ValueError, match="integer multiple"):
        head.init(key, f, f, (30, 32))
    with pytest.raises(ValueError, match="out_size"):
        head.init(key, f, f, (32,))
    with pytest.raises(ValueError, match="upsample"):
        head.clone(upsample="nearest").init(key, f, f, (32, 32))


def test_param_count_of_the_default_head():
    f = jnp.zeros((1, 8, 8, 64))
    shapes = jax.eval_shape(lambda k: FlowHead().init(k, f, f, (32, 32)), jax.random.PRNGKey(0))
    params = shapes["params"]
    # The GRU dominates: zr and q see [h (64), context (32), motion (64)] through 3x3 windows.
    assert count_params(params["refine"]["update"]["gru"]) == 9 * 160 * 128 + 128 + 9 * 160 * 64 + 64
    assert 3e5 < count_params(shapes) < 1e6


# ----------------------------------------------------------------------------------------------------------------------
# Learning a translation
# ----------------------------------------------------------------------------------------------------------------------

_SIZE, _PAD = 32, 4
STEPS_DEFAULT, LR_DEFAULT = 80, 3e-3
STEPS_SLOW, LR_SLOW = 1000, 1e-3


def _textures(rng, n, size):
    """Low-pass filtered noise [n, size, size, 3] (Gaussian blur, sigma 2 px, periodic), zero mean, unit std."""
    f = np.fft.fftfreq(size)
    g = np.exp(-(f[:, None] ** 2 + f[None, :] ** 2) * (2 * np.pi * 2.0) ** 2 / 2)
    noise = rng.standard_normal((n, size, size, 3))
    sm = np.real(np.fft.ifft2(np.fft.fft2(noise, axes=(1, 2)) * g[None, :, :, None], axes=(1, 2)))
    sm -= sm.mean(axis=(1, 2, 3), keepdims=True)
    return (sm / sm.std(axis=(1, 2, 3), keepdims=True)).astype(np.float32)


def _pairs(rng, shifts):
    """(source, target) [n, 32, 32, 3] with target[i, j] = source[i + dy, j + dx], cropped from a bigger canvas."""
    big = _textures(rng, len(shifts), _SIZE + 2 * _PAD)
    crop = (slice(_PAD, _PAD + _SIZE),) * 2
    src = big[:, crop[0], crop[1]]
    tgt = np.stack([np.roll(b, (-dy, -dx), axis=(0, 1))[crop] for b, (dx, dy) in zip(big, shifts)])
    return src, tgt


class _TinyFlowNet(nn.Module):
    """Shared stride-4 conv encoder (3x3 conv, ReLU, 4x4 mean pool, Dense) + FlowHead. images [N,32,32,3]."""

    iters: int = 3

    @nn.compact
    def __call__(self, target, source):
        conv, proj = _Conv(16, 3, name="enc_conv"), nn.Dense(32, name="enc_proj")

        def encode(x):
            x = nn.relu(conv(x))
            b, h, w, c = x.shape
            return proj(x.reshape(b, h // 4, 4, w // 4, 4, c).mean(axis=(2, 4)))

        head = FlowHead(hidden=32, context=16, feature_dim=32, iters=self.iters, name="flow")
        return head(encode(target), encode(source), (_SIZE, _SIZE))


def _train(shift_fn, steps, batch, lr, pool=64, seed=0):
    """Adam on flow_warp_loss over a fixed pool of pairs -> (losses [steps], mean interior flow [8, 2] on held-out
    pairs, their true shifts [8, 2])."""
    rng = np.random.default_rng(seed)
    net = _TinyFlowNet()
    pool_shifts = shift_fn(rng, pool)
    pool_src, pool_tgt = _pairs(rng, pool_shifts)
    params = jax.jit(net.init)(jax.random.PRNGKey(seed), pool_tgt[:batch], pool_src[:batch])
    opt = optax.adam(lr)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, src, tgt):
        loss, grads = jax.value_and_grad(lambda p: flow_warp_loss(net.apply(p, tgt, src), src, tgt))(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    losses = []
    for _ in range(steps):
        idx = rng.integers(0, len(pool_shifts), batch)
        params, opt_state, loss = step(params, opt_state, pool_src[idx], pool_tgt[idx])
        losses.append(float(loss))
    test_shifts = shift_fn(rng, 8)
    test_src, test_tgt = _pairs(rng, test_shifts)
    flow = np.asarray(jax.jit(net.apply)(params, test_tgt, test_src))
    interior_mean = flow[:, 4:-4, 4:-4].mean(axis=(1, 2))
    return np.asarray(losses), interior_mean, np.asarray(test_shifts, np.float32)


def test_flow_head_learns_a_known_translation():
    # One shift for all pairs (a bias could fit it); the sign/axis convention is what is checked here, since the
    # pairs are built with np.roll, independently of `warp`. The slow variant below needs the correlation.
    losses, pred, true = _train(lambda rng, n: [(2, -1)] * n, steps=STEPS_DEFAULT, batch=4, lr=LR_DEFAULT)
    assert losses[:5].mean() > 3.0 * losses[-10:].mean(), (losses[:5], losses[-10:])
    assert np.abs(pred - true).max() < 0.6, pred


@pytest.mark.slow
def test_flow_head_learns_per_sample_translations():
    # Shifts differ per sample, so a constant (bias-only) flow cannot pass: the correlation must be used.
    def shifts(rng, n):
        return [tuple(int(v) for v in s) for s in rng.integers(-2, 3, size=(n, 2))]

    losses, pred, true = _train(shifts, steps=STEPS_SLOW, batch=8, lr=LR_SLOW, pool=256)
    assert losses[:10].mean() > 3.0 * losses[-20:].mean(), (losses[:10], losses[-20:])
    assert np.abs(pred - true).mean() < 0.4, np.c_[pred, true]
