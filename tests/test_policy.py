"""Feedback-driven policy and BC baseline at the tiny preset: shapes, embeddings, losses, errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.configs.overrides import apply_overrides
from clover_jax.configs.policy import get_config
from clover_jax.data.synthetic import SyntheticMovingSquares
from clover_jax.data.loaders import check_motion_offset
from clover_jax.models.policy import build_policy, cosine_distance, make_policy_loss
from clover_jax.training.step import make_train_fn
from clover_jax.training.train_state import create_train_state, make_optimizer


@pytest.fixture(scope="module")
def idm():
    config = get_config("tiny")
    policy = build_policy(config)
    params = policy.init(jax.random.PRNGKey(0))
    data = SyntheticMovingSquares(config.model.image_size, config.train.batch_size, seed=0)
    return config, policy, params, data


@pytest.fixture(scope="module")
def bc():
    config = get_config("tiny")
    config.model.kind = "bc"
    policy = build_policy(config)
    return config, policy, policy.init(jax.random.PRNGKey(0))


def test_idm_shapes_and_dtypes(idm):
    config, policy, params, data = idm
    batch = data.batch_at(0)
    b, s, e = config.train.batch_size, config.model.image_size, config.model.embed_dim
    assert batch["rgb_cur"].shape == (b, s, s, 3) and batch["depth_goal"].shape == (b, s, s, 1)
    assert batch["action"].shape == (b, 7) and set(np.unique(batch["action"][:, 6])) <= {-1.0, 1.0}
    assert batch["rgb_cur"].min() >= -1 and batch["rgb_cur"].max() <= 1
    out = jax.jit(policy.apply)(params, batch)
    assert out["action"].shape == (b, 6) and out["action"].dtype == jnp.float32
    assert out["gripper_logit"].shape == (b,) and out["gripper_logit"].dtype == jnp.float32
    assert out["e_cur"].shape == (b, e) and out["e_goal"].shape == (b, e)
    assert np.all(np.abs(out["action"]) < 1)
    act = jax.jit(policy.predict_action)(params, batch, config.control.gripper_close_threshold)
    assert act.shape == (b, 7) and set(np.unique(np.asarray(act[:, 6]))) <= {-1.0, 1.0}


def test_bc_shapes(bc, idm):
    config, policy, params = bc
    batch = idm[3].batch_at(0)
    out = jax.jit(policy.apply)(params, batch)
    assert out["action"].shape == (config.train.batch_size, 6) and out["gripper_logit"].shape == (config.train.batch_size,)
    assert "e_goal" not in out
    with pytest.raises(ValueError, match="only the 'cur' query"):
        policy.embed(params, batch["rgb_cur"], batch["depth_cur"], "goal")
    with pytest.raises(ValueError, match=r"lang_emb must have shape \[B, 384\]"):
        policy.apply(params, dict(batch, lang_emb=batch["lang_emb"][:, :10]))


def test_embed_matches_forward_and_self_distance_is_zero(idm):
    _, policy, params, data = idm
    batch = data.batch_at(1)
    out = jax.jit(policy.apply)(params, batch)
    embed = jax.jit(policy.embed, static_argnums=3)
    e_cur = embed(params, batch["rgb_cur"], batch["depth_cur"], "cur")
    e_goal = embed(params, batch["rgb_goal"], batch["depth_goal"], "goal")
    np.testing.assert_allclose(e_cur, out["e_cur"], atol=1e-5)
    np.testing.assert_allclose(e_goal, out["e_goal"], atol=1e-5)
    np.testing.assert_allclose(cosine_distance(e_cur, e_cur), 0.0, atol=1e-6)
    e_cg = embed(params, batch["rgb_cur"], batch["depth_cur"], "goal")
    np.testing.assert_allclose(cosine_distance(e_cg, e_cg), 0.0, atol=1e-6)
    assert not np.allclose(e_cur, e_cg)  # the two queries are separate parameters
    with pytest.raises(ValueError, match="which must be one of"):
        policy.embed(params, batch["rgb_cur"], batch["depth_cur"], "next")
    # the controller's path: heads on the embeddings == the full forward pass
    a_full = policy.predict_action(params, batch, 0.4)
    a_emb = policy.predict_action_from_embeddings(params, e_cur, e_goal, 0.4)
    np.testing.assert_allclose(a_emb[:, :6], a_full[:, :6], atol=1e-5)
    logit = np.asarray(out["gripper_logit"])
    clear = np.abs(1 - 1 / (1 + np.exp(-logit)) - 0.4) > 1e-4  # away from the threshold the sign must agree
    np.testing.assert_array_equal(np.asarray(a_emb[clear, 6]), np.asarray(a_full[clear, 6]))


def test_cosine_distance_values():
    a = jnp.array([[1.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    b = jnp.array([[0.0, 3.0], [-1.0, -1.0], [5.0, 0.0]])
    np.testing.assert_allclose(cosine_distance(a, b), [1.0, 2.0, 0.0], atol=1e-6)


def test_wrong_image_size_is_rejected_with_expected_shape(idm):
    _, policy, params, data = idm
    batch = data.batch_at(0)
    small = dict(batch, rgb_goal=batch["rgb_goal"][:, :8, :8])
    with pytest.raises(ValueError, match=r"rgb_goal must have shape \[B, 16, 16, 3\], got \(16, 8, 8, 3\)"):
        policy.apply(params, small)
    with pytest.raises(ValueError, match=r"depth must have shape \[B, 16, 16, 1\]"):
        policy.embed(params, batch["rgb_cur"], batch["rgb_cur"], "cur")


def test_loss_options_and_gripper_target(idm):
    config, policy, params, data = idm
    batch = data.batch_at(2)
    out = policy.apply(params, batch)
    huber = make_policy_loss(policy, config.loss)
    loss, m = huber(params, batch, jax.random.PRNGKey(0))
    err = np.asarray(out["action"]) - batch["action"][:, :6]
    np.testing.assert_allclose(m["action_mse"], np.mean(err ** 2), rtol=1e-5)
    np.testing.assert_allclose(m["action_loss"], np.mean(0.5 * err ** 2), rtol=1e-5)  # |err| < delta = 1
    target = (batch["action"][:, 6] > 0).astype(np.float32)
    logit = np.asarray(out["gripper_logit"], np.float64)
    bce = np.mean(np.log1p(np.exp(-logit)) * target + np.log1p(np.exp(logit)) * (1 - target))
    np.testing.assert_allclose(m["gripper_bce"], bce, rtol=1e-4)
    np.testing.assert_allclose(loss, m["action_loss"] + 0.1 * bce, rtol=1e-4)
    np.testing.assert_allclose(m["gripper_acc"], np.mean((logit > 0) == (target > 0)), rtol=1e-6)
    mse_cfg = config.loss.copy_and_resolve_references()
    mse_cfg.action_loss = "mse"
    _, m2 = make_policy_loss(policy, mse_cfg)(params, batch, None)
    np.testing.assert_allclose(m2["action_loss"], np.mean(err ** 2), rtol=1e-5)
    bad = config.loss.copy_and_resolve_references()
    bad.action_loss = "l1"
    with pytest.raises(ValueError, match="huber' or 'mse"):
        make_policy_loss(policy, bad)


@pytest.mark.parametrize("kind", ["idm", "bc", "motion"])
def test_loss_decreases_on_synthetic_data(kind, idm, bc, motion_idm):
    config, policy, params = {"idm": idm[:3], "bc": bc, "motion": motion_idm[:3]}[kind]
    data = idm[3]
    tx, schedule = make_optimizer(config.optim, config.train.num_steps)
    state = create_train_state(params, tx, jax.random.PRNGKey(1))
    # the motion IDM trains with augmentation, which must shift its earlier frame with the others
    augment = config.augment if kind == "motion" else None
    train = make_train_fn(make_policy_loss(policy, config.loss, augment), tx, ema_decay=config.ema.decay,
                          schedule=schedule)
    losses = []
    for call in range(5):  # 5 calls x 8 scanned steps = 40 steps
        items = [data.batch_at(call * 8 + i) for i in range(8)]
        state, m = train(state, {k: np.stack([b[k] for b in items]) for k in items[0]})
        losses.extend(np.asarray(m["loss"]).tolist())
    assert int(state.step) == 40 and len(losses) == 40
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.93 * first, (first, last)  # measured: 0.181 -> 0.163 (idm), predicting 0 gives ~0.18


def test_config_presets_and_overrides():
    for name in ("tiny", "cpu", "paper"):
        c = get_config(name)
        assert c.model.image_size % c.model.patch_size == 0 and c.model.rgb_dim % 4 == 0
    assert get_config("paper").model.image_size == 128
    c = apply_overrides(get_config("tiny"), ["--config.model.rgb_dim=64", "optim.lr=1e-2", "model.head_hidden=(8,8)",
                                             "ema.warmup=false", "loss.action_loss=mse"])
    assert c.model.rgb_dim == 64 and c.optim.lr == 0.01 and c.model.head_hidden == (8, 8)
    assert c.ema.warmup is False and c.loss.action_loss == "mse"
    with pytest.raises(KeyError, match="model.nope"):
        apply_overrides(c, ["--config.model.nope=1"])
    with pytest.raises(ValueError, match="model.rgb_dim"):
        apply_overrides(c, ["--config.model.rgb_dim=abc"])
    with pytest.raises(ValueError, match="unknown policy preset"):
        get_config("huge")


def test_conv_stem_keeps_the_token_grid():
    from clover_jax.models.vit import ViT

    x = jnp.zeros((2, 16, 16, 3)).at[0, 5, 5].set(1.0).at[1, 5, 6].set(1.0)  # a dot moved by one pixel
    plain, stem = ViT(8, 16, 1, 2), ViT(8, 16, 1, 2, stem=(4, 8))
    for m in (plain, stem):
        params = m.init(jax.random.PRNGKey(0), x)
        assert m.apply(params, x).shape == (2, 2, 2, 16)
    with pytest.raises(ValueError, match="stride"):
        ViT(4, 16, 1, 2, stem=(4, 8, 8)).init(jax.random.PRNGKey(0), x)
    cfg = get_config("tiny")
    cfg.model.rgb_stem, cfg.model.depth_stem = (8,), (4,)
    policy = build_policy(cfg)
    params = policy.init(jax.random.PRNGKey(0))
    assert "stem" in params["params"]["encoder"]["rgb_vit"]
    s = cfg.model.image_size
    out = policy.apply(params, {k: jnp.zeros((2, s, s, c)) for k, c in
                                (("rgb_cur", 3), ("depth_cur", 1), ("rgb_goal", 3), ("depth_goal", 1))})
    assert out["action"].shape == (2, 6)


def test_gripper_hysteresis_keeps_the_last_command_between_thresholds(idm):
    _, policy, params, _ = idm
    e = jax.random.normal(jax.random.PRNGKey(5), (2, 4, policy.module.embed_dim))
    out = policy.module.apply(params, e[0], e[1], method="from_embeddings")
    p = np.asarray(1.0 - jax.nn.sigmoid(out["gripper_logit"]))
    for i in range(4):  # thresholds just around each row's P(close): closed stays closed, open stays open
        hi, lo = float(p[i]) + 1e-3, float(p[i]) - 1e-3
        a = policy.predict_action_from_embeddings(params, e[0][i:i + 1].repeat(2, 0), e[1][i:i + 1].repeat(2, 0),
                                                  hi, jnp.array([True, False]), lo)
        np.testing.assert_array_equal(np.asarray(a[:, 6]), [-1.0, 1.0])
    plain = policy.predict_action_from_embeddings(params, e[0], e[1], 0.4)
    same = policy.predict_action_from_embeddings(params, e[0], e[1], 0.4, jnp.zeros(4, bool), 0.4)
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(same))


def _huber(x):
    """optax.huber_loss(x, 0, delta=1) in numpy."""
    return np.where(np.abs(x) < 1, 0.5 * x ** 2, np.abs(x) - 0.5)


def test_distance_loss_matches_its_definition_and_trains_the_distance(idm):
    config, policy, params, data = idm
    batch = dict(data.batch_at(3))
    batch["goal_steps"] = np.arange(batch["action"].shape[0], dtype=np.float32) % 5 + 1
    cfg = config.loss.copy_and_resolve_references()
    base_loss, base_m = make_policy_loss(policy, cfg)(params, batch, None)
    assert "distance_loss" not in base_m  # off by default: the paper's recipe
    cfg.distance_weight, cfg.distance_per_step = 0.5, 0.02
    loss_fn = make_policy_loss(policy, cfg)
    loss, m = loss_fn(params, batch, None)
    out = policy.apply(params, batch)
    d_k = np.asarray(cosine_distance(out["e_cur"], out["e_goal"])) / 0.02
    d_0 = np.asarray(cosine_distance(out["e_cur"], out["e_goal_self"])) / 0.02
    expect = np.mean(_huber(d_k - batch["goal_steps"])) + np.mean(_huber(d_0))
    np.testing.assert_allclose(m["distance_loss"], expect, rtol=1e-4)
    np.testing.assert_allclose(loss, base_loss + 0.5 * expect, rtol=1e-4)
    np.testing.assert_allclose(m["distance_err_steps"], np.mean(np.abs(d_k - batch["goal_steps"])), rtol=1e-4)
    # the gradient of the distance term moves the distance towards its target
    grads = jax.grad(lambda p: loss_fn(p, batch, None)[1]["distance_loss"])(params)
    stepped = jax.tree.map(lambda p, g: p - 1e-2 * g, params, grads)
    assert float(loss_fn(stepped, batch, None)[1]["distance_loss"]) < float(m["distance_loss"])
    no_steps = {k: v for k, v in batch.items() if k != "goal_steps"}
    with pytest.raises(ValueError, match="goal_steps"):
        loss_fn(params, no_steps, None)
    bad = cfg.copy_and_resolve_references()
    bad.distance_weight = -1.0
    with pytest.raises(ValueError, match="distance_weight"):
        make_policy_loss(policy, bad)
    bad.distance_weight, bad.distance_per_step = 1.0, 0.0
    with pytest.raises(ValueError, match="distance_per_step"):
        make_policy_loss(policy, bad)


def test_self_distance_loss_pulls_the_reach_floor_at_the_goal_to_zero(idm):
    """loss.self_distance_weight: Huber of D(e_cur(O), e_goal(O)) / distance_per_step onto 0, alone;
    a gradient step lowers it; off by default; refused for BC and for bad weights."""
    config, policy, params, data = idm
    batch = dict(data.batch_at(3))
    cfg = config.loss.copy_and_resolve_references()
    base_loss, base_m = make_policy_loss(policy, cfg)(params, batch, None)
    assert "self_distance" not in base_m
    cfg.self_distance_weight, cfg.distance_per_step = 2.0, 0.02
    loss_fn = make_policy_loss(policy, cfg)
    loss, m = loss_fn(params, batch, None)
    out = policy.apply(params, batch)
    floor = np.asarray(cosine_distance(out["e_cur"], out["e_goal_self"])) / 0.02
    assert floor.mean() > 0  # the two queries disagree at initialisation
    np.testing.assert_allclose(m["self_distance"], floor.mean(), rtol=1e-4)
    np.testing.assert_allclose(loss, base_loss + 2.0 * np.mean(_huber(floor)), rtol=1e-4)
    grads = jax.grad(lambda p: loss_fn(p, batch, None)[1]["self_distance"])(params)
    stepped = jax.tree.map(lambda p, g: p - 1e-2 * g, params, grads)
    assert float(loss_fn(stepped, batch, None)[1]["self_distance"]) < float(m["self_distance"])
    bad = cfg.copy_and_resolve_references()
    bad.self_distance_weight = float("nan")
    with pytest.raises(ValueError, match="self_distance_weight"):
        make_policy_loss(policy, bad)
    bc_cfg = get_config("tiny")
    bc_cfg.model.kind = "bc"
    with pytest.raises(ValueError, match="self_distance_weight > 0 needs the IDM"):
        make_policy_loss(build_policy(bc_cfg), cfg)


def _probe_policy(idm, switch: str, weight: float):
    """(config, policy, params, batch, batch size) for the tiny IDM with model.<switch> on and
    loss.<switch>_weight = weight, on the idm fixture's step-2 batch."""
    config = get_config("tiny")
    config.model[switch] = True
    config.loss[f"{switch}_weight"] = weight
    policy = build_policy(config)
    params = policy.init(jax.random.PRNGKey(1))
    batch = dict(idm[3].batch_at(2))
    return config, policy, params, batch, batch["action"].shape[0]


