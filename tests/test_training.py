"""Shared training machinery: schedule, EMA, checkpoint/resume across processes, mesh, errors."""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from clover_jax.configs.policy import get_config
from clover_jax.models.policy import Policy, build_policy, cosine_distance
from clover_jax.training.checkpoint import (CheckpointMismatchError, Checkpointer, export_model,
                                            load_model_from_checkpoint, read_meta)
from clover_jax.training.train_state import create_train_state, ema_update, make_optimizer, make_schedule
from experiments.train_policy import BUILDER, run

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
CACHE = os.path.abspath(os.environ.get("CLOVER_JAX_CACHE", os.path.join(ROOT, ".jax_cache")))


def _config():
    c = get_config("tiny")
    c.train.update(dict(num_steps=16, steps_per_call=4, log_every=4, ckpt_every=8, eval_every=8))
    return c


def _subprocess(args, devices=1):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=CACHE,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1")
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    res = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def _train_log(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [r for r in map(json.loads, f) if r["split"] == "train"]


def _restore(workdir, step):
    config = _config()
    policy = build_policy(config)
    tx, _ = make_optimizer(config.optim, config.train.num_steps)
    template = create_train_state(policy.init(jax.random.PRNGKey(0)), tx, jax.random.PRNGKey(0))
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), config, builder=BUILDER)
    state = ckpt.restore(template, step)
    ckpt.close()
    return jax.device_get(state)


