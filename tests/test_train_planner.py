"""Planner training end to end on a synthetic RLDS dataset: interrupt, resume, samples, and the
DiffusionPlanner rebuilt from the checkpoint folder alone."""
from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

pytest.importorskip("tensorflow_datasets")

from clover_jax.configs.planner import get_config  # noqa: E402
from clover_jax.control.diffusion_planner import DiffusionPlanner, planner_from_checkpoint, task_sentences  # noqa: E402
from clover_jax.data.loaders import denormalize_planner_frames, normalize_planner_frames  # noqa: E402
from clover_jax.envs import tasks  # noqa: E402
from data_pipelines.rlds_dataset import write_split  # noqa: E402
from data_pipelines.synthetic_episodes import HashEncoder, synthetic_episodes  # noqa: E402
from experiments import train_planner  # noqa: E402

H = W = 16


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("pdata") / "clover_rlds" / "1.0.0")
    for split, n, scene in (("train", 4, "A"), ("validation", 2, "D")):
        write_split(path, split, synthetic_episodes(n, height=H, width=W, num_steps=16, scene=scene), height=H,
                    width=W, episodes_per_shard=2, encoder=HashEncoder(), progress=False)
    return path


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    config = get_config("tiny")
    config.data.path = dataset
    config.train.update(dict(num_steps=6, ckpt_every=3, eval_every=3, log_every=3, sample_every=6))
    workdir = str(tmp_path_factory.mktemp("planner_run"))
    state, _ = train_planner.run(config, workdir, stop_at_step=3, progress=False, tensorboard=False,
                                 encoder=HashEncoder())
    assert int(state.step) == 3
    state, ev = train_planner.run(config, workdir, progress=False, tensorboard=False, encoder=HashEncoder())
    return config, workdir, state, ev


def test_training_resumes_and_writes_samples(trained):
    config, workdir, state, ev = trained
    assert int(state.step) == 6
    assert np.isfinite(ev["loss"]) and np.isfinite(ev["ema_loss"]) and "flow_loss" in ev
    steps = [json.loads(l)["step"] for l in open(os.path.join(workdir, "metrics.jsonl"))]
    assert 3 in steps and 6 in steps
    assert os.path.exists(os.path.join(workdir, "samples", "step_000006.png"))
    assert os.path.exists(os.path.join(workdir, "samples", "step_000006.gif"))


def test_planner_frames_normalisation_round_trip():
    norm = {"depth_lo": 0.7, "depth_hi": 1.9, "depth_far": 2.0}
    r = np.random.default_rng(0)
    rgb = r.integers(0, 256, (3, 4, 4, 3)).astype(np.uint8)
    depth = r.uniform(0.7, 1.9, (3, 4, 4)).astype(np.float32)
    x = normalize_planner_frames(rgb, depth, norm)
    assert x.shape == (3, 4, 4, 4) and x.min() >= -1 and x.max() <= 1
    rgb2, depth2 = denormalize_planner_frames(x, norm)
    np.testing.assert_array_equal(rgb2, rgb)
    np.testing.assert_allclose(depth2, depth, atol=1e-5)
    # beyond the far plane: clipped to the range's end
    _, far = denormalize_planner_frames(normalize_planner_frames(rgb, np.full((3, 4, 4), 90.0, np.float32), norm), norm)
    np.testing.assert_allclose(far, 1.9, atol=1e-5)


def test_diffusion_planner_from_checkpoint(trained):
    config, workdir, _, _ = trained
    planner = planner_from_checkpoint(workdir, encoder=HashEncoder(), loop="scan")
    assert planner.num_frames == config.model.num_frames and planner.image_size == H
    b = 3
    r = np.random.default_rng(1)
    rgb = r.integers(0, 256, (b, H, W, 3)).astype(np.uint8)
    depth = r.uniform(0.8, 1.8, (b, H, W)).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    plan = jax.jit(planner.plan_from_frames)(planner.params, np.array([0, 5, 33], np.int32), rgb, depth, keys)
    k = config.model.num_frames
    assert plan["rgb"].shape == (b, k, H, W, 3) and plan["rgb"].dtype == np.uint8
    assert plan["depth"].shape == (b, k, H, W) and plan["depth"].dtype == np.float32
    assert np.all(np.isfinite(np.asarray(plan["depth"])))
    # bad input: clear errors before anything compiles
    with pytest.raises(ValueError, match="unknown task id"):
        planner.plan_from_frames(planner.params, np.array([34]), rgb[:1], depth[:1], keys[:1])
    with pytest.raises(ValueError, match="image size"):
        planner.plan_from_frames(planner.params, np.array([0]), rgb[:1, :8, :8], depth[:1, :8, :8], keys[:1])
    with pytest.raises(ValueError, match="guidance"):
        DiffusionPlanner(planner.planner, planner.params, planner.norm, guidance=-1.0, encoder=HashEncoder())
    with pytest.raises(ValueError, match="num_steps"):
        DiffusionPlanner(planner.planner, planner.params, planner.norm, num_steps=10_000, encoder=HashEncoder())
    with pytest.raises(ValueError, match="chunk"):
        DiffusionPlanner(planner.planner, planner.params, planner.norm, chunk=-2, encoder=HashEncoder())
    with pytest.raises(ValueError, match="empty"):
        DiffusionPlanner(planner.planner, planner.params, planner.norm, encoder=HashEncoder(),
                         sentences=[""] + task_sentences()[1:])
    with pytest.raises(ValueError, match="unknown task"):
        task_sentences(overrides={"fly_away": "go"})


