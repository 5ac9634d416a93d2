"""Held-goal relabelled on-policy data for the IDM (DAgger for one fixed goal; beyond the paper's recipe).

    python -m data_pipelines.held_goal_dagger --idm_ckpt checkpoints/policy_idm_pose_cpu \
        --out data/clover_held_goal/1.0.0 [--config.episodes_per_scene=48 --config.rounds=2 ...]

Then train with `--config.data.extra_train_paths=data/clover_held_goal/1.0.0` (experiments.train_policy).

Why: the IDM follows sub-goals that move at the expert's pace, but once a goal is held (the
controller waits on a sub-goal it has not reached) it drifts off after about 5 steps, so a
reach test that waits loses to a fixed cadence. The demonstrations never show what to do from a
state next to (or past) a goal that stays put. This data does.

For each chain start of the training scenes (the chain specs of data_pipelines.generate, drawn
with this config's seed) and each of `rounds` rounds, on the chain's first subtask:
  1. the scripted expert acts for `lead` steps (uniform in [0, lead_max] per episode and round),
     reaching state S, then `ahead` steps more (uniform in [1, ahead_max]); the frame it ends on is
     the goal O_g, with the tool pose p_g and the gripper command g_g it shows;
  2. from S the IDM acts towards the fixed O_g for `idm_steps` steps (no planner, no reach test;
     optional Gaussian noise of std `action_noise` on its arm action, clipped), and each state it
     visits is recorded with the label that puts the commanded pose at the goal's tool pose:
     arm = clip((p_g - base_pos) / pos_scale), clip(wrap(euler_g - base_euler) / rot_scale), where
     base is the env's commanded target pose (action frame "target") or the tool's pose ("tool"),
     and gripper = g_g. At the goal this label is "stay".
An episode is the `idm_steps` visited frames followed by the goal frame, and the dataset records
`pair_goal = "last_frame"`: the policy loader pairs every frame with its episode's last frame
(clover_jax.data.loaders), not with frame t + k.

Deterministic for a seed and checkpoint, resumable (a re-run continues after the writer's last
complete shard); counts in `held_goal-train.json`.
"""
from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from clover_jax.envs import layout
from clover_jax.envs import scene as scene_lib
from clover_jax.envs import tasks
from clover_jax.envs.env import InitialCondition, PlayTableEnv, action_space
from clover_jax.envs.experts import ScriptedExpert
from clover_jax.envs.rollout import rollout_subtask
from clover_jax.envs.rotations import wrap_angle
from data_pipelines import generate
from data_pipelines.dagger import collector_args, idm_env_config
from data_pipelines.rlds_dataset import RLDSWriter

PAIR_GOAL = "last_frame"


def get_config(preset: str = "cpu") -> ml_collections.ConfigDict:
    """generate.get_config(preset) plus the held-goal settings."""
    c = generate.get_config(preset)
    c.seed = 2  # demonstrations seed 0, data_pipelines.dagger seed 1: other chains and start states
    c.idm_ckpt = "checkpoints/policy_idm_pose_cpu"
    c.episodes_per_scene = 48 if preset != "tiny" else 2
    c.batch_size = 16 if preset != "tiny" else 2
    c.rounds = 2  # (lead, ahead) draws per chain start
    c.lead_max = 30 if preset != "tiny" else 2
    c.ahead_max = 5 if preset != "tiny" else 2
    c.idm_steps = 20 if preset != "tiny" else 3
    c.action_noise = 0.0
    return c


def check_config(config) -> None:
    for name, lo in (("episodes_per_scene", 1), ("batch_size", 1), ("rounds", 1), ("lead_max", 0),
                     ("ahead_max", 1), ("idm_steps", 1)):
        if int(config[name]) < lo:
            raise ValueError(f"held-goal config: {name} must be >= {lo}, got {config[name]}")
    if not float(config.action_noise) >= 0.0:
        raise ValueError(f"held-goal config: action_noise must be >= 0, got {config.action_noise}")