def test_gripper_probe_loss_matches_its_definition_and_needs_its_switches(idm):
    config, policy, params, batch, b = _probe_policy(idm, "gripper_probe", 0.5)
    batch["gripper_open_cur"] = np.linspace(0, 1, b, dtype=np.float32)
    batch["gripper_open_goal"] = np.linspace(1, 0, b, dtype=np.float32)
    loss_fn = make_policy_loss(policy, config.loss)
    loss, m = loss_fn(params, batch, None)
    out = policy.apply(params, batch)
    assert out["gripper_open_cur_pred"].shape == (b,) and out["gripper_open_goal_pred"].shape == (b,)
    expect = (np.mean((np.asarray(out["gripper_open_cur_pred"]) - batch["gripper_open_cur"]) ** 2)
              + np.mean((np.asarray(out["gripper_open_goal_pred"]) - batch["gripper_open_goal"]) ** 2))
    np.testing.assert_allclose(m["probe_loss"], expect, rtol=1e-5)
    off = config.loss.copy_and_resolve_references()
    off.gripper_probe_weight = 0.0
    base, base_m = make_policy_loss(policy, off)(params, batch, None)
    assert "probe_loss" not in base_m
    np.testing.assert_allclose(loss, base + 0.5 * expect, rtol=1e-5)
    # the probes' gradient reaches the shared encoder (that is the point of the target)
    grads = jax.grad(lambda p: loss_fn(p, batch, None)[1]["probe_loss"])(params)
    enc = jax.tree_util.tree_leaves(grads["params"]["encoder"])
    assert max(float(jnp.max(jnp.abs(g))) for g in enc) > 0
    # the old architecture (no probes) loads unchanged; bad switches fail clearly
    assert "probe_cur" not in idm[2]["params"]
    with pytest.raises(ValueError, match="gripper_open_cur"):
        loss_fn(params, {k: v for k, v in batch.items() if not k.startswith("gripper_open")}, None)
    with pytest.raises(ValueError, match="model.gripper_probe"):
        make_policy_loss(idm[1], config.loss)
    bad = config.loss.copy_and_resolve_references()
    bad.gripper_probe_weight = float("nan")
    with pytest.raises(ValueError, match="gripper_probe_weight"):
        make_policy_loss(policy, bad)
    bc_config = get_config("tiny")
    bc_config.model.kind, bc_config.model.gripper_probe = "bc", True
    with pytest.raises(ValueError, match="gripper_probe needs the IDM"):
        build_policy(bc_config)