def _assert_trees_equal(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run A: 8 steps then stops (as if killed after its checkpoint); a NEW process resumes it to 16.
    Run B: 16 steps uninterrupted. Both in the tiny preset."""
    base = tmp_path_factory.mktemp("policy_runs")
    a, b = str(base / "a"), str(base / "b")
    config = _config()
    state_a8, _ = run(config, a, stop_at_step=8, progress=False)
    state_a8 = jax.device_get(state_a8)
    resumed = _subprocess(["-m", "experiments.train_policy", "--preset", "tiny", "--workdir", a, "--no_progress",
                           "--config.train.num_steps=16", "--config.train.steps_per_call=4",
                           "--config.train.log_every=4", "--config.train.ckpt_every=8", "--config.train.eval_every=8"])
    state_b16, eval_b = run(_config(), b, progress=False)
    return dict(a=a, b=b, state_a8=state_a8, state_b16=jax.device_get(state_b16), eval_b=eval_b,
                resumed_stderr=resumed.stderr)


def test_schedule_warmup_and_step_decay():
    c = get_config("tiny").optim
    c.update(dict(lr=1.0, warmup_steps=4, decay_at=0.7, decay_factor=0.1))
    sched = make_schedule(c, num_steps=100)
    lrs = np.array([float(sched(s)) for s in (0, 1, 3, 10, 69, 70, 99)])
    np.testing.assert_allclose(lrs, [0.25, 0.5, 1.0, 1.0, 1.0, 0.1, 0.1], rtol=1e-6)


def test_gradient_clipping_is_global_norm():
    c = get_config("tiny").optim
    c.update(dict(grad_clip=1.0, weight_decay=0.0))
    tx, _ = make_optimizer(c, 10)
    params = {"w": jnp.zeros(4)}
    state = tx.init(params)
    g_big = {"w": jnp.full(4, 100.0)}
    u1, _ = tx.update(g_big, state, params)
    u2, _ = tx.update({"w": g_big["w"] / optax.tree.norm(g_big)}, state, params)  # pre-clipped to norm 1
    np.testing.assert_allclose(u1["w"], u2["w"], rtol=1e-6)


def test_ema_update_as_specified():
    ema, p = {"w": jnp.array([1.0])}, {"w": jnp.array([0.0])}
    # every=2: steps 1 and 3 leave the EMA unchanged; step 2 is EMA update m=1 -> d=min(0.99, 2/11)
    assert float(ema_update(ema, p, 1, 0.99, every=2)["w"][0]) == 1.0
    np.testing.assert_allclose(ema_update(ema, p, 2, 0.99, every=2)["w"], [2 / 11], rtol=1e-6)
    assert float(ema_update(ema, p, 3, 0.99, every=2)["w"][0]) == 1.0
    # late in training the warm-up no longer binds: d = decay
    np.testing.assert_allclose(ema_update(ema, p, 10_000, 0.99, every=2)["w"], [0.99], rtol=1e-6)
    np.testing.assert_allclose(ema_update(ema, p, 1, 0.9, every=1, warmup=False)["w"], [0.9], rtol=1e-6)


def test_ema_in_train_step(runs):
    # after 16 steps with decay 0.9 and warm-up, EMA params differ from params but stay close
    s = runs["state_b16"]
    diffs = [float(np.max(np.abs(np.asarray(e) - np.asarray(p))))
             for e, p in zip(jax.tree.leaves(s.ema_params), jax.tree.leaves(s.params))]
    assert max(diffs) > 0 and max(diffs) < 0.1


def test_restore_gives_identical_state(runs):
    restored = _restore(runs["a"], 8)
    assert int(restored.step) == 8
    _assert_trees_equal(restored, runs["state_a8"])  # params, opt state, EMA, step, rng


def test_restored_state_reuses_the_fresh_state_executable(runs):
    """A resumed run must not compile its steps again: restored leaves are placed like a fresh
    single-device state's (uncommitted), which jit keys its executables on."""
    config = _config()
    policy = build_policy(config)
    tx, _ = make_optimizer(config.optim, config.train.num_steps)
    fresh = create_train_state(policy.init(jax.random.PRNGKey(0)), tx, jax.random.PRNGKey(0))
    ckpt = Checkpointer(os.path.join(runs["a"], "checkpoints"), config, builder=BUILDER)
    restored = ckpt.restore(fresh, 8)
    ckpt.close()
    _, loaded, _ = load_model_from_checkpoint(os.path.join(runs["a"], "checkpoints"), step=8)
    touch = jax.jit(lambda t: jax.tree.map(lambda x: x + 1 if jnp.issubdtype(x.dtype, jnp.floating) else x, t))
    touch(fresh)
    touch(restored)
    touch(touch(fresh))
    assert touch._cache_size() == 1
    touch(loaded)
    touch(fresh.ema_params)
    assert touch._cache_size() == 2  # one for the state, one for a params tree


def test_resumed_in_new_process_matches_uninterrupted(runs):
    assert "resumed from step 8" in runs["resumed_stderr"]
    a16 = _restore(runs["a"], 16)
    b16 = _restore(runs["b"], 16)
    _assert_trees_equal(a16, b16)
    _assert_trees_equal(b16, runs["state_b16"])
    la, lb = _train_log(runs["a"]), _train_log(runs["b"])
    assert [r["step"] for r in la] == [4, 8, 12, 16] and [r["step"] for r in lb] == [4, 8, 12, 16]
    np.testing.assert_array_equal([r["loss"] for r in la], [r["loss"] for r in lb])


def test_run_outputs_are_self_describing(runs):
    b = runs["b"]
    assert os.listdir(os.path.join(b, "tb"))  # TensorBoard event file
    meta = read_meta(os.path.join(b, "checkpoints"))
    assert meta["step"] == 16 and meta["builder"] == BUILDER
    assert meta["config"]["model"]["rgb_dim"] == 32 and meta["dataset_stats"]["source"] == "synthetic_moving_squares"
    assert set(runs["eval_b"]) >= {"action_mse", "gripper_acc", "ema_action_mse", "ema_gripper_acc"}


def test_load_model_from_checkpoint(runs):
    policy, params, meta = load_model_from_checkpoint(os.path.join(runs["b"], "checkpoints"))
    assert isinstance(policy, Policy) and policy.kind == "idm" and meta["step"] == 16
    _assert_trees_equal(jax.device_get(params), runs["state_b16"].ema_params)
    x = jnp.zeros((2, 16, 16, 3))
    d = jnp.zeros((2, 16, 16, 1))
    e = jax.jit(policy.embed, static_argnums=3)(params, x, d, "goal")
    np.testing.assert_allclose(cosine_distance(e, e), 0.0, atol=1e-6)
    _, _, meta8 = load_model_from_checkpoint(os.path.join(runs["b"], "checkpoints"), step=8)
    assert meta8["step"] == 8
    with pytest.raises(FileNotFoundError, match=r"no checkpoint of step 5 .* holds steps \[8, 16\]"):
        load_model_from_checkpoint(os.path.join(runs["b"], "checkpoints"), step=5)


def test_exported_model_is_self_describing_and_smaller(runs, tmp_path):
    src = os.path.join(runs["b"], "checkpoints")
    dst = str(tmp_path / "export")
    assert export_model(src, dst) == 16
    policy, params, meta = load_model_from_checkpoint(dst)
    assert policy.kind == "idm" and meta["exported"] and meta["dataset_stats"] == read_meta(src)["dataset_stats"]
    _assert_trees_equal(jax.device_get(params), runs["state_b16"].ema_params)

    def size(d):
        return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(d) for f in fs)

    assert size(dst) < 0.5 * size(os.path.join(src, "16"))
    with pytest.raises(ValueError, match="only the EMA parameters"):
        load_model_from_checkpoint(dst, use_ema=False)
    with pytest.raises(FileExistsError, match="not empty"):
        export_model(src, dst)


