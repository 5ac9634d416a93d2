"""Expert-relabelled on-policy data for the IDM (DAgger-style; beyond the paper's recipe, a switch).

    python -m data_pipelines.dagger --idm_ckpt checkpoints/policy_idm_cpu --out data/clover_dagger/1.0.0 \
        [--config.episodes_per_scene=48 --config.policy_steps_max=60 ...]

Then train with `--config.data.extra_train_paths=data/clover_dagger/1.0.0` (experiments.train_policy):
the pairs of this data are appended to the demonstrations' train split.

For each chain (training scenes, the chain specs of data_pipelines.generate drawn with this
config's seed, so other start states than the demonstrations'), subtask after subtask:
  1. the IDM acts in closed loop (Algorithm 1 with oracle sub-goals: the evaluated controller) for
     m steps, m uniform in [policy_steps_min, policy_steps_max] per episode, stopping on success;
  2. from wherever the policy got to, the scripted expert finishes the subtask (budget
     expert_budget); its frames and actions are recorded.
Every expert finish that succeeds becomes one single-task episode that starts in a state the
policy visited: the expert's recovery from the policy's own mistakes. The policy's steps are not
recorded: their goal frames show where the policy went, not what the expert's action does. A
subtask the policy completes itself records nothing; one the expert fails ends the chain.

Deterministic for a seed and checkpoint, resumable (a re-run continues after the writer's last
complete shard), counts in `dagger-train.json` (expert_steps: the steps of the written episodes;
after a resume the counts cover only the chains this process ran, from `first_chain` per scene).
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

from clover_jax.configs import defaults
from clover_jax.configs.overrides import apply_overrides
from clover_jax.envs import scene as scene_lib
from clover_jax.envs import tasks
from clover_jax.envs.env import EnvConfig, InitialCondition, PlayTableEnv, action_space
from clover_jax.envs.experts import ScriptedExpert
from clover_jax.envs.rollout import rollout_subtask
from data_pipelines import generate
from data_pipelines.rlds_dataset import RLDSWriter


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    """generate.get_config(preset) plus the DAgger settings (chains of 5; no action noise)."""
    c = generate.get_config(preset)
    c.seed = 1  # the demonstrations use seed 0: other chains and start states
    c.idm_ckpt = defaults.IDM_CHECKPOINT
    c.episodes_per_scene = 48 if preset != "tiny" else 2
    c.batch_size = 16 if preset != "tiny" else 2
    c.length_probs = (0.0, 0.0, 0.0, 0.0, 1.0)
    c.noise_fraction = 0.0
    c.policy_steps_min = 5 if preset != "tiny" else 2
    c.policy_steps_max = 60 if preset != "tiny" else 4
    c.expert_budget = c.subtask_budget
    c.max_plans_per_step = 4  # planner rows per control step (as experiments.evaluate at batch 16)
    return c


def _episodes_from_expert(obs: dict, action: np.ndarray, run: np.ndarray, rows) -> list[dict]:
    """Recorded expert scans ([T, B, ...] numpy, `run` bool [T, B]) -> per row the steps it ran:
    dict(rgb, depth, robot_obs, scene_obs, action) with leading axis [steps]."""
    out = []
    for r in rows:
        keep = run[:, r]
        out.append({**{k: obs[k][keep, r] for k in ("rgb", "depth", "robot_obs", "scene_obs")},
                    "action": action[keep, r].astype(np.float32)})
    return out


def idm_env_config(config) -> EnvConfig:
    """The env config the DAgger data is collected in: the camera of the config, the action space
    of the IDM's demonstrations (its checkpoint's dataset statistics), so the relabelled actions
    mean what the demonstrations' do."""
    from clover_jax.control.closed_loop import env_config_from_checkpoint

    return env_config_from_checkpoint(config.idm_ckpt, "idm_ckpt", image_size=int(config.image_size))


