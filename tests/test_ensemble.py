"""The IDM ensemble (beyond the paper): averaging, its distance, the controller with it, its model folder."""
from __future__ import annotations

import os
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.configs.policy import get_config
from clover_jax.control.closed_loop import FeedbackController
from clover_jax.data.synthetic import SyntheticMovingSquares
from clover_jax.models.ensemble import PolicyEnsemble, export_ensemble, stack_params
from clover_jax.models.policy import BUILDER, build_policy, cosine_distance
from clover_jax.training.checkpoint import (FORMAT, config_to_dict, load_model_from_checkpoint, param_shapes,
                                            write_exported)


@pytest.fixture(scope="module")
def members():
    config = get_config("tiny")
    policy = build_policy(config)
    params = [policy.init(jax.random.PRNGKey(i)) for i in range(2)]
    batch = SyntheticMovingSquares(config.model.image_size, 8, seed=0).batch_at(0)
    return config, policy, params, batch


def test_an_ensemble_of_one_is_its_member(members):
    _, policy, params, batch = members
    ens = PolicyEnsemble(policy, 1)
    p1 = stack_params(params[:1])
    e_cur, e_goal = jax.jit(ens.embed_both)(p1, batch["rgb_cur"], batch["depth_cur"])
    m_cur, m_goal = jax.jit(policy.embed_both)(params[0], batch["rgb_cur"], batch["depth_cur"])
    np.testing.assert_allclose(e_cur, m_cur, atol=1e-6)
    np.testing.assert_allclose(ens.distance(e_cur, e_goal), cosine_distance(m_cur, m_goal), atol=1e-6)
    np.testing.assert_allclose(jax.jit(ens.predict_action)(p1, batch), jax.jit(policy.predict_action)(params[0], batch),
                               atol=1e-5)


def test_the_ensemble_averages_actions_and_gripper_probabilities_and_distances(members):
    _, policy, params, batch = members
    ens = PolicyEnsemble(policy, 2)
    ps = stack_params(params)
    outs = [jax.jit(policy.apply)(p, batch) for p in params]
    got = jax.jit(ens.apply)(ps, batch)
    np.testing.assert_allclose(got["action"], (outs[0]["action"] + outs[1]["action"]) / 2, atol=1e-5)
    p_open = (jax.nn.sigmoid(outs[0]["gripper_logit"]) + jax.nn.sigmoid(outs[1]["gripper_logit"])) / 2
    np.testing.assert_allclose(jax.nn.sigmoid(got["gripper_logit"]), p_open, atol=1e-5)

    # the ensemble's embedding is the members' side by side; its distance is their mean cosine distance
    e_cur, _ = jax.jit(ens.embed_both)(ps, batch["rgb_cur"], batch["depth_cur"])
    e_goal = jax.jit(ens.embed, static_argnums=3)(ps, batch["rgb_goal"], batch["depth_goal"], "goal")
    embed = jax.jit(policy.embed, static_argnums=3)
    mine = [(embed(p, batch["rgb_cur"], batch["depth_cur"], "cur"), embed(p, batch["rgb_goal"], batch["depth_goal"], "goal"))
            for p in params]
    e = mine[0][0].shape[-1]
    assert e_cur.shape == (8, 2 * e)
    np.testing.assert_allclose(e_cur[:, e:], mine[1][0], atol=1e-5)
    want = (cosine_distance(*mine[0]) + cosine_distance(*mine[1])) / 2
    np.testing.assert_allclose(ens.distance(e_cur, e_goal), want, atol=1e-5)
    assert not np.allclose(want, cosine_distance(e_cur, e_goal), atol=1e-4)  # not the cosine of the joined vectors
    from experiments.embedding_distance import cosine_distance_np  # the offline analysis' float64 twin

    np.testing.assert_allclose(cosine_distance_np(np.asarray(e_cur), np.asarray(e_goal), members=2), want, atol=1e-5)

    # acting from embeddings gives the full forward pass's action
    np.testing.assert_allclose(jax.jit(ens.predict_action_from_embeddings)(ps, e_cur, e_goal),
                               jax.jit(ens.predict_action)(ps, batch), atol=1e-4)
    with pytest.raises(ValueError, match="hold 2 members, the ensemble was built for 3"):
        PolicyEnsemble(policy, 3).apply(ps, batch)
    with pytest.raises(ValueError, match="N\\*E columns"):
        ens.distance(e_cur[:, :-1], e_goal[:, :-1])


