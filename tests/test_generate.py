"""End to end: expert rollouts -> RLDS dataset (tiny) -> TFDS read-back and both loaders; replaying
the recorded actions from the recorded start reproduces the recorded successes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clover_jax.compile_cache import xla_optimizations
from clover_jax.envs import tasks
from clover_jax.envs.env import InitialCondition, PlayTableEnv
from clover_jax.envs.experts import ScriptedExpert
from clover_jax.envs.sequences import SequenceRecorder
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
    with xla_optimizations(True):  # hundreds of rendered physics steps: worth XLA's optimisations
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
    """Replay the recorded train episodes' actions from their recorded starts, batched as they were
    generated (the generator's batch size, one vmapped env): every recorded state is reproduced,
    so obs t is the state action t was taken in, and every recorded segment success is a real one.
    (Unbatched, the replay is another XLA program: float round-off differs and contact-rich
    segments can drift apart.)"""
    with xla_optimizations(True):  # as the data was generated (unoptimised code rounds otherwise)
        _replay_reproduces_success(tiny_dataset)


def _replay_reproduces_success(tiny_dataset):
    import tensorflow_datasets as tfds

    cfg, out, _ = tiny_dataset
    ds = tfds.builder_from_directory(str(out)).as_data_source("train")
    specs = {f"train-A-{s['index']:06d}": s for s in generate.episode_plan(cfg, 0, "train", cfg.episodes_per_scene)}
    episodes = [ds[e] for e in range(len(ds))]
    assert 1 <= len(episodes) <= cfg.batch_size
    rows = episodes + [episodes[-1]] * (cfg.batch_size - len(episodes))  # the generator's batch shape
    row_specs = []
    for ep in rows:
        eid = ep["episode_metadata"]["episode_id"]
        row_specs.append(specs[eid.decode() if isinstance(eid, bytes) else str(eid)])
    env = PlayTableEnv("A", generate.env_config(cfg))
    reset = SequenceRecorder(env, ScriptedExpert(env)).reset  # the generator's own program: a cache hit
    step = jax.jit(jax.vmap(env.step))
    keys = jnp.stack([jax.random.PRNGKey(sp["seed"]) for sp in row_specs])
    conds = [InitialCondition.from_numeric(sp["condition"]) for sp in row_specs]
    st, _ = reset(keys, jax.tree.map(lambda *x: jnp.stack(x), *conds))
    steps = [list(ep["steps"]) for ep in rows]
    rec_scene = [_field(s, "observation", "scene_obs") for s in steps]
    actions = [_field(s, "action") for s in steps]
    seg = [_field(s, "segment_index") for s in steps]
    ends = [[int(t) for t in np.flatnonzero(np.diff(g))] + [len(g) - 1] for g in seg]  # last step of each segment
    info = jax.device_get(env.oracle_info(st))  # the oracle's view (a selection of state.info, batched)
    start = [jax.tree.map(lambda x: x[i], info) for i in range(len(rows))]
    done = [set() for _ in rows]
    for t in range(max(len(a) for a in actions)):
        so = np.asarray(st.obs["scene_obs"])
        for i in range(len(episodes)):
            if t < len(actions[i]):
                np.testing.assert_allclose(so[i], rec_scene[i][t], atol=1e-5, err_msg=f"episode {i}, step {t}")
        st = step(st, jnp.asarray(np.stack([a[min(t, len(a) - 1)] for a in actions])))
        info = jax.device_get(env.oracle_info(st))
        for i in range(len(episodes)):
            if t >= len(actions[i]):
                continue
            k = int(seg[i][t])
            now = jax.tree.map(lambda x: x[i], info)
            if ends[i][k] - 3 <= t and bool(tasks.task_success(tasks.task_index(row_specs[i]["tasks"][k]), start[i], now)):
                done[i].add(k)
            if t == ends[i][k]:
                start[i] = now
    for i in range(len(episodes)):
        assert done[i] == set(range(len(ends[i]))), f"episode {i}: replay reproduced segments {sorted(done[i])} of {len(ends[i])}"
    assert sum(len(e) for e in ends[: len(episodes)]) > len(episodes)  # some episode has a segment boundary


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