def test_pose_probe_loss_matches_its_definition_and_needs_its_switches(idm):
    config, policy, params, batch, b = _probe_policy(idm, "pose_probe", 0.25)
    rng = np.random.default_rng(0)
    batch["tool_pose_cur"] = rng.normal(size=(b, 6)).astype(np.float32)
    batch["tool_pose_goal"] = rng.normal(size=(b, 6)).astype(np.float32)
    loss_fn = make_policy_loss(policy, config.loss)
    loss, m = loss_fn(params, batch, None)
    out = policy.apply(params, batch)
    assert out["tool_pose_cur_pred"].shape == (b, 6) and out["tool_pose_goal_pred"].shape == (b, 6)
    err_goal = np.asarray(out["tool_pose_goal_pred"]) - batch["tool_pose_goal"]
    expect = np.mean((np.asarray(out["tool_pose_cur_pred"]) - batch["tool_pose_cur"]) ** 2) + np.mean(err_goal ** 2)
    np.testing.assert_allclose(m["pose_probe_loss"], expect, rtol=1e-5)
    np.testing.assert_allclose(m["pose_probe_yaw_mae"], np.mean(np.abs(err_goal[:, 3])) * 0.5, rtol=1e-5)
    off = config.loss.copy_and_resolve_references()
    off.pose_probe_weight = 0.0
    base, base_m = make_policy_loss(policy, off)(params, batch, None)
    assert "pose_probe_loss" not in base_m
    np.testing.assert_allclose(loss, base + 0.25 * expect, rtol=1e-5)
    grads = jax.grad(lambda p: loss_fn(p, batch, None)[1]["pose_probe_loss"])(params)
    enc = jax.tree_util.tree_leaves(grads["params"]["encoder"])
    assert max(float(jnp.max(jnp.abs(g))) for g in enc) > 0
    # one read-out serves both queries
    assert set(params["params"]["pose_readout"]) == {"kernel", "bias"}
    np.testing.assert_allclose(out["tool_pose_goal_pred"] - out["tool_pose_cur_pred"],
                               (out["e_goal"] - out["e_cur"]) @ params["params"]["pose_readout"]["kernel"],
                               rtol=1e-4, atol=1e-5)
    assert "pose_readout" not in idm[2]["params"]
    with pytest.raises(ValueError, match="tool_pose_cur"):
        loss_fn(params, {k: v for k, v in batch.items() if not k.startswith("tool_pose")}, None)
    with pytest.raises(ValueError, match="model.pose_probe"):
        make_policy_loss(idm[1], config.loss)
    bad = config.loss.copy_and_resolve_references()
    bad.pose_probe_weight = -1.0
    with pytest.raises(ValueError, match="pose_probe_weight"):
        make_policy_loss(policy, bad)
    bc_config = get_config("tiny")
    bc_config.model.kind, bc_config.model.pose_probe = "bc", True
    with pytest.raises(ValueError, match="pose_probe needs the IDM"):
        build_policy(bc_config)