def scene_episodes(config, scene: str, scene_index: int, n: int, start: int, stats: dict):
    """Yields the writer's episode dicts for the first `n` chains of `scene`, from chain `start`
    (rounded down to a batch)."""
    from clover_jax.control.closed_loop import controller_from_checkpoint
    from clover_jax.control.oracle_planner import OraclePlanner

    env = PlayTableEnv(scene, idm_env_config(config))
    ctrl = controller_from_checkpoint(config.idm_ckpt, OraclePlanner(env, 8, 5), 8,
                                      max_plans_per_step=int(config.max_plans_per_step))
    if ctrl.policy.image_size != config.image_size:
        raise ValueError(f"the IDM at {config.idm_ckpt!r} takes {ctrl.policy.image_size} px frames, "
                         f"the data is {config.image_size} px")
    expert = ScriptedExpert(env)
    reset = jax.jit(jax.vmap(env.reset))
    policy_phase = jax.jit(lambda params, tid, st, act, key, budget: rollout_subtask(
        env, ctrl, tid, st, budget, act, key, params=params))
    expert_phase = jax.jit(lambda tid, st, act: rollout_subtask(
        env, expert, tid, st, int(config.expert_budget), act, loop="scan"))
    specs = generate.episode_plan(config, scene_index, "train", n)
    bs = int(config.batch_size)
    lo_m, hi_m = int(config.policy_steps_min), int(config.policy_steps_max)
    for lo in range((start // bs) * bs, n, bs):
        batch = specs[lo: lo + bs]
        pad = batch + [batch[-1]] * (bs - len(batch))
        keys = jnp.stack([jax.random.PRNGKey(sp["seed"]) for sp in pad])
        cond = generate._stack([InitialCondition.from_numeric(sp["condition"]) for sp in pad])
        st = reset(keys, cond)
        alive = np.arange(bs) < len(batch)
        m_rng = np.random.default_rng([int(config.seed), scene_index, lo])
        for k in range(generate.MAX_TASKS):
            has = np.array([k < len(sp["tasks"]) for sp in pad])
            alive &= has
            if not alive.any():
                break
            tid = np.array([tasks.task_index(sp["tasks"][k]) if k < len(sp["tasks"]) else 0 for sp in pad], np.int32)
            m = m_rng.integers(lo_m, hi_m + 1, size=bs).astype(np.int32)
            ctrl_keys = jax.vmap(lambda key: jax.random.fold_in(key, 1 + k))(keys)
            r1 = policy_phase(ctrl.params, jnp.asarray(tid), st, jnp.asarray(alive), ctrl_keys, jnp.asarray(m))
            by_policy = np.asarray(r1.success) & alive
            need = alive & ~by_policy
            r2, (obs, action, run) = expert_phase(jnp.asarray(tid), r1.final, jnp.asarray(need))
            by_expert = np.asarray(r2.success) & need
            obs, action, run = jax.device_get((obs, action, run))
            rows = np.nonzero(by_expert)[0]
            for r, ep in zip(rows, _episodes_from_expert(obs, action, run, rows)):
                sp = pad[r]
                if len(ep["action"]) < 2:  # no (current, goal) pair in it
                    continue
                stats["expert_steps"] += int(len(ep["action"]))
                yield {**ep, "task": sp["tasks"][k], "tasks": [sp["tasks"][k]], "task_boundaries": [0],
                       "instruction": [sp["instructions"][k]], "scene": scene, "seed": sp["seed"],
                       "episode_id": f"dagger-{scene}-{sp['index']:06d}-{k}"}
            for r in np.nonzero(alive)[0]:
                name = pad[r]["tasks"][k]
                row = stats["per_task"].setdefault(name, {"tried": 0, "policy": 0, "expert": 0, "failed": 0})
                row["tried"] += 1
                row["policy"] += int(by_policy[r])
                row["expert"] += int(by_expert[r])
                row["failed"] += int(not (by_policy[r] or by_expert[r]))
            stats["subtasks"] += int(alive.sum())
            stats["by_policy"] += int(by_policy.sum())
            stats["by_expert"] += int(by_expert.sum())
            st = r2.final  # rows the policy finished were inactive in the expert phase: frozen at r1.final
            alive = by_policy | by_expert


def collect(config, out: str, progress: bool = True) -> dict:
    """Write the train split of the DAgger dataset into `out`; returns the collection counts."""
    scenes = [s for s in config.train_scenes.split(",") if s]
    n = int(config.episodes_per_scene)
    if not 1 <= int(config.policy_steps_min) <= int(config.policy_steps_max):
        raise ValueError(f"need 1 <= policy_steps_min <= policy_steps_max, got {config.policy_steps_min}, "
                         f"{config.policy_steps_max}")
    if not os.path.isdir(config.idm_ckpt):
        raise FileNotFoundError(f"no IDM checkpoint at {config.idm_ckpt!r} (config.idm_ckpt / --idm_ckpt)")
    env_cfg = idm_env_config(config)  # reads the checkpoint's metadata
    writer = RLDSWriter(out, "train", height=config.image_size, width=config.image_size,
                        episodes_per_shard=config.episodes_per_shard, progress=progress,
                        scene_signature=scene_lib.appearance_signature(env_cfg.appearance()),
                        action_space=action_space(env_cfg))
    if writer.complete:
        print(f"split 'train' already complete in {out}")
        return {}
    done = writer.done_episode_ids
    t0 = time.time()
    stats = {"idm_ckpt": os.path.abspath(config.idm_ckpt), "chains": 0, "subtasks": 0, "by_policy": 0,
             "by_expert": 0, "expert_steps": 0, "first_chain": {}, "per_task": {}}

    def episodes():
        for scene in scenes:
            written = [int(e.split("-")[2]) for e in done if e.startswith(f"dagger-{scene}-")]
            first = max(written) + 1 if written else 0
            stats["chains"] += n
            stats["first_chain"][scene] = (first // int(config.batch_size)) * int(config.batch_size)
            yield from scene_episodes(config, scene, "ABCD".index(scene), n, first, stats)

    result = writer.write(episodes(), total=None)
    stats["seconds"] = time.time() - t0
    stats["writer"] = {k: v for k, v in result.items() if isinstance(v, (int, float, str))}
    stats["config"] = config.to_dict()
    with open(os.path.join(out, "dagger-train.json"), "w") as f:
        json.dump(stats, f, indent=1, default=str)
    print(json.dumps({k: v for k, v in stats.items() if k not in ("per_task", "config")}))
    return stats


def collector_args(argv, description: str, make_config, default_out: str):
    """(config, args) of an on-policy data collector's command line: --preset, --out, --idm_ckpt,
    --no_progress and --config.key=value overrides of make_config(preset)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--out", default=default_out)
    p.add_argument("--idm_ckpt", default=None, help="the IDM that acts (default: the config's)")
    p.add_argument("--no_progress", action="store_true")
    args, rest = p.parse_known_args(argv)
    bad = [x for x in rest if not x.startswith("--config.")]
    if bad:
        p.error(f"unrecognised arguments: {' '.join(bad)} (config overrides look like --config.key=value)")
    config = apply_overrides(make_config(args.preset), rest)
    if args.idm_ckpt:
        config.idm_ckpt = args.idm_ckpt
    return config, args


def parse_args(argv=None):
    return collector_args(argv, __doc__.splitlines()[0], get_config, "data/clover_dagger/1.0.0")


def main(argv=None):
    config, args = parse_args(argv)
    collect(config, args.out, progress=not args.no_progress)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