class _WideEncoder:
    def encode(self, sentences):
        n = len(sentences)
        return {"tokens": np.zeros((n, 4, 100), np.float32), "mask": np.ones((n, 4), bool),
                "pooled": np.zeros((n, 100), np.float32)}


def test_text_embedding_of_wrong_width_is_refused(trained):
    _, workdir, _, _ = trained
    with pytest.raises(ValueError, match="text embeddings must be"):
        planner_from_checkpoint(workdir, encoder=_WideEncoder())
    assert len(task_sentences()) == len(tasks.TASK_NAMES)


def test_warm_start_takes_the_source_ema_params_and_refuses_another_architecture(trained, dataset, tmp_path):
    from clover_jax.models.planner import build_planner
    from clover_jax.training.checkpoint import CheckpointMismatchError, load_model_from_checkpoint, warm_start_params

    config, workdir, state, _ = trained
    src = os.path.join(workdir, "checkpoints")
    planner = build_planner(config)
    template = planner.init(jax.random.PRNGKey(5))
    got = warm_start_params(workdir, config, train_planner.BUILDER, template)
    _, ema, _ = load_model_from_checkpoint(src)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ema)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = config.copy_and_resolve_references()
    other.model.channels = tuple(2 * c for c in config.model.channels)
    with pytest.raises(CheckpointMismatchError, match="channels"):
        warm_start_params(workdir, other, train_planner.BUILDER,  # shapes are all it compares: no compile
                          jax.eval_shape(build_planner(other).init, jax.random.PRNGKey(0)))
    with pytest.raises(FileNotFoundError):
        warm_start_params(str(tmp_path / "nothing"), config, train_planner.BUILDER, template)
    # a fine-tuning run starts at step 0 from those parameters and trains on; the schedule (num_steps)
    # stays the fixture's, so its compiled train step comes from the persistent cache
    ft = config.copy_and_resolve_references()
    ft.train.update(dict(ckpt_every=1, eval_every=1, sample_every=0, init_from=workdir))
    st, ev = train_planner.run(ft, str(tmp_path / "ft"), stop_at_step=1, progress=False, tensorboard=False,
                               encoder=HashEncoder())
    assert int(st.step) == 1 and np.isfinite(ev["loss"])