def test_hold_probe_loss_matches_its_definition_and_needs_its_switches(idm):
    config, policy, params, batch, b = _probe_policy(idm, "hold_probe", 0.5)
    batch["holding_cur"] = (np.arange(b) % 2).astype(np.float32)
    batch["holding_goal"] = (np.arange(b) % 3 == 0).astype(np.float32)
    loss_fn = make_policy_loss(policy, config.loss)
    loss, m = loss_fn(params, batch, None)
    out = policy.apply(params, batch)
    bce = lambda z, y: np.mean(np.logaddexp(0.0, z) - y * z)  # sigmoid BCE with logits
    expect = bce(np.asarray(out["holding_cur_logit"]), batch["holding_cur"]) + \
        bce(np.asarray(out["holding_goal_logit"]), batch["holding_goal"])
    np.testing.assert_allclose(m["hold_probe_loss"], expect, rtol=1e-5)
    off = config.loss.copy_and_resolve_references()
    off.hold_probe_weight = 0.0
    base, base_m = make_policy_loss(policy, off)(params, batch, None)
    assert "hold_probe_loss" not in base_m
    np.testing.assert_allclose(loss, base + 0.5 * expect, rtol=1e-5)
    assert set(params["params"]["hold_readout"]) == {"kernel", "bias"}  # one read-out, both queries
    with pytest.raises(ValueError, match="holding_cur"):
        loss_fn(params, {k: v for k, v in batch.items() if not k.startswith("holding")}, None)
    with pytest.raises(ValueError, match="model.hold_probe"):
        make_policy_loss(idm[1], config.loss)
    bc_config = get_config("tiny")
    bc_config.model.kind, bc_config.model.hold_probe = "bc", True
    with pytest.raises(ValueError, match="hold_probe needs the IDM"):
        build_policy(bc_config)