def held_goal_label(before_info: dict, tcp_pose_before: jax.Array, goal_robot_obs: jax.Array, frame: str,
                    pos_scale: float, rot_scale: float) -> jax.Array:
    """The action [B, 7] that commands the goal's tool pose from the state before a step.

    before_info: the env state's info (target_pos [B, 3], target_euler [B, 3]); tcp_pose_before:
    robot_obs [B, 15] of that state; goal_robot_obs [B, 15]: the goal frame's.
    frame "target" adds actions to the commanded target pose, "tool" to the tool's own pose."""
    if frame == "target":
        base_pos, base_euler = before_info["target_pos"], before_info["target_euler"]
    elif frame == "tool":
        base_pos, base_euler = tcp_pose_before[:, layout.TCP_POS], tcp_pose_before[:, layout.TCP_EULER]
    else:
        raise ValueError(f"unknown action frame {frame!r}")
    pos = jnp.clip((goal_robot_obs[:, layout.TCP_POS] - base_pos) / pos_scale, -1.0, 1.0)
    rot = jnp.clip(wrap_angle(goal_robot_obs[:, layout.TCP_EULER] - base_euler) / rot_scale, -1.0, 1.0)
    return jnp.concatenate([pos, rot, goal_robot_obs[:, layout.GRIPPER_ACTION:layout.GRIPPER_ACTION + 1]], axis=-1)


def make_phases(env: PlayTableEnv, ctrl, idm_steps: int, action_noise: float):
    """(expert_phase, idm_phase), jitted.

    expert_phase(keys, cond, task_ids, lead [B], ahead [B]) -> (S, goal) states.
    idm_phase(params, S, goal, key) -> dict of [idm_steps, B, ...] arrays: rgb, depth, robot_obs,
    scene_obs of the visited states (before each IDM step) and their labels `action`."""
    expert = ScriptedExpert(env)
    space = action_space(env.config)
    reset = jax.vmap(env.reset)
    step = jax.vmap(env.step)

    @jax.jit
    def expert_phase(keys, cond, task_ids, lead, ahead):
        st = reset(keys, cond)
        s = rollout_subtask(env, expert, task_ids, st, budget=lead).final
        goal = rollout_subtask(env, expert, task_ids, s, budget=ahead).final
        return s, goal

    @jax.jit
    def idm_phase(params, start, goal, key):
        e_goal = ctrl.embed(params, goal.obs["rgb"], goal.obs["depth"], "goal")
        g_ro = goal.obs["robot_obs"]

        def body(st, k):
            e_cur = ctrl.embed(params, st.obs["rgb"], st.obs["depth"], "cur")
            a = ctrl.policy.predict_action_from_embeddings(params, e_cur, e_goal, ctrl.gripper_close_threshold)
            noise = action_noise * jax.random.normal(k, a[:, :6].shape)
            a = jnp.concatenate([jnp.clip(a[:, :6] + noise, -1.0, 1.0), a[:, 6:]], axis=-1)
            label = held_goal_label(st.info, st.obs["robot_obs"], g_ro, space["frame"], space["pos_scale"],
                                    space["rot_scale"])
            rec = {"rgb": st.obs["rgb"], "depth": st.obs["depth"], "robot_obs": st.obs["robot_obs"],
                   "scene_obs": st.obs["scene_obs"], "action": label}
            return step(st, a), rec

        _, traj = jax.lax.scan(body, start, jax.random.split(key, idm_steps))
        return traj

    return expert_phase, idm_phase