def test_the_controller_with_an_ensemble_of_copies_acts_as_the_member(members):
    from tests.test_control import NORM, FakePlanner, fake_states

    _, policy, params, _ = members
    st = fake_states(1)
    runs = []
    for pol, p in ((policy, params[0]), (PolicyEnsemble(policy, 2), stack_params([params[0], params[0]]))):
        c = FeedbackController(pol, p, NORM, FakePlanner(), 4, d_s=0.05)
        act = jax.jit(partial(c.act, c.params))
        ls = c.init(c.params, jnp.zeros((3,), jnp.int32), st, jax.random.PRNGKey(3))
        out = []
        for _ in range(4):
            a, ls = act(ls, st)
            out.append((np.asarray(a), np.asarray(ls.distance), np.asarray(ls.index)))
        runs.append(out)
    for (a0, d0, i0), (a1, d1, i1) in zip(*runs):
        np.testing.assert_allclose(a1, a0, atol=1e-5)
        np.testing.assert_allclose(d1, d0, atol=1e-5)
        np.testing.assert_array_equal(i1, i0)


def _member_folder(path, config, params, **stats):
    meta = {"format": FORMAT, "builder": BUILDER, "config": config_to_dict(config),
            "param_shapes": param_shapes(params), "dataset_stats": {"depth_mean": 1.0, "seed": 0, **stats},
            "step": 7, "exported": True}
    write_exported(str(path), jax.device_get(params), meta)
    return str(path)


def test_an_exported_ensemble_rebuilds_from_its_folder_and_refuses_mismatched_members(members, tmp_path):
    config, policy, params, batch = members
    a = _member_folder(tmp_path / "a", config, params[0])
    b = _member_folder(tmp_path / "b", config, params[1], seed=1)  # another loader seed: allowed
    meta = export_ensemble([a, b], str(tmp_path / "ens"))
    assert [m["path"] for m in meta["ensemble_members"]] == [os.path.abspath(a), os.path.abspath(b)]
    ens, ps, meta2 = load_model_from_checkpoint(str(tmp_path / "ens"))
    assert isinstance(ens, PolicyEnsemble) and ens.size == 2 and meta2["dataset_stats"]["seed"] == [0, 1]
    assert meta2["config"]["model"]["image_size"] == config.model.image_size
    np.testing.assert_allclose(jax.jit(ens.predict_action)(ps, batch), jax.jit(PolicyEnsemble(policy, 2).predict_action)(
        stack_params(params), batch), atol=1e-6)

    from clover_jax.models.planner import goal_embedder_from_checkpoint

    with pytest.raises(ValueError, match="takes one IDM"):  # the planner's goal-embedding loss
        goal_embedder_from_checkpoint(str(tmp_path / "ens"), {}, config.model.image_size)

    other = get_config("tiny")
    other.model.head_hidden = (16,)
    c = _member_folder(tmp_path / "c", other, build_policy(other).init(jax.random.PRNGKey(0)))
    with pytest.raises(ValueError, match=r"differs from .* in config.model: \['head_hidden'\]"):
        export_ensemble([a, c], str(tmp_path / "bad1"))
    d = _member_folder(tmp_path / "d", config, params[1], depth_mean=2.0)
    with pytest.raises(ValueError, match=r"trained on other data .* \['depth_mean'\]"):
        export_ensemble([a, d], str(tmp_path / "bad2"))
    with pytest.raises(ValueError, match="at least two members"):
        export_ensemble([a], str(tmp_path / "bad3"))
    with pytest.raises(ValueError, match="members repeat"):
        export_ensemble([a, a], str(tmp_path / "bad4"))
    with pytest.raises(FileExistsError, match="not empty"):
        export_ensemble([a, b], str(tmp_path / "ens"))
    assert not os.path.exists(tmp_path / "bad1")  # refused before anything was written
    # a member written back out is its own model folder again: the same weights and per-run stats
    from clover_jax.models.ensemble import export_member

    export_member(str(tmp_path / "ens"), 1, str(tmp_path / "member1"))
    one, p1, m1 = load_model_from_checkpoint(str(tmp_path / "member1"))
    assert not isinstance(one, PolicyEnsemble) and m1["dataset_stats"]["seed"] == 1
    assert "ensemble_size" not in m1["config"]["model"]
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), p1, params[1])
    with pytest.raises(ValueError, match="outside the ensemble of 2"):
        export_member(str(tmp_path / "ens"), 2, str(tmp_path / "member2"))
    with pytest.raises(ValueError, match="is not an IDM ensemble"):
        export_member(a, 0, str(tmp_path / "member3"))