def test_holding_target_needs_a_close_command_and_fingers_on_an_object():
    from clover_jax.data.loaders import holding_target
    from clover_jax.envs.layout import GRIPPER_ACTION, GRIPPER_WIDTH, ROBOT_OBS_DIM

    ro = np.zeros((4, ROBOT_OBS_DIM), np.float32)
    ro[:, GRIPPER_ACTION] = [-1, -1, 1, 1]  # close, close, open, open
    ro[:, GRIPPER_WIDTH] = [0.047, 0.003, 0.047, 0.08]  # on a block, on nothing, opening, open
    np.testing.assert_array_equal(holding_target(ro), [1, 0, 0, 0])


def test_gripper_state_input_makes_only_the_gripper_read_the_current_embedding():
    config = get_config("tiny")
    config.model.gripper_state_input = True
    policy = build_policy(config)
    params = policy.init(jax.random.PRNGKey(3))
    e = config.model.embed_dim
    assert params["params"]["heads"]["gripper_fc0"]["kernel"].shape[0] == 2 * e
    assert params["params"]["heads"]["action_fc0"]["kernel"].shape[0] == e
    rng = np.random.default_rng(0)
    e_cur = jnp.asarray(rng.normal(size=(3, e)), jnp.float32)
    err = jnp.asarray(rng.normal(size=(3, e)), jnp.float32)
    shift = jnp.asarray(rng.normal(size=(1, e)), jnp.float32)
    a = policy.module.apply(params, e_cur, e_cur + err, method="from_embeddings")
    b_ = policy.module.apply(params, e_cur + shift, e_cur + shift + err, method="from_embeddings")
    np.testing.assert_allclose(a["action"], b_["action"], rtol=1e-5, atol=1e-6)  # same error, same arm action
    assert float(jnp.max(jnp.abs(a["gripper_logit"] - b_["gripper_logit"]))) > 1e-4  # the gripper sees the state
    bc_config = get_config("tiny")
    bc_config.model.kind, bc_config.model.gripper_state_input = "bc", True
    with pytest.raises(ValueError, match="gripper_state_input needs the IDM"):
        build_policy(bc_config)


