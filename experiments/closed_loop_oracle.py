"""The trained feedback policy in closed loop (Algorithm 1) with the *oracle* planner, on the
CALVIN chain protocol: how well policy + controller work when the sub-goals are perfect.

    python -m experiments.closed_loop_oracle --ckpt checkpoints/policy_idm_cpu --scene D --chains 32 \
        [--d_s 0.02 --d_r 1.0 --timeout 0 --budget 360 --batch 16] [--out outputs/closed_loop_oracle.json]

The oracle planner renders K=8 sub-goals at stride 5 from the scripted expert's future
(clover_jax.control.oracle_planner); the controller is clover_jax.control.closed_loop. Prints
SR_1..SR_5, the average length, and controller figures (plans per subtask, transitions, share of
plans rejected by D_R) as JSON.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

from experiments.reporting import emit_report


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="checkpoints/policy_idm_cpu", help="IDM checkpoint (workdir, checkpoints/ or export)")
    p.add_argument("--scene", default="D")
    p.add_argument("--chains", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=360)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--num_subgoals", type=int, default=8)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--d_s", type=float, default=0.02)
    p.add_argument("--d_r", type=float, default=1.0)
    p.add_argument("--timeout", type=int, default=0, help="advance after this many steps on one sub-goal (0: off)")
    p.add_argument("--out", default="")
    p.add_argument("--no_progress", action="store_true")
    a = p.parse_args(argv)

    from clover_jax.control.closed_loop import controller_from_checkpoint
    from clover_jax.control.oracle_planner import OraclePlanner
    from clover_jax.envs import chains as chains_lib
    from clover_jax.envs import tasks
    from clover_jax.envs.env import EnvConfig, PlayTableEnv
    from clover_jax.envs.rollout import evaluate_chains
    from clover_jax.training.checkpoint import read_meta, resolve_checkpoint_dir

    ckpt = resolve_checkpoint_dir(a.ckpt, "--ckpt")
    size = int(read_meta(ckpt)["config"]["model"]["image_size"])
    env = PlayTableEnv(a.scene, EnvConfig(image_size=size))
    planner = OraclePlanner(env, num_frames=a.num_subgoals, stride=a.stride)
    ctrl = controller_from_checkpoint(ckpt, planner, a.num_subgoals, d_s=a.d_s, d_r=a.d_r, subgoal_timeout=a.timeout)

    chains = chains_lib.generate_chains(a.chains, seed=a.seed)
    stats = []
    t0 = time.time()
    res = evaluate_chains(env, ctrl, chains, jax.random.PRNGKey(a.seed), budget=a.budget, batch_size=a.batch,
                          progress=not a.no_progress, on_subtask=lambda r, alive: stats.append(
                              (np.asarray(alive), jax.device_get(r.controller), np.asarray(r.steps),
                               np.asarray(r.success))))
    wall = time.time() - t0
    # controller figures over the subtasks that ran (alive before the subtask)
    plans = np.concatenate([c.num_plans[m] for m, c, _, _ in stats])
    unreach = np.concatenate([c.num_unreachable[m] for m, c, _, _ in stats])
    trans = np.concatenate([c.num_transitions[m] for m, c, _, _ in stats])
    steps = np.concatenate([s[m] for m, _, s, _ in stats])
    ok = np.concatenate([o[m] for m, _, _, o in stats])
    tids = np.concatenate([c.task_id[m] for m, c, _, _ in stats])
    by_task = {}
    for t, o in zip(tids, ok):
        name = tasks.TASK_NAMES[int(t)]
        n, k = by_task.get(name, (0, 0))
        by_task[name] = (n + 1, k + int(o))
    report = {
        "checkpoint": os.path.abspath(ckpt), "scene": a.scene, "num_chains": a.chains, "seed": a.seed,
        "budget": a.budget, "d_s": a.d_s, "d_r": a.d_r, "subgoal_timeout": a.timeout,
        "num_subgoals": a.num_subgoals, "stride": a.stride,
        "sr": [round(float(x), 4) for x in res["sr"]], "avg_len": round(res["avg_len"], 4),
        "subtasks_run": int(len(plans)), "plans_per_subtask": float(plans.mean()),
        "unreachable_plan_share": float(unreach.sum() / max(plans.sum(), 1)),
        "transitions_per_subtask": float(trans.mean()), "steps_per_subtask": float(steps.mean()),
        "success_by_task": {n: {"attempts": v[0], "successes": v[1]} for n, v in sorted(by_task.items())},
        "wall_s": round(wall, 1),
    }
    emit_report(report, a.out)
    print(f"{a.chains} chains on scene {a.scene} in {wall:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