def scene_episodes(config, scene: str, scene_index: int, start: int, stats: dict):
    """Yields the writer's episode dicts for `scene`, skipping the batches whose episodes all
    number below `start`; episode number = round * episodes_per_scene + chain index."""
    from clover_jax.control.closed_loop import controller_from_checkpoint

    env = PlayTableEnv(scene, idm_env_config(config))
    ctrl = controller_from_checkpoint(config.idm_ckpt, planner=None, num_subgoals=1)
    if ctrl.policy.image_size != config.image_size:
        raise ValueError(f"the IDM at {config.idm_ckpt!r} takes {ctrl.policy.image_size} px frames, "
                         f"the data is {config.image_size} px")
    if ctrl.policy.motion_offset:
        raise ValueError("held_goal_dagger runs the IDM without its embedding history; an IDM with "
                         f"model.motion_offset = {ctrl.policy.motion_offset} is not supported")
    expert_phase, idm_phase = make_phases(env, ctrl, int(config.idm_steps), float(config.action_noise))
    params = ctrl.params["policy"]
    n, bs = int(config.episodes_per_scene), int(config.batch_size)
    specs = generate.episode_plan(config, scene_index, "train", n)
    zero = np.zeros(7, np.float32)
    for r in range(int(config.rounds)):
        for lo in range(0, n, bs):
            batch = specs[lo: lo + bs]
            if r * n + lo + len(batch) <= start:  # written before a resume
                continue
            pad = batch + [batch[-1]] * (bs - len(batch))
            rng = np.random.default_rng([int(config.seed), scene_index, r, lo])
            lead = rng.integers(0, int(config.lead_max) + 1, size=bs).astype(np.int32)
            ahead = rng.integers(1, int(config.ahead_max) + 1, size=bs).astype(np.int32)
            keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(sp["seed"]), r) for sp in pad])
            cond = generate._stack([InitialCondition.from_numeric(sp["condition"]) for sp in pad])
            tid = np.array([tasks.task_index(sp["tasks"][0]) for sp in pad], np.int32)
            s, goal = expert_phase(keys, cond, jnp.asarray(tid), jnp.asarray(lead), jnp.asarray(ahead))
            traj = jax.device_get(idm_phase(params, s, goal, jax.random.fold_in(keys[0], 7)))
            g_obs = jax.device_get(goal.obs)
            d_start = np.linalg.norm(traj["robot_obs"][0, :, layout.TCP_POS] - g_obs["robot_obs"][:, layout.TCP_POS], axis=-1)
            d_end = np.linalg.norm(traj["robot_obs"][-1, :, layout.TCP_POS] - g_obs["robot_obs"][:, layout.TCP_POS], axis=-1)
            for i, sp in enumerate(batch):
                ep = {k: np.concatenate([traj[k][:, i], g_obs[k][i][None]]) for k in ("rgb", "depth", "robot_obs", "scene_obs")}
                goal_action = zero.copy()
                goal_action[6] = g_obs["robot_obs"][i, layout.GRIPPER_ACTION]
                ep["action"] = np.concatenate([traj["action"][:, i], goal_action[None]]).astype(np.float32)
                task = sp["tasks"][0]
                stats["episodes"] += 1
                stats["tool_distance_start_m"].append(float(d_start[i]))
                stats["tool_distance_end_m"].append(float(d_end[i]))
                yield {**ep, "task": task, "tasks": [task], "task_boundaries": [0],
                       "instruction": [sp["instructions"][0]], "scene": scene, "seed": sp["seed"],
                       "episode_id": f"held-{scene}-{r * n + lo + i:06d}"}


def collect(config, out: str, progress: bool = True) -> dict:
    """Write the train split of the held-goal dataset into `out`; returns the collection counts."""
    check_config(config)
    if not os.path.isdir(config.idm_ckpt):
        raise FileNotFoundError(f"no IDM checkpoint at {config.idm_ckpt!r} (config.idm_ckpt / --idm_ckpt)")
    scenes = [s for s in config.train_scenes.split(",") if s]
    env_cfg = idm_env_config(config)
    writer = RLDSWriter(out, "train", height=config.image_size, width=config.image_size,
                        episodes_per_shard=config.episodes_per_shard, progress=progress,
                        scene_signature=scene_lib.appearance_signature(env_cfg.appearance()),
                        action_space=action_space(env_cfg), pair_goal=PAIR_GOAL)
    if writer.complete:
        print(f"split 'train' already complete in {out}")
        return {}
    done = writer.done_episode_ids
    t0 = time.time()
    stats = {"idm_ckpt": os.path.abspath(config.idm_ckpt), "episodes": 0, "first_episode": {},
             "tool_distance_start_m": [], "tool_distance_end_m": []}

    def episodes():
        for scene in scenes:
            written = [int(e.split("-")[2]) for e in done if e.startswith(f"held-{scene}-")]
            first = max(written) + 1 if written else 0
            stats["first_episode"][scene] = first
            yield from scene_episodes(config, scene, "ABCD".index(scene), first, stats)

    total = len(scenes) * int(config.rounds) * int(config.episodes_per_scene)
    result = writer.write(episodes(), total=total)
    stats["seconds"] = time.time() - t0
    stats["writer"] = {k: v for k, v in result.items() if isinstance(v, (int, float, str))}
    for k in ("tool_distance_start_m", "tool_distance_end_m"):
        v = np.asarray(stats.pop(k))
        stats[k.replace("_m", "_mean_m")] = float(v.mean()) if v.size else None
    stats["config"] = config.to_dict()
    with open(os.path.join(out, "held_goal-train.json"), "w") as f:
        json.dump(stats, f, indent=1, default=str)
    print(json.dumps({k: v for k, v in stats.items() if k != "config"}))
    return stats


def parse_args(argv=None):
    return collector_args(argv, __doc__.splitlines()[0], get_config, "data/clover_held_goal/1.0.0")


def main(argv=None):
    config, args = parse_args(argv)
    collect(config, args.out, progress=not args.no_progress)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