def test_gripper_opening_input_reaches_only_the_gripper_head_and_is_required():
    from clover_jax.data.loaders import gripper_opening
    from clover_jax.envs.layout import GRIPPER_WIDTH, ROBOT_OBS_DIM

    config = get_config("tiny")
    config.model.gripper_opening_input = True
    policy = build_policy(config)
    assert policy.reads_opening
    params = policy.init(jax.random.PRNGKey(4))
    e = config.model.embed_dim
    assert params["params"]["heads"]["gripper_fc0"]["kernel"].shape[0] == e + 1
    assert params["params"]["heads"]["action_fc0"]["kernel"].shape[0] == e
    rng = np.random.default_rng(1)
    e_cur = jnp.asarray(rng.normal(size=(3, e)), jnp.float32)
    e_goal = jnp.asarray(rng.normal(size=(3, e)), jnp.float32)
    shut = policy.module.apply(params, e_cur, e_goal, None, jnp.zeros(3), method="from_embeddings")
    wide = policy.module.apply(params, e_cur, e_goal, None, jnp.ones(3), method="from_embeddings")
    np.testing.assert_allclose(shut["action"], wide["action"], rtol=1e-6, atol=1e-7)
    assert float(jnp.min(jnp.abs(shut["gripper_logit"] - wide["gripper_logit"]))) > 1e-5
    # the controller's path (embeddings) equals the full forward pass with the batch key
    s = config.model.image_size
    frames = {k: jnp.asarray(rng.normal(size=(3, s, s, c)), jnp.float32)
              for k, c in (("rgb_cur", 3), ("depth_cur", 1), ("rgb_goal", 3), ("depth_goal", 1))}
    ro = np.zeros((3, ROBOT_OBS_DIM), np.float32)
    ro[:, GRIPPER_WIDTH] = [0.0, 0.047, 0.2]  # shut, on a block, beyond the maximum (clipped to 1)
    opening = gripper_opening(jnp.asarray(ro))
    np.testing.assert_allclose(opening, gripper_opening(ro), rtol=1e-6)
    np.testing.assert_allclose(opening, [0.0, 0.5875, 1.0], rtol=1e-5)
    out = policy.apply(params, {**frames, "gripper_open_cur": opening})
    direct = policy.predict_action_from_embeddings(params, out["e_cur"], out["e_goal"], opening=opening)
    np.testing.assert_allclose(direct, policy.predict_action(params, {**frames, "gripper_open_cur": opening}),
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="needs gripper_open_cur"):
        policy.apply(params, frames)
    with pytest.raises(ValueError, match="pass opening"):
        policy.predict_action_from_embeddings(params, out["e_cur"], out["e_goal"])
    with pytest.raises(ValueError, match="opening must have shape"):
        policy.predict_action_from_embeddings(params, out["e_cur"], out["e_goal"], opening=jnp.ones(4))
    bc_config = get_config("tiny")
    bc_config.model.kind, bc_config.model.gripper_opening_input = "bc", True
    with pytest.raises(ValueError, match="gripper_opening_input needs the IDM"):
        build_policy(bc_config)