def test_a_hinted_planner_gets_its_hint_from_the_training_data_everywhere(trained, dataset, tmp_path):
    """model.hint (beyond the paper): train_planner's loaders carry the retrieval hint (the train
    split's with the clip's own segment left out); a hinted checkpoint is refused without the
    dataset it was trained on, and with it plans from frames; a retrieval table for an unhinted
    planner is refused."""
    import warnings

    from clover_jax.models.planner import build_planner
    from clover_jax.training.checkpoint import config_to_dict, param_shapes, read_meta, write_exported

    config, workdir, _, _ = trained
    hc = get_config("tiny")
    hc.data.path = dataset
    hc.model.hint = True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the synthetic data lacks most tasks
        table = train_planner.load_clip_table(hc, "train")
        retrieval = train_planner.make_retrieval_hints(hc, table)
    with pytest.raises(ValueError, match="retrieval hints"):
        train_planner.make_clip_loader(hc, "train", HashEncoder(), table=table)
    for split in ("train", "validation"):
        batch = train_planner.make_clip_loader(hc, split, HashEncoder(), table=table if split == "train" else None,
                                               retrieval=retrieval).batch_at(0)
        assert batch["hint_rgbd"].shape == batch["frames_rgbd"].shape
        assert np.isfinite(batch["hint_rgbd"]).all()
    meta = read_meta(os.path.join(workdir, "checkpoints"))
    hinted = build_planner(hc)
    params = hinted.init(jax.random.PRNGKey(0))
    dst = str(tmp_path / "hinted")
    write_exported(dst, params, {**meta, "config": config_to_dict(hc), "param_shapes": param_shapes(params)})
    with pytest.raises(ValueError, match="retrieval_data"):
        planner_from_checkpoint(dst, encoder=HashEncoder())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        planner = planner_from_checkpoint(dst, retrieval_data=dataset, encoder=HashEncoder(), loop="scan")
    assert set(planner.params) == {"net", "retrieval"}
    b = 2
    r = np.random.default_rng(2)
    rgb = r.integers(0, 256, (b, H, W, 3)).astype(np.uint8)
    depth = r.uniform(0.8, 1.8, (b, H, W)).astype(np.float32)
    tids = np.array([tasks.task_index(table.seg_task[0]), 33], np.int32)
    plan = jax.jit(planner.plan_from_frames)(planner.params, tids, rgb, depth, jax.random.split(jax.random.PRNGKey(1), b))
    assert plan["rgb"].shape == (b, hc.model.num_frames, H, W, 3) and np.isfinite(np.asarray(plan["depth"])).all()
    plain = planner_from_checkpoint(workdir, encoder=HashEncoder())
    with pytest.raises(ValueError, match="trained with a retrieval hint"):
        DiffusionPlanner(plain.planner, plain.params, plain.norm, encoder=HashEncoder(), retrieval=retrieval)
    with pytest.raises(ValueError, match="needs the retrieval"):
        DiffusionPlanner(planner.planner, planner.params["net"], planner.norm, encoder=HashEncoder())


