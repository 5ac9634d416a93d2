"""Generate the demonstration dataset: batched scripted-expert rollouts on scenes A, B, C (train)
and D (validation), recorded as RGB-D episodes and written as an RLDS-style TFDS dataset.

    python -m data_pipelines.generate --preset cpu --out data/clover_rlds/1.0.0
    python -m data_pipelines.generate --preset tiny --out /tmp/tiny_rlds --set episodes_per_scene=4

Each episode is a sequence of 1-5 subtasks drawn from CALVIN-style chains (the chain protocol's
symbolic start states, objects randomised within each scene's regions), run without reset, so
the data contains the transitions the chain evaluation needs; a fraction of episodes get action
noise early in each subtask (states off the expert's path and the expert's recovery). Only
oracle-checked successful subtasks are kept: an episode is truncated before its first failed
subtask and dropped if its first subtask fails; the counts are printed and saved in
`generation-<split>.json`. Every subtask is annotated with a training paraphrase (train split)
or the task's held-out validation sentence (validation split).

Generation is deterministic for a seed and resumable: episodes are produced in a fixed order in
fixed-size batches, and a re-run continues from the writer's last complete shard.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from clover_jax.envs import chains as chains_lib
from clover_jax.envs import scene as scene_lib
from clover_jax.envs import tasks
from clover_jax.envs import env as env_lib
from clover_jax.envs.env import EnvConfig, InitialCondition, PlayTableEnv
from clover_jax.envs.experts import ScriptedExpert
from clover_jax.envs.sequences import SequenceRecorder
from clover_jax.host import host_description
from clover_jax.language import instructions
from clover_jax.configs.overrides import apply_overrides
from data_pipelines.rlds_dataset import RLDSWriter

MAX_TASKS = 5


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.image_size = 64
    # how the frames look (clover_jax.envs.scene.Appearance), recorded through the scene signature
    c.supersample = 1  # rays per pixel along each axis, averaged (clover_jax.render.RGBDCamera)
    c.hand_marker = False  # the hand's visual-only yaw marker
    c.train_scenes = "A,B,C"
    c.val_scenes = "D"
    c.episodes_per_scene = 200  # train scenes
    c.val_episodes_per_scene = 100
    c.batch_size = 32
    c.episodes_per_shard = 32
    c.subtask_budget = 240
    c.length_probs = (0.3, 0.25, 0.2, 0.15, 0.1)  # P(sequence of 1..5 subtasks)
    c.noise_fraction = 0.25  # episodes with action noise
    c.noise_scale = 0.3
    # the env's action space (clover_jax.envs.env.EnvConfig), recorded in the dataset's metadata
    c.action_frame = "target"
    c.pos_scale = env_lib.POS_SCALE
    c.rot_scale = env_lib.ROT_SCALE
    if preset == "tiny":
        c.image_size = 16
        c.episodes_per_scene = 2
        c.val_episodes_per_scene = 2
        c.batch_size = 2
        c.episodes_per_shard = 1
        c.subtask_budget = 200
        c.length_probs = (0.0, 1.0, 0.0, 0.0, 0.0)  # two subtasks each: segment boundaries, a short test
        c.train_scenes = "A"
        c.val_scenes = "A"  # one scene, so the test compiles the recorder once (presets cpu / paper keep D)
    elif preset == "paper":
        c.image_size = 128
        c.episodes_per_scene = 3000
        c.val_episodes_per_scene = 500
        c.batch_size = 128
        c.episodes_per_shard = 64
    elif preset != "cpu":
        raise ValueError(f"unknown preset {preset!r}; valid presets are ['cpu', 'paper', 'tiny']")
    return c


def episode_plan(config, scene_index: int, split: str, n: int) -> list[dict]:
    """Deterministic per-episode specs (chain prefix, noise, instructions, seed) for one scene."""
    seed = config.seed * 1000 + scene_index * 10 + (0 if split == "train" else 5)
    # the stratified sampler the existing datasets were generated with (not the evaluation set)
    chains = chains_lib.sample_stratified_chains(n, seed=seed)
    rng = np.random.default_rng(seed)
    specs = []
    for i, ch in enumerate(chains):
        length = int(rng.choice(np.arange(1, MAX_TASKS + 1), p=np.asarray(config.length_probs)))
        task_names = list(ch.tasks[:length])
        if split == "train":
            instr = [str(rng.choice(instructions.train_instructions(t))) for t in task_names]
        else:
            instr = [instructions.validation_instruction(t) for t in task_names]
        specs.append({
            "index": i, "seed": int(seed * 100000 + i), "tasks": task_names, "instructions": instr,
            "condition": chains_lib.numeric_state(ch.initial_state),
            "noise": float(config.noise_scale if rng.random() < config.noise_fraction else 0.0),
        })
    return specs


def _stack(xs):
    return jax.tree.map(lambda *x: jnp.stack(x), *xs)


def env_config(config) -> EnvConfig:
    """The EnvConfig the demonstrations are recorded in (camera resolution, look and action space)."""
    return EnvConfig(image_size=config.image_size, supersample=int(config.supersample),
                     hand_marker=bool(config.hand_marker), action_frame=config.action_frame,
                     pos_scale=float(config.pos_scale), rot_scale=float(config.rot_scale))


def scene_episodes(config, scene: str, scene_index: int, split: str, n: int, start: int, stats: dict):
    """Yields episode dicts for the writer, starting at episode `start` (rounded down to a batch)."""
    env = PlayTableEnv(scene, env_config(config))
    rec = SequenceRecorder(env, ScriptedExpert(env), budget=config.subtask_budget)
    specs = episode_plan(config, scene_index, split, n)
    bs = config.batch_size
    for lo in range((start // bs) * bs, n, bs):
        batch = specs[lo: lo + bs]
        pad = batch + [batch[-1]] * (bs - len(batch))  # fixed batch shape: one compile
        task_lists = np.full((bs, MAX_TASKS), -1, np.int32)
        for b, sp in enumerate(pad):
            task_lists[b, : len(sp["tasks"])] = [tasks.task_index(t) for t in sp["tasks"]]
        out = rec.run(
            jnp.stack([jax.random.PRNGKey(sp["seed"]) for sp in pad]),
            _stack([InitialCondition.from_numeric(sp["condition"]) for sp in pad]),
            jnp.asarray(task_lists), jnp.asarray([len(sp["tasks"]) for sp in pad], jnp.int32),
            jnp.asarray([sp["noise"] for sp in pad], jnp.float32),
        )
        for sp, ep in zip(batch, out):
            n_ok = ep["num_success"]
            stats["episodes"] += 1
            stats["subtasks_tried"] += min(len(sp["tasks"]), n_ok + 1)
            stats["subtasks_kept"] += n_ok
            if n_ok < len(sp["tasks"]):
                stats["failed_subtask"][sp["tasks"][n_ok]] = stats["failed_subtask"].get(sp["tasks"][n_ok], 0) + 1
            if n_ok == 0:
                stats["dropped_episodes"] += 1
                continue
            seg = ep["segment"]
            boundaries = [0] + [int(t) for t in np.flatnonzero(np.diff(seg)) + 1]
            yield {
                "rgb": ep["obs"]["rgb"], "depth": ep["obs"]["depth"], "robot_obs": ep["obs"]["robot_obs"],
                "scene_obs": ep["obs"]["scene_obs"], "action": ep["action"].astype(np.float32),
                "task": sp["tasks"][0], "tasks": sp["tasks"][:n_ok], "task_boundaries": boundaries,
                "instruction": sp["instructions"][:n_ok], "scene": scene, "seed": sp["seed"],
                "episode_id": f"{split}-{scene}-{sp['index']:06d}",
            }


def generate(config, out: str, progress: bool = True) -> dict:
    """Write the train and validation splits into `out`; returns the generation statistics."""
    summary = {}
    env_cfg = env_config(config)
    for split, scenes, n in (("train", config.train_scenes, config.episodes_per_scene),
                             ("validation", config.val_scenes, config.val_episodes_per_scene)):
        scenes = [s for s in scenes.split(",") if s]
        if not scenes or n <= 0:  # e.g. extra training data: --set val_scenes= (no validation split written)
            print(f"split {split!r}: no scenes or episodes requested, not written")
            continue
        writer = RLDSWriter(out, split, height=config.image_size, width=config.image_size,
                            episodes_per_shard=config.episodes_per_shard, progress=progress,
                            scene_signature=scene_lib.appearance_signature(env_cfg.appearance()),
                            action_space=env_lib.action_space(env_cfg))
        if writer.complete:
            print(f"split {split!r} already complete in {out}")
            continue
        done = writer.done_episode_ids
        stats_path = os.path.join(out, f"generation-{split}.json")
        t0 = time.time()
        stats = {"episodes": 0, "dropped_episodes": 0, "subtasks_tried": 0, "subtasks_kept": 0, "failed_subtask": {}}

        def episodes():
            for si, scene in enumerate(scenes):
                written = [int(e.rsplit("-", 1)[1]) for e in done if e.startswith(f"{split}-{scene}-")]
                start = max(written) + 1 if written else 0
                yield from scene_episodes(config, scene, "ABCD".index(scene), split, n, start, stats)

        result = writer.write(episodes(), total=n * len(scenes))
        stats["seconds"] = time.time() - t0
        stats["host"] = host_description()  # the episodes depend on it (clover_jax.host)
        stats["writer"] = {k: v for k, v in result.items() if isinstance(v, (int, float, str))}
        with open(stats_path, "w") as f:
            json.dump(stats, f, indent=1)
        print(f"{split}: {json.dumps(stats)}")
        summary[split] = stats
    return summary


def parse_args(argv=None):
    """Command line -> (config, out): --preset, --out, overrides as --set key=value ... or
    --config.key=value (clover_jax.configs.overrides: typed, unknown keys refused)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--out", default="data/clover_rlds/1.0.0")
    p.add_argument("--set", nargs="*", default=[],
                   help="config overrides key=value (also accepted as --config.key=value)")
    args, rest = p.parse_known_args(argv)
    bad = [x for x in rest if not x.startswith("--config.")]
    if bad:
        p.error(f"unrecognised arguments: {' '.join(bad)}")
    return apply_overrides(get_config(args.preset), list(args.set) + rest), args.out


def main(argv=None):
    config, out = parse_args(argv)
    generate(config, out)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