@pytest.fixture(scope="module")
def motion_idm():
    config = get_config("tiny")
    config.model.motion_offset = 2
    policy = build_policy(config)
    data = SyntheticMovingSquares(config.model.image_size, config.train.batch_size, seed=0)
    return config, policy, policy.init(jax.random.PRNGKey(0)), data


def test_motion_idm_reads_the_earlier_frame_and_its_embedding_path_matches(motion_idm):
    config, policy, params, data = motion_idm
    batch = data.batch_at(0)
    out = jax.jit(policy.apply)(params, batch)
    assert policy.motion_offset == 2 and out["e_prev"].shape == out["e_cur"].shape
    # the earlier frame changes the action: the heads read e_cur - e_prev
    still = jax.jit(policy.apply)(params, dict(batch, rgb_prev=batch["rgb_cur"], depth_prev=batch["depth_cur"]))
    assert not np.allclose(out["action"], still["action"], atol=1e-4)
    embed = jax.jit(policy.embed, static_argnums=3)
    e_prev = embed(params, batch["rgb_prev"], batch["depth_prev"], "cur")
    np.testing.assert_allclose(e_prev, out["e_prev"], atol=1e-5)
    a_emb = policy.predict_action_from_embeddings(params, out["e_cur"], out["e_goal"], 0.4, e_prev=e_prev)
    np.testing.assert_allclose(a_emb[:, :6], out["action"], atol=1e-5)
    with pytest.raises(ValueError, match="e_prev, that frame's 'cur' embedding, is needed"):
        policy.predict_action_from_embeddings(params, out["e_cur"], out["e_goal"], 0.4)
    no_prev = {k: v for k, v in batch.items() if not k.endswith("_prev")}
    with pytest.raises(ValueError, match="the batch needs rgb_prev and depth_prev"):
        policy.apply(params, no_prev)
    with pytest.raises(ValueError, match=r"rgb_prev must have shape \[B, 16, 16, 3\]"):
        policy.apply(params, dict(batch, rgb_prev=batch["rgb_prev"][:, :8]))


def test_motion_offset_is_checked_and_idm_only():
    config = get_config("tiny")
    config.model.motion_offset = -1
    with pytest.raises(ValueError, match="motion_offset must be an integer >= 0"):
        build_policy(config)
    for bad in (1.5, True, "2"):  # the ConfigDict refuses other types; the check covers other callers
        with pytest.raises(ValueError, match="motion_offset must be an integer >= 0"):
            check_motion_offset(bad)
    config = get_config("tiny")
    config.model.update(kind="bc", motion_offset=1)
    with pytest.raises(ValueError, match="motion_offset needs the IDM"):
        build_policy(config)

