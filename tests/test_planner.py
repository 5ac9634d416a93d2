"""Visual planner: UNet shapes and causality, diffusion maths, DDIM, condition dropout, overfitting."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from clover_jax.configs.planner import get_config
from clover_jax.models.diffusion import Diffusion, cosine_alpha_bar, min_snr_weight
from clover_jax.models.planner import build_planner, keep_large_changes, make_planner_loss
from clover_jax.models.unet import VideoUNet
from clover_jax.training.checkpoint import transfer_params


@pytest.fixture(scope="module")
def tiny():
    config = get_config("tiny")
    planner = build_planner(config)
    params = planner.init(jax.random.PRNGKey(0))
    return config, planner, params


def _batch(config, b=2, seed=0):
    r = np.random.default_rng(seed)
    s, k = config.model.image_size, config.model.num_frames
    return {"cond_rgbd": r.uniform(-1, 1, (b, s, s, 4)).astype(np.float32),
            "frames_rgbd": r.uniform(-1, 1, (b, k, s, s, 4)).astype(np.float32),
            "lang_tokens": r.normal(size=(b, 5, 384)).astype(np.float32),
            "lang_mask": np.array([[True] * 5, [True] * 3 + [False] * 2] * (b // 2) + [[True] * 5] * (b % 2))}


def test_unet_output_shape_equals_input(tiny):
    config, planner, params = tiny
    b = _batch(config)
    out = planner.denoise(params, b["frames_rgbd"], b["cond_rgbd"], jnp.array([0.3, 0.9]), b["lang_tokens"],
                          b["lang_mask"])
    assert out.shape == b["frames_rgbd"].shape
    assert np.all(np.isfinite(np.asarray(out)))


@pytest.mark.parametrize("patch,full_res_width", [(1, 0), (2, 4)])
def test_unet_is_causal_in_time(patch, full_res_width):
    """Changing noisy frame j + 1 leaves the output for frames <= j unchanged; frame j + 1 changes
    (also with space-to-depth and the full-resolution head)."""
    net = VideoUNet(channels=(8, 16), attn_levels=(1,), heads=2, groups=4, patch=patch, text_latents=2, text_dim=8,
                    full_res_width=full_res_width)
    r = np.random.default_rng(1)
    x = jnp.asarray(r.normal(size=(1, 4, 8, 8, 4)), jnp.float32)
    cond = jnp.asarray(r.normal(size=(1, 8, 8, 4)), jnp.float32)
    text, mask = jnp.asarray(r.normal(size=(1, 3, 384)), jnp.float32), jnp.ones((1, 3), bool)
    params = net.init(jax.random.PRNGKey(0), x, cond, jnp.zeros((1,)), text, mask)
    # zero-initialised output/attention projections would hide any leak: randomise every leaf
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(2), len(leaves))
    params = jax.tree.unflatten(tree, [l + 0.1 * jax.random.normal(k, l.shape) for l, k in zip(leaves, keys)])
    f = jax.jit(lambda x: net.apply(params, x, cond, jnp.array([0.5]), text, mask))
    y0 = np.asarray(f(x))
    j = 1
    y1 = np.asarray(f(x.at[:, j + 1].add(1.0)))
    np.testing.assert_allclose(y1[:, : j + 1], y0[:, : j + 1], atol=1e-5)
    assert np.abs(y1[:, j + 1] - y0[:, j + 1]).max() > 1e-3


def test_min_snr_weight_closed_form():
    ab = jnp.asarray([0.999, 0.9, 0.5, 0.1, 0.001])
    snr = np.asarray(ab) / (1 - np.asarray(ab))
    expected = np.minimum(snr, 5.0) / (snr + 1.0)
    np.testing.assert_allclose(np.asarray(min_snr_weight(ab, 5.0)), expected, rtol=1e-5)
    # high SNR: gamma / (SNR + 1); low SNR: SNR / (SNR + 1) = alpha_bar
    np.testing.assert_allclose(float(min_snr_weight(jnp.asarray(0.001), 5.0)), 0.001, rtol=1e-3)


def test_cosine_schedule_is_monotone():
    ab = cosine_alpha_bar(100)
    assert ab[0] == 1.0 and np.all(np.diff(ab) < 0) and ab[-1] > 0


def test_ddim_with_true_noise_recovers_x0():
    """An oracle denoiser that knows x0 returns the exact v: DDIM lands on x0 for any step count."""
    diff = Diffusion(num_timesteps=50, residual=False)
    r = np.random.default_rng(0)
    x0 = jnp.asarray(r.uniform(-0.9, 0.9, (2, 3, 4, 4, 4)), jnp.float32)
    cond = jnp.zeros((2, 4, 4, 4))

    def oracle(x_t, c, t, text, mask):
        ab = diff.alpha_bar[jnp.round(t * diff.T).astype(jnp.int32)].reshape(-1, 1, 1, 1, 1)
        x0b = jnp.concatenate([x0] * (x_t.shape[0] // x0.shape[0]))
        return (jnp.sqrt(ab) * x_t - x0b) / jnp.sqrt(1 - ab)

    text, mask = jnp.zeros((2, 2, 8)), jnp.ones((2, 2), bool)
    for steps, loop in ((50, "scan"), (7, "unroll"), (1, "unroll")):
        out = diff.sample(oracle, jax.random.PRNGKey(3), cond, text, mask, 3, num_steps=steps, guidance=4.0, loop=loop)
        np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=1e-4)


def test_initialised_sampler_starts_from_the_noised_init_and_is_checked(tiny):
    """strength s < 1 (SDEdit, beyond the paper): the first denoiser call is at time round(s T) on
    x0_init noised to that time with the sampler's own noise draw; an oracle denoiser that knows
    x0 still lands on it; s = 1 starts at T from pure noise; bad strengths, step counts above the
    start time and a missing or wrong-shape init are clear errors, also through the planner."""
    diff = Diffusion(num_timesteps=50, residual=False)
    r = np.random.default_rng(1)
    x0 = jnp.asarray(r.uniform(-0.9, 0.9, (2, 3, 4, 4, 4)), jnp.float32)
    init = jnp.asarray(r.uniform(-0.9, 0.9, x0.shape), jnp.float32)
    cond, text, mask = jnp.zeros((2, 4, 4, 4)), jnp.zeros((2, 2, 8)), jnp.ones((2, 2), bool)
    calls = []

    def oracle(x_t, c, t, tx, m):
        calls.append((np.asarray(t), np.asarray(x_t)))
        ab = diff.alpha_bar[jnp.round(t * diff.T).astype(jnp.int32)].reshape(-1, 1, 1, 1, 1)
        return (jnp.sqrt(ab) * x_t - x0) / jnp.sqrt(1 - ab)

    key = jax.random.PRNGKey(5)
    out = diff.sample(oracle, key, cond, text, mask, 3, num_steps=4, guidance=0.0, x0_init=init, strength=0.3)
    np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=1e-4)
    assert len(calls) == 4
    np.testing.assert_allclose(calls[0][0], 15 / 50)
    start = diff.q_sample(init, jnp.full((2,), 15), diff.noise(key, x0.shape))
    np.testing.assert_allclose(calls[0][1], np.asarray(start), atol=1e-6)
    calls.clear()
    diff.sample(oracle, key, cond, text, mask, 3, num_steps=2, guidance=0.0, x0_init=init, strength=1.0)
    np.testing.assert_allclose(calls[0][0], 1.0)
    np.testing.assert_allclose(calls[0][1], np.asarray(diff.noise(key, x0.shape)), atol=1e-6)
    for bad in (0.0, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="init strength"):
            diff.sample(oracle, key, cond, text, mask, 3, num_steps=2, x0_init=init, strength=bad)
    with pytest.raises(ValueError, match="start time of an initialised sampler"):
        diff.sample(oracle, key, cond, text, mask, 3, num_steps=16, x0_init=init, strength=0.3)
    with pytest.raises(ValueError, match="needs x0_init"):
        diff.sample(oracle, key, cond, text, mask, 3, num_steps=2, strength=0.3)
    with pytest.raises(ValueError, match="needs x0_init"):
        diff.sample(oracle, key, cond, text, mask, 3, num_steps=2, x0_init=init[:, :2], strength=0.3)
    # through the planner: its init is a change in normalised units, and it is checked before sampling
    config, planner, params = tiny
    b = _batch(config, b=2, seed=3)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    args = (params, keys, b["cond_rgbd"], b["lang_tokens"], b["lang_mask"])
    change = np.random.default_rng(4).uniform(-0.5, 0.5, b["frames_rgbd"].shape).astype(np.float32)
    with pytest.raises(ValueError, match="needs an init plan"):
        planner.sample(*args, num_steps=2, guidance=1.0, init_strength=0.5)
    with pytest.raises(ValueError, match="needs an init plan"):
        planner.sample(*args, num_steps=2, guidance=1.0, init=jnp.asarray(change[:1]), init_strength=0.5)
    with pytest.raises(ValueError, match="non-finite"):
        planner.sample(*args, num_steps=2, guidance=1.0, init=jnp.full(change.shape, jnp.nan), init_strength=0.5)
    with pytest.raises(ValueError, match="init_strength < 1"):
        planner.sample(*args, num_steps=2, guidance=1.0, init=jnp.asarray(change))
    plain = get_config("tiny")
    plain.diffusion.residual = False
    with pytest.raises(ValueError, match="residual target"):
        build_planner(plain).sample(*args, num_steps=2, guidance=1.0, init=jnp.asarray(change), init_strength=0.5)


def test_ddim_loops_agree_and_per_episode_keys(tiny):
    config, planner, params = tiny
    b = _batch(config)
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    args = (params, keys, b["cond_rgbd"], b["lang_tokens"], b["lang_mask"])
    outs = [np.asarray(planner.sample(*args, num_steps=3, guidance=2.0, loop=loop)) for loop in ("unroll", "scan", "python")]
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-4)
    np.testing.assert_allclose(outs[2], outs[0], atol=1e-4)
    # the python loop's step takes the parameters as an argument: new params, no new compile
    step = planner._python_step(2.0)
    n = step._cache_size()
    other = jax.tree.map(lambda x: x * 0.5, params)
    planner.sample(other, keys, b["cond_rgbd"], b["lang_tokens"], b["lang_mask"], num_steps=3, guidance=2.0,
                   loop="python")
    assert planner._python_step(2.0) is step and step._cache_size() == n
    assert outs[0].shape == b["frames_rgbd"].shape and np.abs(outs[0]).max() <= 1.0
    # an episode's sample depends only on its own key
    solo = planner.sample(params, keys[:1], b["cond_rgbd"][:1], b["lang_tokens"][:1], b["lang_mask"][:1],
                          num_steps=3, guidance=2.0)
    np.testing.assert_allclose(np.asarray(solo)[0], outs[0][0], atol=1e-4)


def test_change_threshold_resets_small_changes_to_the_conditioning_frame(tiny):
    """keep_large_changes (beyond the paper): a pixel whose largest channel change against the
    conditioning frame is <= tau takes the conditioning frame's values in every channel, any other
    pixel keeps the sampler's; tau 0 is the identity; the sampler applies it to its own frames;
    a bad tau is refused."""
    cond = np.zeros((1, 2, 2, 4), np.float32)
    frames = np.zeros((1, 2, 2, 2, 4), np.float32)
    frames[0, 0, 0, 0] = [0.05, -0.1, 0.0, 0.02]  # largest change 0.1 <= 0.15: reset
    frames[0, 0, 0, 1] = [0.0, 0.0, 0.0, -0.3]  # depth alone moved: kept, RGB too
    frames[0, 1, 1, 1] = [0.2, 0.01, 0.0, 0.0]  # kept with its small channels
    out = keep_large_changes(frames, cond, 0.15)
    want = frames.copy()
    want[0, 0, 0, 0] = 0.0
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(np.asarray(keep_large_changes(jnp.asarray(frames), jnp.asarray(cond), 0.15)), want)
    assert keep_large_changes(frames, cond, 0.0) is frames
    config, planner, params = tiny
    b = _batch(config, seed=6)
    keys = jax.random.split(jax.random.PRNGKey(6), 2)
    args = (params, keys, b["cond_rgbd"], b["lang_tokens"], b["lang_mask"])
    raw = np.asarray(planner.sample(*args, num_steps=3, guidance=2.0, loop="python"))
    moved = np.abs(raw - b["cond_rgbd"][:, None]).max(-1)
    tau = float(np.median(moved))  # half the pixels on each side, so the comparison below is not vacuous
    assert 0 < tau < 2 and 0 < (moved <= tau).mean() < 1
    kept = np.asarray(planner.sample(*args, num_steps=3, guidance=2.0, loop="python", change_threshold=tau))
    np.testing.assert_allclose(kept, keep_large_changes(raw, b["cond_rgbd"], tau), atol=1e-5)
    for bad in (-0.1, 2.0, float("nan")):
        with pytest.raises(ValueError, match="change threshold"):
            planner.sample(*args, num_steps=3, guidance=2.0, loop="python", change_threshold=bad)


def test_chunked_sampling_equals_the_whole_batch(tiny):
    """Micro-batches (lax.map over chunks, the batch padded to a multiple of the chunk) give every
    episode the frames it gets in one call for the whole batch; bad chunk values are refused."""
    config, planner, params = tiny
    b = _batch(config, b=3, seed=2)
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    args = (params, keys, b["cond_rgbd"], b["lang_tokens"], b["lang_mask"])
    whole = np.asarray(planner.sample(*args, num_steps=2, guidance=1.5, loop="scan"))
    for chunk in (1, 2):  # 2 pads the batch of 3 to 4
        out = np.asarray(jax.jit(lambda *a: planner.sample(*a, num_steps=2, guidance=1.5, loop="scan", chunk=chunk))(*args))
        assert out.shape == whole.shape
        np.testing.assert_allclose(out, whole, atol=1e-4)
    np.testing.assert_allclose(np.asarray(planner.sample(*args, num_steps=2, guidance=1.5, chunk=3)), whole, atol=1e-4)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="chunk"):
            planner.sample(*args, num_steps=2, guidance=1.5, chunk=bad)
    with pytest.raises(ValueError, match="traced sampler loop"):
        planner.sample(*args, num_steps=2, guidance=1.5, loop="python", chunk=2)


def test_condition_dropout_rate():
    diff = Diffusion(cond_drop=0.1)
    text = jnp.ones((20_000, 2, 3))
    mask = jnp.zeros((20_000, 2), bool)
    t, m, dropped = diff.drop_condition(jax.random.PRNGKey(0), text, mask)
    rate = float(jnp.mean(dropped))
    assert abs(rate - 0.1) < 0.01
    t, m, d = np.asarray(t), np.asarray(m), np.asarray(dropped)
    assert np.all(t[d] == 0) and np.all(m[d]) and np.all(t[~d] == 1) and not np.any(m[~d])
    _, _, none = Diffusion(cond_drop=0.0).drop_condition(jax.random.PRNGKey(0), text, mask)
    assert not np.any(np.asarray(none))


@pytest.mark.parametrize("scale", [1.0, 4.0])
def test_residual_target_round_trip(scale):
    diff = Diffusion(residual=True, residual_scale=scale)
    r = np.random.default_rng(0)
    frames = jnp.asarray(r.uniform(-1, 1, (2, 3, 4, 4, 4)), jnp.float32)
    cond = jnp.asarray(r.uniform(-1, 1, (2, 4, 4, 4)), jnp.float32)
    x0 = diff.to_x0(frames, cond)
    assert float(jnp.abs(x0).max()) <= diff.x0_bound == scale
    np.testing.assert_allclose(np.asarray(x0), scale * 0.5 * (np.asarray(frames) - np.asarray(cond)[:, None]),
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(diff.to_frames(x0, cond)), np.asarray(frames), atol=1e-5)


def test_residual_scale_widens_the_sampler_clip_and_is_checked():
    """A scaled x_0 estimate beyond the unscaled range survives a DDIM step (clipped to +-scale,
    not to +-1), and bad scales are refused."""
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="residual_scale"):
            Diffusion(residual_scale=bad)
    diff = Diffusion(num_timesteps=10, residual=True, residual_scale=4.0)
    x = jnp.zeros((1, 1, 2, 2, 4))
    cond = jnp.zeros((1, 2, 2, 4))
    text, mask = jnp.zeros((1, 1, 3)), jnp.ones((1, 1), bool)
    target = 3.0  # a clean sample well outside [-1, 1], inside [-4, 4]
    ab = diff.alpha_bar[10]
    # v such that x0 = sqrt(ab) x - sqrt(1 - ab) v = target, with x = 0
    den = lambda x_t, c, t, tx, m: jnp.full_like(x_t, -target / jnp.sqrt(1.0 - ab))
    out = diff.ddim_step(den, x, 10, 0, cond, text, mask, text, mask, 0.0)
    np.testing.assert_allclose(np.asarray(out), target, rtol=1e-4)
    assert float(jnp.abs(diff.to_frames(out, cond)).max()) <= 1.0


def test_bad_inputs_raise_clear_errors(tiny):
    config, planner, params = tiny
    b = _batch(config)
    s = config.model.image_size
    args = dict(num_steps=2, guidance=1.0)
    with pytest.raises(ValueError, match="guidance"):
        planner.sample(params, jax.random.PRNGKey(0), b["cond_rgbd"], b["lang_tokens"], b["lang_mask"],
                       num_steps=2, guidance=-1.0)
    with pytest.raises(ValueError, match="num_steps"):
        planner.sample(params, jax.random.PRNGKey(0), b["cond_rgbd"], b["lang_tokens"], b["lang_mask"],
                       num_steps=config.diffusion.num_timesteps + 1, guidance=1.0)
    with pytest.raises(ValueError, match="text tokens"):
        planner.sample(params, jax.random.PRNGKey(0), b["cond_rgbd"], b["lang_tokens"][..., :100], b["lang_mask"], **args)
    with pytest.raises(ValueError, match="conditioning frame must be"):
        planner.sample(params, jax.random.PRNGKey(0), jnp.zeros((2, s + 2, s + 2, 4)), b["lang_tokens"],
                       b["lang_mask"], **args)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        planner.sample(params, jax.random.PRNGKey(0), b["cond_rgbd"] * 255.0, b["lang_tokens"], b["lang_mask"], **args)
    with pytest.raises(ValueError, match="sampler loop"):
        planner.sample(params, jax.random.PRNGKey(0), b["cond_rgbd"], b["lang_tokens"], b["lang_mask"], num_steps=2,
                       guidance=1.0, loop="while")


def test_tiny_planner_overfits_one_clip(tiny):
    """Repeated training on one clip: the diffusion loss falls by a large factor; flow loss is finite."""
    import optax

    config, planner, params = tiny
    loss_fn = make_planner_loss(planner, config)
    batch = {k: jnp.asarray(v) for k, v in _batch(config, b=4, seed=3).items()}
    batch["frames_rgbd"] = jnp.clip(batch["cond_rgbd"][:, None] + 0.3, -1, 1) * jnp.ones_like(batch["frames_rgbd"])
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    @jax.jit
    def step(p, o, rng):
        (l, m), g = jax.value_and_grad(loss_fn, has_aux=True)(p, batch, rng)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, m

    # a fixed rng: the same noise and time every step, so the loss of that draw must go to ~0
    rng = jax.random.PRNGKey(7)
    p, o = params, opt
    first = None
    for i in range(60):
        p, o, m = step(p, o, rng)
        if first is None:
            first = float(m["diffusion_loss"])
    last = float(m["diffusion_loss"])
    assert np.isfinite(float(m["flow_loss"])) and float(m["flow_loss"]) > 0
    assert last < first / 10, (first, last)


def test_motion_weight_scales_the_error_on_changed_pixels_only(tiny):
    """motion_weight a: loss = mean((1 + a * changed) * err^2) * snr weight; with no changed pixel
    it equals the unweighted loss, and with every pixel changed it is (1 + a) times it."""
    config, planner, params = tiny
    batch = {k: jnp.asarray(v) for k, v in _batch(config, b=2, seed=5).items()}
    still = dict(batch, frames_rgbd=jnp.repeat(batch["cond_rgbd"][:, None], config.model.num_frames, 1))
    f = still["frames_rgbd"]
    moved = dict(batch, frames_rgbd=jnp.where(f > 0, f - 0.5, f + 0.5))  # every value changes by 0.5
    base_cfg = config.copy_and_resolve_references()
    base_cfg.flow.weight = 0.0
    weighted = base_cfg.copy_and_resolve_references()
    weighted.diffusion.motion_weight = 4.0
    rng = jax.random.PRNGKey(2)
    plain_fn, weighted_fn = make_planner_loss(planner, base_cfg), make_planner_loss(planner, weighted)
    for b, factor in ((still, 1.0), (moved, 5.0)):
        _, m0 = plain_fn(params, b, rng)
        _, m1 = weighted_fn(params, b, rng)
        frac = float(m1["changed_fraction"])
        assert frac == (0.0 if factor == 1.0 else 1.0), frac
        np.testing.assert_allclose(float(m1["diffusion_loss"]), factor * float(m0["diffusion_loss"]), rtol=1e-5)
        np.testing.assert_allclose(float(m1["x0_mse"]), float(m0["x0_mse"]), rtol=1e-6)
    bad = base_cfg.copy_and_resolve_references()
    bad.diffusion.motion_weight = -1.0
    with pytest.raises(ValueError, match="motion_weight"):
        make_planner_loss(planner, bad)


def test_clip_augmentation_switch_in_the_loss(tiny):
    """augment off (None or zeros) leaves the loss exactly as the paper recipe's; on, the loss sees
    the augmented clip (a different, finite value); negative values are a clear error."""
    import ml_collections

    config, planner, params = tiny
    config = config.copy_and_resolve_references()
    config.flow.weight = 0.0  # the diffusion term is enough here and compiles faster
    batch = {k: jnp.asarray(v) for k, v in _batch(config, b=2, seed=6).items()}
    off = ml_collections.ConfigDict(dict(shift=0, color_jitter=0.0))
    on = ml_collections.ConfigDict(dict(shift=2, color_jitter=0.3))
    fns = [make_planner_loss(planner, config, a) for a in (None, off, on)]
    l_none, l_off, l_on = jax.jit(lambda p, b, r: [f(p, b, r)[0] for f in fns])(params, batch, jax.random.PRNGKey(3))
    assert float(l_off) == float(l_none)
    assert np.isfinite(float(l_on)) and float(l_on) != float(l_none)
    with pytest.raises(ValueError, match="augment"):
        make_planner_loss(planner, config, ml_collections.ConfigDict(dict(shift=-1, color_jitter=0.0)))


def test_embedding_loss_matches_its_definition_and_needs_an_idm(tiny):
    """embed_loss (beyond the paper, off by default): w x the mean cosine distance between a frozen
    IDM's goal-query embeddings of the predicted clean frames and of the true ones, on clips whose
    text was kept; the frames reach the IDM as the policy's own normalisation would give them; the
    term's gradient reaches the planner; a weight without an IDM is a clear error; embed_loss.uncond
    averages over every clip, embed_loss.shift shifts both frames alike before the IDM."""
    from clover_jax.configs.policy import get_config as policy_config
    from clover_jax.data.loaders import denormalize_planner_frames, normalize_policy_frames, planner_to_policy_frames
    from clover_jax.models.planner import make_goal_embedder
    from clover_jax.models.policy import build_policy, cosine_distance

    config, planner, params = tiny
    config = config.copy_and_resolve_references()
    config.flow.weight = 0.0
    config.diffusion.cond_drop = 0.5
    planner = build_planner(config)
    pcfg = policy_config("tiny")
    assert pcfg.model.image_size == config.model.image_size
    policy = build_policy(pcfg)
    pparams = policy.init(jax.random.PRNGKey(1))
    pl_norm = {"depth_lo": 0.3, "depth_hi": 1.9, "depth_far": None}
    po_norm = {"depth_mean": 1.1, "depth_std": 0.4, "depth_far": 1.5}
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 16, 16, 4)).astype(np.float32))
    r_direct, d_direct = planner_to_policy_frames(x, pl_norm, po_norm)
    r_ref, d_ref = normalize_policy_frames(*denormalize_planner_frames(np.asarray(x), pl_norm), po_norm)
    np.testing.assert_allclose(np.asarray(r_direct), r_ref, atol=1 / 127.5)
    np.testing.assert_allclose(np.asarray(d_direct), d_ref, rtol=1e-5, atol=1e-5)

    embed = make_goal_embedder(policy, pparams, po_norm, pl_norm)
    embed_jit = jax.jit(embed)
    batch = {k: jnp.asarray(v) for k, v in _batch(config, b=4, seed=7).items()}
    rng = jax.random.PRNGKey(5)
    w = 0.7
    on = config.copy_and_resolve_references()
    on.embed_loss.weight = w
    # each loss jitted: one compile instead of op-by-op dispatch of a UNet and a ViT
    loss_off, m_off = jax.jit(make_planner_loss(planner, config))(params, batch, rng)
    loss_on, m_on = jax.jit(make_planner_loss(planner, on, goal_embedder=embed))(params, batch, rng)
    # the definition, step by step: the same terms the loss draws from its key
    terms = planner.diffusion.training_terms(jax.random.split(rng)[0], batch["frames_rgbd"], batch["cond_rgbd"],
                                             batch["lang_tokens"], batch["lang_mask"])
    x0 = jax.jit(planner.net.apply)(params, terms["x_t"], batch["cond_rgbd"], terms["t"], terms["text"], terms["mask"])
    b, k = batch["frames_rgbd"].shape[:2]
    flat = lambda a: a.reshape((b * k,) + a.shape[2:])
    dist = cosine_distance(embed_jit(flat(planner.diffusion.to_frames(x0, batch["cond_rgbd"]))),
                           embed_jit(flat(batch["frames_rgbd"]))).reshape(b, k).mean(axis=1)
    keep = ~np.asarray(terms["dropped"])
    assert 0 < keep.sum() < b  # the seed keeps some clips' text and drops others'
    expected = float(np.asarray(dist)[keep].mean())
    np.testing.assert_allclose(float(m_on["embed_loss"]), expected, rtol=1e-4)
    np.testing.assert_allclose(float(loss_on), float(loss_off) + w * expected, rtol=1e-5)
    assert float(m_off["embed_loss"]) == 0.0
    grads = jax.jit(jax.grad(lambda p: make_planner_loss(planner, on, goal_embedder=embed)(p, batch, rng)[1]["embed_loss"]))(params)
    assert float(optax.global_norm(grads)) > 0
    with pytest.raises(ValueError, match="needs a goal_embedder"):
        make_planner_loss(planner, on)
    # embed_loss.uncond: the same distances, averaged over every clip, the dropped-text ones too
    both = on.copy_and_resolve_references()
    both.embed_loss.uncond = True
    _, m_both = jax.jit(make_planner_loss(planner, both, goal_embedder=embed))(params, batch, rng)
    np.testing.assert_allclose(float(m_both["embed_loss"]), float(np.asarray(dist).mean()), rtol=1e-4)
    # embed_loss.shift: both frames shifted by the same offsets, drawn from the loss's key folded with 7
    from clover_jax.data.augment import shift_examples
    sh = on.copy_and_resolve_references()
    sh.embed_loss.shift = 3
    _, m_sh = jax.jit(make_planner_loss(planner, sh, goal_embedder=embed))(params, batch, rng)
    pred_s, true_s = shift_examples((planner.diffusion.to_frames(x0, batch["cond_rgbd"]), batch["frames_rgbd"]),
                                    jax.random.fold_in(rng, 7), 3)
    dist_s = cosine_distance(embed_jit(flat(pred_s)), embed_jit(flat(true_s))).reshape(b, k).mean(axis=1)
    np.testing.assert_allclose(float(m_sh["embed_loss"]), float(np.asarray(dist_s)[keep].mean()), rtol=1e-4)
    assert abs(float(m_sh["embed_loss"]) - expected) > 1e-6  # the shift changed what the IDM saw
    np.testing.assert_allclose(float(m_sh["diffusion_loss"]), float(m_on["diffusion_loss"]), rtol=1e-6)
    shifted = shift_examples((batch["frames_rgbd"],), jax.random.PRNGKey(0), 2)[0]
    assert shifted.shape == batch["frames_rgbd"].shape
    assert not np.allclose(np.asarray(shifted), np.asarray(batch["frames_rgbd"]))
    bad = config.copy_and_resolve_references()
    bad.embed_loss.weight = -1.0
    with pytest.raises(ValueError, match="embed_loss.weight must be finite and >= 0"):
        make_planner_loss(planner, bad, goal_embedder=embed)
    bad = on.copy_and_resolve_references()
    bad.embed_loss.shift = -2
    with pytest.raises(ValueError, match="embed_loss.shift must be >= 0"):
        make_planner_loss(planner, bad, goal_embedder=embed)



def test_retrieval_hint_starts_as_the_unhinted_planner_and_is_checked(tiny):
    """model.hint (beyond the paper): the hint's input conv and output gate start at zero, so a
    hinted planner warm-started from an unhinted one computes the same v for any hint; the gate adds
    exactly gate * hint_x0(hint) to the network's x0; sampling (guided) and the loss take the hint;
    a hint where none is expected, none where one is, or the wrong shape, is an
    error; the hint needs the residual target and no clip augmentation."""
    config, planner, params = tiny
    hc = get_config("tiny")
    hc.model.hint = True
    hinted = build_planner(hc)
    assert hinted.uses_hint and not planner.uses_hint
    hp = hinted.init(jax.random.PRNGKey(1))
    assert set(hp["params"]["unet"]) - set(params["params"]["unet"]) == {"hint_in", "hint_gate"}
    # the warm start's own transfer (train.init_partial): only the hint's parameters stay fresh
    merged, fresh, widened = transfer_params(params, hp)
    assert fresh and {f.split("/")[2] for f in fresh} == {"hint_in", "hint_gate"} and not widened
    b = _batch(config, b=3, seed=4)
    hint = np.random.default_rng(9).uniform(-1, 1, b["frames_rgbd"].shape).astype(np.float32)
    t = jnp.array([0.2, 0.5, 0.9])
    hx0 = hinted.hint_x0(jnp.asarray(hint))
    base = jax.jit(planner.denoise)(params, b["frames_rgbd"], b["cond_rgbd"], t, b["lang_tokens"], b["lang_mask"])
    x0 = jax.jit(lambda pp, h: hinted.net.apply(pp, b["frames_rgbd"], b["cond_rgbd"], t, b["lang_tokens"],
                                                 b["lang_mask"], hint=h))
    same = hinted.v_from_x0(b["frames_rgbd"], t, x0(merged, hx0))
    np.testing.assert_allclose(np.asarray(same), np.asarray(base), atol=1e-5)
    # the gate: x0 of the network moves by gate * hint_x0(hint), channel by channel
    from clover_jax.models.unet import HINT_GATE_SCALE

    gate = jnp.array([1.0, 0.0, 0.5, 2.0])
    gated = jax.tree_util.tree_map_with_path(
        lambda p, x: gate / HINT_GATE_SCALE if "hint_gate" in jax.tree_util.keystr(p) else x, merged)
    np.testing.assert_allclose(np.asarray(x0(gated, hx0) - x0(merged, hx0)), np.asarray(gate * hx0), atol=1e-5)
    # sampling with the hint (a guided call tiles it over both branches): it reaches the frames, and
    # with a zero gate and hint conv the frames are the unhinted planner's
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    args = (gated, keys, b["cond_rgbd"], b["lang_tokens"], b["lang_mask"])
    sample = lambda pp, h: np.asarray(hinted.sample(pp, *args[1:], num_steps=2, guidance=1.5, loop="python", hint=h))
    out = sample(gated, jnp.asarray(hint))
    assert out.shape == b["frames_rgbd"].shape and np.abs(sample(gated, jnp.asarray(-hint)) - out).max() > 1e-3
    plain = planner.sample(params, *args[1:], num_steps=2, guidance=1.5, loop="python")
    np.testing.assert_allclose(sample(merged, jnp.asarray(hint)), np.asarray(plain), atol=1e-4)
    # the loss reads hint_rgbd, and its gradient reaches the hint's parameters
    lc = hc.copy_and_resolve_references()
    lc.flow.weight = 0.0  # the flow head reads the same features with or without a hint: a smaller program
    loss_fn = make_planner_loss(hinted, lc)
    with pytest.raises(ValueError, match="hint_rgbd"):
        jax.eval_shape(loss_fn, gated, b, jax.random.PRNGKey(0))
    # conv_out starts at zero (nothing upstream of it gets a gradient at init): give it a trained-like value
    live = jax.tree_util.tree_map_with_path(
        lambda p, x: x + 0.01 * jax.random.normal(jax.random.PRNGKey(2), x.shape)
        if "conv_out" in jax.tree_util.keystr(p) else x, merged)
    (loss, _), g = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(live, dict(b, hint_rgbd=hint),
                                                                       jax.random.PRNGKey(0))
    assert np.isfinite(float(loss))
    assert float(jnp.abs(g["params"]["unet"]["hint_gate"]).sum()) > 0
    assert float(jnp.abs(g["params"]["unet"]["hint_in"]["conv"]["kernel"]).sum()) > 0
    # errors
    with pytest.raises(ValueError, match="takes a retrieval hint"):
        hinted.sample(*args, num_steps=2, guidance=1.5)
    with pytest.raises(ValueError, match="takes a retrieval hint"):
        hinted.sample(*args, num_steps=2, guidance=1.5, hint=jnp.asarray(hint[:, :1]))
    with pytest.raises(ValueError, match="non-finite"):
        hinted.sample(*args, num_steps=2, guidance=1.5, loop="python", hint=jnp.full(hint.shape, jnp.nan))
    with pytest.raises(ValueError, match="without a retrieval hint"):
        planner.sample(params, keys, b["cond_rgbd"], b["lang_tokens"], b["lang_mask"], num_steps=2, guidance=1.5,
                       hint=jnp.asarray(hint))
    bad = get_config("tiny")
    bad.model.hint, bad.diffusion.residual = True, False
    with pytest.raises(ValueError, match="residual target"):
        build_planner(bad)
    aug = get_config("tiny")
    aug.augment.shift = 2
    with pytest.raises(ValueError, match="does not transform the retrieval hint"):
        make_planner_loss(hinted, hc, aug.augment)


def test_skip_blend_passes_the_noisy_sample_through_at_low_noise(tiny):
    """diffusion.skip_sigma_data > 0 (beyond the paper): the clean estimate is g x_t / sqrt(ab) +
    (1 - g) F with g = sd^2 / (sigma^2 + sd^2); 0 leaves F as it is; at the first noise level a
    planner whose network knows nothing still returns (nearly) the clean sample; the loss runs
    with it; a bad sigma_d is refused."""
    r = np.random.default_rng(8)
    x0 = jnp.asarray(r.uniform(-1, 1, (2, 3, 4, 4, 4)), jnp.float32)
    f = jnp.asarray(r.uniform(-1, 1, x0.shape), jnp.float32)
    eps = jnp.asarray(r.normal(size=x0.shape), jnp.float32)
    off, on = Diffusion(num_timesteps=100), Diffusion(num_timesteps=100, skip_sigma_data=0.5)
    t_idx = jnp.asarray([1, 60])
    x_t = on.q_sample(x0, t_idx, eps)
    t = t_idx.astype(jnp.float32) / 100
    assert off.skip_blend(x_t, t, f) is f
    ab = np.asarray(on.alpha_bar)[[1, 60]].reshape(2, 1, 1, 1, 1)
    g = 0.25 / ((1 - ab) / ab + 0.25)
    np.testing.assert_allclose(np.asarray(on.skip_blend(x_t, t, f)), g * np.asarray(x_t) / np.sqrt(ab) + (1 - g) * np.asarray(f),
                               rtol=1e-5, atol=1e-6)
    assert g[0] > 0.99 and g[1] < 0.5
    low = np.asarray(on.skip_blend(x_t, t, f))[0]
    assert np.abs(low - np.asarray(x0)[0]).mean() < 0.05 < np.abs(np.asarray(f)[0] - np.asarray(x0)[0]).mean()
    with pytest.raises(ValueError, match="skip_sigma_data"):
        Diffusion(skip_sigma_data=-1.0)
    config, _, params = tiny
    cfg = get_config("tiny")
    cfg.diffusion.skip_sigma_data = 0.5
    planner = build_planner(cfg)
    assert planner.diffusion.skip_sigma_data == 0.5
    b = _batch(config, seed=9)
    loss, metrics = make_planner_loss(planner, cfg)(params, {k: jnp.asarray(v) for k, v in b.items()},
                                                    jax.random.PRNGKey(0))
    assert np.isfinite(float(loss)) and np.isfinite(float(metrics["x0_mse"]))


def test_full_resolution_head_starts_as_the_network_without_it():
    """model.full_res_width (beyond the paper): the head's parameters are the only new ones, its
    zero-initialised output conv makes a network warm-started from one without the head compute
    the same x0; once trained it corrects the output per pixel, reading the conditioning frame at
    full resolution (a one-pixel change of cond moves the head's correction within its three 3x3
    convs' 7x7 reach); a negative width is an error."""
    c = get_config("tiny")
    c.model.patch = 2
    plain = build_planner(c)
    pp = plain.init(jax.random.PRNGKey(0))
    hc = get_config("tiny")
    hc.model.patch, hc.model.full_res_width = 2, 6
    headed = build_planner(hc)
    hp = headed.init(jax.random.PRNGKey(1))
    assert set(hp["params"]["unet"]) - set(pp["params"]["unet"]) == {"full_res_head"}
    assert set(pp["params"]["unet"]) <= set(hp["params"]["unet"])
    merged, fresh, widened = transfer_params(pp, hp)  # the warm start's own transfer (train.init_partial)
    assert fresh and {f.split("/")[2] for f in fresh} == {"full_res_head"} and not widened
    b = _batch(c, b=2, seed=5)
    t = jnp.array([0.3, 0.8])
    x0 = lambda model, params, cond: np.asarray(model.net.apply(params, b["frames_rgbd"], cond, t, b["lang_tokens"],
                                                                b["lang_mask"]))
    # the UNet's own conv_out starts at zero too: give both networks the same trained-like value
    live = lambda params: jax.tree_util.tree_map_with_path(
        lambda p, x: x + 0.05 * jax.random.normal(jax.random.PRNGKey(7), x.shape)
        if "conv_out" in jax.tree_util.keystr(p) and "full_res_head" not in jax.tree_util.keystr(p) else x, params)
    base = x0(plain, live(pp), b["cond_rgbd"])
    np.testing.assert_allclose(x0(headed, live(merged), b["cond_rgbd"]), base, atol=1e-5)
    trained = jax.tree_util.tree_map_with_path(
        lambda p, x: x + 0.1 * jax.random.normal(jax.random.PRNGKey(8), x.shape)
        if "full_res_head" in jax.tree_util.keystr(p) else x, live(merged))
    out = x0(headed, trained, b["cond_rgbd"])
    assert np.abs(out - base).max() > 1e-3
    # the head reads cond per pixel: a one-pixel change of cond at (8, 8) moves its correction only
    # within its three 3x3 convs' 7x7 reach (the coarse output conv's reach is whole p x p blocks)
    from clover_jax.models.unet import FullResHead

    head = FullResHead(width=6, out_channels=4, patch=2)
    r = np.random.default_rng(3)
    args = [jnp.asarray(r.normal(size=s), jnp.float32) for s in [(1, 2, 16, 16, 4), (1, 2, 8, 8, 5),
                                                                   (1, 2, 16, 16, 4), (1, 16, 16, 4)]]
    hparams = head.init(jax.random.PRNGKey(0), *args)
    hparams = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.PRNGKey(9), x.shape), hparams)
    y0 = np.asarray(head.apply(hparams, *args))
    args[3] = args[3].at[:, 8, 8].add(1.0)
    moved = np.abs(np.asarray(head.apply(hparams, *args)) - y0).max(axis=(0, 1, 4)) > 1e-6
    rows, cols = np.nonzero(moved)
    assert moved[8, 8] and rows.min() == 5 and rows.max() == 11 and cols.min() == 5 and cols.max() == 11
    bad = get_config("tiny")
    bad.model.full_res_width = -1
    with pytest.raises(ValueError, match="full_res_width"):
        build_planner(bad)