def test_a_planner_sampled_from_the_retrieved_change(trained, dataset):
    """planner.init_strength < 1 (beyond the paper): any residual planner's sampler starts from the
    retrieved change of its training data, so it needs that dataset; the plan differs from the
    plain sampler's for the same keys; bad strengths and step counts above the start time are
    refused before anything compiles."""
    import warnings

    import jax.numpy as jnp

    config, workdir, _, _ = trained
    with pytest.raises(ValueError, match="init_strength < 1"):
        planner_from_checkpoint(workdir, encoder=HashEncoder(), init_strength=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the synthetic data lacks most tasks
        planner = planner_from_checkpoint(workdir, retrieval_data=dataset, encoder=HashEncoder(), loop="scan",
                                          num_steps=2, init_strength=0.5, change_threshold=0.1)
    plain = planner_from_checkpoint(workdir, encoder=HashEncoder(), loop="scan", num_steps=2)
    assert set(planner.params) == {"net", "retrieval"} and planner.uses_init and not plain.uses_init
    assert planner.retrieval.norm == planner.norm  # the table is normalised in the planner's own units
    b = 2
    r = np.random.default_rng(3)
    rgb = r.integers(0, 256, (b, H, W, 3)).astype(np.uint8)
    depth = r.uniform(0.8, 1.8, (b, H, W)).astype(np.float32)
    tids = np.repeat(np.asarray(planner.retrieval.params["task"][:1], np.int32), b)  # a task the table holds
    keys = jax.random.split(jax.random.PRNGKey(4), b)
    got = jax.jit(planner.plan_from_frames)(planner.params, tids, rgb, depth, keys)
    assert got["rgb"].shape == (b, config.model.num_frames, H, W, 3) and np.isfinite(np.asarray(got["depth"])).all()
    # what reaches the sampler: the retrieved change as its init (no hint: this planner has none)
    seen = {}

    def spy(*args, **kwargs):
        seen.update(kwargs, cond=args[2])
        return jnp.zeros((b, config.model.num_frames, H, W, 4))

    planner.planner.sample, real = spy, planner.planner.sample
    try:
        planner.plan_from_frames(planner.params, tids, rgb, depth, keys)
    finally:
        planner.planner.sample = real
    want = planner.retrieval.change(planner.params["retrieval"], jnp.asarray(tids), seen["cond"])
    np.testing.assert_allclose(np.asarray(seen["init"]), np.asarray(want), atol=1e-6)
    assert seen["init_strength"] == 0.5 and seen["hint"] is None and float(jnp.abs(want).max()) > 0
    assert seen["change_threshold"] == 0.1 and plain.change_threshold == 0.0
    # fitting_first_steps: the planner keeps the lookup's memory and hands it to the lookup
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        phased = planner_from_checkpoint(workdir, retrieval_data=dataset, encoder=HashEncoder(), loop="scan",
                                         num_steps=2, init_strength=0.5,
                                         lookup={"tail_clips": True, "fitting_first_steps": 3})
    assert phased.has_memory and not planner.has_memory and not plain.has_memory
    memory = phased.update_memory(phased.init_memory(jnp.asarray(tids), None), None)
    np.testing.assert_array_equal(np.asarray(memory), 1)
    phased.planner.sample = spy
    try:
        phased.plan_from_frames(phased.params, tids, rgb, depth, keys, memory=memory)
    finally:
        phased.planner.sample = real
    want = phased.retrieval.change(phased.params["retrieval"], jnp.asarray(tids), seen["cond"], memory=memory)
    np.testing.assert_allclose(np.asarray(seen["init"]), np.asarray(want), atol=1e-6)
    with pytest.raises(ValueError, match="change threshold"):
        DiffusionPlanner(plain.planner, plain.params, plain.norm, encoder=HashEncoder(), change_threshold=-1.0)
    with pytest.raises(ValueError, match="needs the retrieval"):
        DiffusionPlanner(plain.planner, plain.params, plain.norm, encoder=HashEncoder(), init_strength=0.5)
    with pytest.raises(ValueError, match="neither"):
        DiffusionPlanner(plain.planner, plain.params, plain.norm, encoder=HashEncoder(),
                         retrieval=planner.retrieval)
    for bad in (0.0, 1.2):
        with pytest.raises(ValueError, match="init strength"):
            DiffusionPlanner(plain.planner, plain.params, plain.norm, encoder=HashEncoder(), init_strength=bad,
                             retrieval=planner.retrieval)
    t = plain.planner.diffusion.T
    with pytest.raises(ValueError, match="start time"):
        DiffusionPlanner(plain.planner, plain.params, plain.norm, encoder=HashEncoder(), init_strength=0.5,
                         num_steps=t, retrieval=planner.retrieval)


def test_eval_planner_builds_the_closed_loops_lookup_with_its_options(trained, dataset, tmp_path, monkeypatch):
    """experiments.eval_planner scores (--retrieval) and refines (--init_strength < 1) the lookup that
    an evaluation runs: built by retrieval_planner_from_dataset with the lookup options given on its
    command line, in the planner's own units, and recorded in the report; lookup options that
    nothing would use, or that the lookup refuses, are command-line errors before anything loads."""
    import warnings

    from clover_jax.control import retrieval_planner as rp
    from experiments import eval_planner

    config, workdir, _, _ = trained
    built = []
    real = rp.retrieval_planner_from_dataset

    def spy(*args, **kwargs):
        built.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(rp, "retrieval_planner_from_dataset", spy)
    out = str(tmp_path / "eval.json")
    base = ["--ckpt", workdir, "--policy", "", "--data", dataset, "--clips", "2", "--batch", "2", "--steps", "2",
            "--out", out]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the synthetic data lacks most tasks and records no scene signature
        eval_planner.main(base + ["--retrieval", "--init_strength", "0.5", "--tail_clips", "--object_weight", "100",
                                  "--block_shift", "full", "--match_holding"])
    want = {"tail_clips": True, "fitting_first_steps": 0, "object_weight": 100.0, "block_shift": "full",
            "match_holding": True}
    assert len(built) == 1 and built[0]["lookup"] == want  # one table, shared by the baseline row and the init
    assert "dataset" in built[0]["for_model"]  # the checkpoint's dataset_stats: the planner's own units
    report = json.load(open(out))
    assert report["retrieval"]["lookup"] == want and report["planners"]["flow"]["lookup"] == want
    for name in ("retrieval", "flow", "copy_frame"):
        assert np.isfinite(report["methods"][name]["ssim"]).all() and len(report["methods"][name]["ssim"]) == \
            config.model.num_frames
    # the plain sampler records no lookup; lookup options without a lookup, or refused ones, stop at once
    eval_planner.main(base)
    assert json.load(open(out))["planners"]["flow"]["lookup"] is None and len(built) == 1
    for bad in (["--object_weight", "100"], ["--retrieval", "--block_shift", "full"],
                ["--retrieval", "--object_weight", "-1"], ["--retrieval", "--block_shift", "sideways",
                                                           "--object_weight", "1"]):
        with pytest.raises(SystemExit):
            eval_planner.main(base + bad)
    assert len(built) == 1
