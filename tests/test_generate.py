"""End to end: expert rollouts -> RLDS dataset (tiny) -> TFDS read-back and both loaders; replaying
the recorded actions from the recorded start reproduces the recorded successes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.envs import tasks
from clover_jax.envs.env import EnvConfig, InitialCondition, PlayTableEnv
from clover_jax.language import instructions
from data_pipelines import generate


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("rlds") / "clover_rlds" / "1.0.0"
    cfg = generate.get_config("tiny")
    summary = generate.generate(cfg, str(out), progress=False)
    return cfg, out, summary


def test_generation_statistics(tiny_dataset):
    cfg, _, summary = tiny_dataset
    tr = summary["train"]
    assert tr["episodes"] == cfg.episodes_per_scene
    assert tr["subtasks_kept"] >= 1 and tr["dropped_episodes"] < tr["episodes"]
    assert tr["subtasks_kept"] <= tr["subtasks_tried"]


def test_tfds_readback_and_language(tiny_dataset):
    import tensorflow_datasets as tfds

    cfg, out, _ = tiny_dataset
    builder = tfds.builder_from_directory(str(out))
    ds = builder.as_data_source("train")
    assert len(ds) >= 1
    ep = ds[0]
    steps = ep["steps"]
    rgb = np.asarray(steps["observation"]["rgb"])
    assert rgb.dtype == np.uint8 and rgb.shape[1:] == (cfg.image_size, cfg.image_size, 3)
    depth = np.asarray(steps["observation"]["depth"])
    assert depth.dtype == np.float32 and np.isfinite(depth).all() and depth.min() > 0
    act = np.asarray(steps["action"])
    assert act.shape[1] == 7 and np.abs(act).max() <= 1.0 + 1e-6
    assert set(np.unique(act[:, 6])) <= {-1.0, 1.0}
    # validation episodes carry only held-out sentences, train episodes only training ones
    val = builder.as_data_source("validation")
    for i in range(len(val)):
        s = val[i]["steps"]["language_instruction"]
        for sent in {x.decode() if isinstance(x, bytes) else str(x) for x in np.asarray(s)}:
            assert sent in {instructions.validation_instruction(t) for t in tasks.TASK_NAMES}


def test_loaders_on_generated_data(tiny_dataset):
    from clover_jax.data.loaders import FrameTable, PlannerClipLoader, PolicyPairLoader

    cfg, out, _ = tiny_dataset
    table = FrameTable.load(str(out), "train", height=cfg.image_size, width=cfg.image_size)
    pairs = PolicyPairLoader(table, 4, seed=0).batch_at(0)
    assert pairs["rgb_cur"].shape == (4, cfg.image_size, cfg.image_size, 3)
    assert -1.0 <= pairs["rgb_cur"].min() and pairs["rgb_cur"].max() <= 1.0
    clips = PlannerClipLoader(table, 2, seed=0).batch_at(0)
    assert clips["frames_rgbd"].shape == (2, 8, cfg.image_size, cfg.image_size, 4)


def test_replay_reproduces_success(tiny_dataset):
    """Replay the recorded actions of the first train episode from its recorded start state."""
    import tensorflow_datasets as tfds

    cfg, out, _ = tiny_dataset
    ds = tfds.builder_from_directory(str(out)).as_data_source("train")
    ep = ds[0]
    eid = ep["episode_metadata"]["episode_id"]
    eid = eid.decode() if isinstance(eid, bytes) else str(eid)
    spec = next(s for s in generate.episode_plan(cfg, 0, "train", cfg.episodes_per_scene) if f"train-A-{s['index']:06d}" == eid)
    env = PlayTableEnv("A", EnvConfig(image_size=0))
    key = jax.random.split(jax.random.PRNGKey(spec["seed"]))[0]
    st = jax.jit(env.reset)(key, InitialCondition.from_numeric(spec["condition"]))
    rec_scene = np.asarray(ep["steps"]["observation"]["scene_obs"])
    np.testing.assert_allclose(np.asarray(st.obs["scene_obs"]), rec_scene[0], atol=1e-5)
    actions = np.asarray(ep["steps"]["action"])
    seg = np.asarray(ep["steps"]["segment_index"])
    step = jax.jit(env.step)
    start = env.oracle_info(st)
    succeeded = 0
    for t in range(len(actions)):
        st = step(st, jnp.asarray(actions[t]))
        tid = tasks.task_index(spec["tasks"][seg[t]])
        if bool(tasks.task_success(tid, start, env.oracle_info(st))) and (t + 1 == len(actions) or seg[t + 1] != seg[t]):
            succeeded += 1
            start = env.oracle_info(st)
    assert succeeded == int(seg.max()) + 1