def test_mismatched_checkpoint_is_a_clear_error(runs):
    config = _config()
    config.model.rgb_dim = 64
    policy = build_policy(config)
    tx, _ = make_optimizer(config.optim, 16)
    template = jax.eval_shape(lambda: create_train_state(policy.init(jax.random.PRNGKey(0)), tx, jax.random.PRNGKey(0)))
    ckpt = Checkpointer(os.path.join(runs["b"], "checkpoints"), config, builder=BUILDER)
    with pytest.raises(CheckpointMismatchError, match=r"model\.rgb_dim: checkpoint 32 vs this run 64"):
        ckpt.restore(template)
    ckpt.close()


def test_policy_warm_start_takes_the_ema_params_and_tolerates_a_later_switch_left_off(runs, tmp_path):
    """init_from: the new run starts from run B's EMA parameters with a fresh optimizer; a model
    switch absent from an older checkpoint matches while it is off here, and is refused when on."""
    from clover_jax.training.checkpoint import read_meta, warm_start_params

    src = os.path.join(runs["b"], "checkpoints")
    meta = read_meta(src)
    config = _config()
    policy = build_policy(config)
    template = policy.init(jax.random.PRNGKey(3))
    old = json.loads(json.dumps(meta))
    del old["config"]["model"]["gripper_probe"]  # as written before the switch existed
    from clover_jax.training import checkpoint as ck

    assert ck._architecture_problems(old, ck.config_to_dict(config), BUILDER, template) == []
    on = _config()
    on.model.gripper_probe = True
    assert any("gripper_probe" in p for p in ck._architecture_problems(old, ck.config_to_dict(on), BUILDER, template))
    got = warm_start_params(src, config, BUILDER, template)
    _assert_trees_equal(jax.device_get(got), runs["state_b16"].ema_params)
    ft = _config()
    ft.train.update(dict(num_steps=4, init_from=runs["b"]))
    state, _ = run(ft, str(tmp_path / "ft"), progress=False, tensorboard=False)
    assert int(state.step) == 4


