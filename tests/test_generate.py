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


def _field(steps, *path):
    """[T, ...] array of one step field (steps: the episode's list of step dicts)."""
    out = []
    for st in steps:
        for k in path:
            st = st[k]
        out.append(st)
    return np.stack(out)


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
    steps = list(ep["steps"])
    rgb = _field(steps, "observation", "rgb")
    assert rgb.dtype == np.uint8 and rgb.shape[1:] == (cfg.image_size, cfg.image_size, 3)
    depth = _field(steps, "observation", "depth")
    assert depth.dtype == np.float32 and np.isfinite(depth).all() and depth.min() > 0
    act = _field(steps, "action")
    assert act.shape[1] == 7 and np.abs(act).max() <= 1.0 + 1e-6
    assert set(np.unique(act[:, 6])) <= {-1.0, 1.0}
    # validation episodes carry only held-out sentences, train episodes only training ones
    val = builder.as_data_source("validation")
    for i in range(len(val)):
        sents = _field(list(val[i]["steps"]), "language_instruction")
        for sent in {x.decode() if isinstance(x, bytes) else str(x) for x in sents}:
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
    """Replay every recorded train episode's actions from its recorded start state.

    Alignment (obs t is the state action t was taken in) must be exact over the first steps.
    Contact-rich segments are chaotic: generation ran vmapped inside a different XLA program than
    this unbatched replay, float round-off differs and can grow into a different outcome, so we
    ask that most (not all) recorded successes are reproduced."""
    import tensorflow_datasets as tfds

    cfg, out, _ = tiny_dataset
    ds = tfds.builder_from_directory(str(out)).as_data_source("train")
    specs = {f"train-A-{s['index']:06d}": s for s in generate.episode_plan(cfg, 0, "train", cfg.episodes_per_scene)}
    env = PlayTableEnv("A", EnvConfig(image_size=0))
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    total = reproduced = 0
    for e in range(len(ds)):
        ep = ds[e]
        eid = ep["episode_metadata"]["episode_id"]
        spec = specs[eid.decode() if isinstance(eid, bytes) else str(eid)]
        st = reset(jax.random.split(jax.random.PRNGKey(spec["seed"]))[0], InitialCondition.from_numeric(spec["condition"]))
        steps = list(ep["steps"])
        rec_scene = _field(steps, "observation", "scene_obs")
        actions = _field(steps, "action")
        seg = _field(steps, "segment_index")
        ends = [int(t) for t in np.flatnonzero(np.diff(seg))] + [len(actions) - 1]  # last step of each segment
        start = env.oracle_info(st)
        done = set()
        for t in range(len(actions)):
            if t < 20:
                np.testing.assert_allclose(np.asarray(st.obs["scene_obs"]), rec_scene[t], atol=1e-4)
            st = step(st, jnp.asarray(actions[t]))
            k = int(seg[t])
            if ends[k] - 3 <= t and bool(tasks.task_success(tasks.task_index(spec["tasks"][k]), start, env.oracle_info(st))):
                done.add(k)
            if t == ends[k]:
                start = env.oracle_info(st)
        total += len(ends)
        reproduced += len(done)
    assert total >= 1 and reproduced >= 0.75 * total, f"replay reproduced {reproduced} of {total} segment successes"


def test_command_line_overrides_are_typed():
    from data_pipelines.generate import parse_args

    cfg, out = parse_args(["--preset", "tiny", "--out", "/tmp/x", "--set", "episodes_per_scene=3",
                           "length_probs=0.5,0.5", "--config.noise_scale=0.2"])
    assert (cfg.episodes_per_scene, cfg.length_probs, cfg.noise_scale, out) == (3, (0.5, 0.5), 0.2, "/tmp/x")
    with pytest.raises(KeyError, match="unknown config key"):
        parse_args(["--set", "episodes=3"])
    with pytest.raises(ValueError, match="expected int"):
        parse_args(["--set", "episodes_per_scene=many"])


def test_a_split_without_scenes_is_skipped_not_written(tmp_path):
    """Extra training data is generated with `--set val_scenes=`: that split is skipped (nothing is
    rolled out or written for it) instead of failing on an empty write."""
    cfg = generate.get_config("tiny")
    cfg.train_scenes = ""
    cfg.val_scenes = ""
    assert generate.generate(cfg, str(tmp_path / "empty"), progress=False) == {}
    assert not (tmp_path / "empty" / "progress-validation.json").exists()