def test_partial_warm_start_and_a_trainable_prefix_refit_only_the_gripper_head(runs, tmp_path):
    """init_partial takes every parameter the checkpoint holds with the same shape (here all but
    the gripper head's first kernel, widened by model.gripper_opening_input); train.trainable then
    updates only the parameters under its prefixes."""
    from clover_jax.training.checkpoint import leaf_name, partial_warm_start_params

    src = os.path.join(runs["b"], "checkpoints")
    config = _config()
    config.model.gripper_opening_input = True
    template = build_policy(config).init(jax.random.PRNGKey(3))
    got, fresh, widened = partial_warm_start_params(src, BUILDER, template)
    assert fresh == [] and widened == ["params/heads/gripper_fc0/kernel"]
    flat_src = dict(jax.tree_util.tree_flatten_with_path(runs["state_b16"].ema_params)[0])
    for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(got))[0]:
        old = flat_src[path]
        if old.shape == leaf.shape:
            np.testing.assert_array_equal(leaf, old)
        else:  # the widened kernel: the stored rows, then a zero row for the opening
            np.testing.assert_array_equal(leaf[:-1], old)
            np.testing.assert_array_equal(leaf[-1], 0.0)
    # so the widened IDM acts exactly as the checkpoint's, whatever the opening
    base = build_policy(_config())
    rng = np.random.default_rng(0)
    e = _config().model.embed_dim
    e_cur, e_goal = (jnp.asarray(rng.normal(size=(2, e)), jnp.float32) for _ in range(2))
    want = base.module.apply(runs["state_b16"].ema_params, e_cur, e_goal, method="from_embeddings")
    have = build_policy(config).module.apply(got, e_cur, e_goal, None, jnp.asarray([0.0, 1.0]),
                                             method="from_embeddings")
    np.testing.assert_allclose(have["gripper_logit"], want["gripper_logit"], rtol=1e-5, atol=1e-6)
    ft = _config()
    ft.model.gripper_opening_input = True
    ft.train.update(dict(num_steps=4, init_from=runs["b"], init_partial=True, trainable="params/heads/gripper"))
    state, _ = run(ft, str(tmp_path / "refit"), progress=False, tensorboard=False)
    start = jax.device_get(got)
    moved = []
    for (path, a), (_, b_) in zip(jax.tree_util.tree_flatten_with_path(start)[0],
                                  jax.tree_util.tree_flatten_with_path(jax.device_get(state.params))[0]):
        name = leaf_name(path)
        if not np.array_equal(a, b_):
            moved.append(name)
    assert moved and all(n.startswith("params/heads/gripper") for n in moved), moved
    for (path, a), (_, e) in zip(jax.tree_util.tree_flatten_with_path(start)[0],
                                 jax.tree_util.tree_flatten_with_path(jax.device_get(state.ema_params))[0]):
        if not leaf_name(path).startswith("params/heads/gripper"):
            np.testing.assert_array_equal(e, a)  # frozen leaves: their EMA is exact too
    bad = _config()
    bad.train.update(dict(num_steps=2, trainable="params/no_such_layer"))
    with pytest.raises(ValueError, match="match no parameter"):
        run(bad, str(tmp_path / "bad"), progress=False, tensorboard=False)
    lone = _config()
    lone.train.update(dict(num_steps=2, init_partial=True))
    with pytest.raises(ValueError, match="init_partial needs train.init_from"):
        run(lone, str(tmp_path / "lone"), progress=False, tensorboard=False)


def test_missing_checkpoint_directory_is_a_clear_error(tmp_path):
    missing = str(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no checkpoint directory at .*nope"):
        load_model_from_checkpoint(missing)
    assert not os.path.exists(missing)


def test_four_device_mesh_matches_one_device(runs, tmp_path):
    workdir = str(tmp_path / "mesh")
    code = ("import jax; assert jax.local_device_count() == 4, jax.devices(); "
            "from experiments.train_policy import main; "
            f"main(['--preset', 'tiny', '--workdir', {workdir!r}, '--no_progress', '--stop_at_step', '8', "
            "'--config.train.num_steps=16', '--config.train.steps_per_call=4', '--config.train.log_every=4', "
            "'--config.train.ckpt_every=8', '--config.train.eval_every=8'])")
    _subprocess(["-c", code], devices=4)
    mesh_log, one_log = _train_log(workdir), _train_log(runs["b"])[:2]
    assert [r["step"] for r in mesh_log] == [4, 8]
    np.testing.assert_allclose([r["loss"] for r in mesh_log], [r["loss"] for r in one_log], rtol=1e-4)
    np.testing.assert_allclose([r["action_mse"] for r in mesh_log], [r["action_mse"] for r in one_log], rtol=1e-4)


def test_compilation_cache_switch(tmp_path, monkeypatch):
    from clover_jax.compile_cache import enable_compilation_cache

    before = jax.config.jax_compilation_cache_dir
    try:
        assert enable_compilation_cache("off") is None and jax.config.jax_compilation_cache_dir == before
        monkeypatch.setenv("CLOVER_JAX_CACHE", str(tmp_path / "c"))
        assert enable_compilation_cache() == str(tmp_path / "c")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
