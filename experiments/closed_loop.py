"""The trained feedback policy in closed loop (Algorithm 1) on the CALVIN chain protocol, with the
oracle planner (perfect sub-goals: how well policy + controller execute) or the learned diffusion
planner (CLOVER).

    python -m experiments.closed_loop --ckpt checkpoints/policy_idm_cpu --planner oracle --scene D --chains 32
    python -m experiments.closed_loop --planner diffusion --planner_ckpt checkpoints/planner_cpu --chains 32 \
        [--d_s 0.02 --d_r 1.0 --timeout 0 --budget 360 --batch 16 --max_plans_per_step 4] [--out report.json]

The oracle planner renders K=8 sub-goals at stride 5 from the scripted expert's future
(clover_jax.control.oracle_planner); the diffusion planner samples them (clover_jax.control.
diffusion_planner, held-out validation sentences); the controller is clover_jax.control.closed_loop.
Chains are the first N of the seed's fixed chain set (clover_jax.envs.chains), so runs with
different N share their first chains. Prints JSON: SR_1..SR_5 and the average length with 95%
bootstrap intervals over chains, per-task success, the env's failure counters, and controller
figures (plans per subtask, transitions, share of plans rejected by D_R).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

from experiments.reporting import EnvFailureCounter, closed_loop_summary, emit_report


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="checkpoints/policy_idm_cpu", help="IDM checkpoint (workdir, checkpoints/ or export)")
    p.add_argument("--planner", default="oracle", choices=("oracle", "diffusion"))
    p.add_argument("--planner_ckpt", default="checkpoints/planner_cpu", help="diffusion planner checkpoint")
    p.add_argument("--ddim_steps", type=int, default=None, help="diffusion planner DDIM steps (default: its checkpoint's)")
    p.add_argument("--guidance", type=float, default=None)
    p.add_argument("--max_plans_per_step", type=int, default=0, help="plan at most this many episodes per step (0: all)")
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
    p.add_argument("--failures", action="store_true",
                   help="classify every failed subtask (clover_jax.evaluation.failures) into the report")
    p.add_argument("--out", default="")
    p.add_argument("--no_progress", action="store_true")
    a = p.parse_args(argv)
    for name in ("chains", "batch", "budget", "num_subgoals", "stride"):
        if getattr(a, name) < 1:
            p.error(f"--{name} must be >= 1")
    if a.timeout < 0 or a.max_plans_per_step < 0:
        p.error("--timeout and --max_plans_per_step must be >= 0")

    from clover_jax.control.closed_loop import controller_from_checkpoint
    from clover_jax.control.oracle_planner import OraclePlanner
    from clover_jax.envs import chains as chains_lib
    from clover_jax.envs.env import EnvConfig, PlayTableEnv
    from clover_jax.envs.rollout import evaluate_chains
    from clover_jax.training.checkpoint import read_meta, resolve_checkpoint_dir

    ckpt = resolve_checkpoint_dir(a.ckpt, "--ckpt")
    size = int(read_meta(ckpt)["config"]["model"]["image_size"])
    chains = chains_lib.generate_chains(a.chains, seed=a.seed)  # bad N / seed fail here, before any compile
    planner_info = {}
    if a.planner == "diffusion":
        from clover_jax.control.diffusion_planner import check_planner_matches_policy, planner_from_checkpoint

        pdir = resolve_checkpoint_dir(a.planner_ckpt, "--planner_ckpt")
        kw = {k: v for k, v in (("num_steps", a.ddim_steps), ("guidance", a.guidance)) if v is not None}
        planner = planner_from_checkpoint(pdir, loop="scan", **kw)
        check_planner_matches_policy(planner, size)
        if planner.num_frames != a.num_subgoals:
            raise ValueError(f"--num_subgoals {a.num_subgoals} but the planner generates {planner.num_frames} frames")
        planner_info.update(planner_checkpoint=os.path.abspath(pdir), ddim_steps=planner.num_steps,
                            guidance=planner.guidance)
    env = PlayTableEnv(a.scene, EnvConfig(image_size=size))
    if a.planner == "oracle":
        planner = OraclePlanner(env, num_frames=a.num_subgoals, stride=a.stride)
    ctrl = controller_from_checkpoint(ckpt, planner, a.num_subgoals, d_s=a.d_s, d_r=a.d_r, subgoal_timeout=a.timeout,
                                      max_plans_per_step=a.max_plans_per_step)

    stats = []
    counter = EnvFailureCounter(chain_len=len(chains[0].tasks))

    def on_subtask(r, alive):
        stats.append((np.asarray(alive), jax.device_get(r.controller), np.asarray(r.steps), np.asarray(r.success)))
        counter(r, alive)

    t0 = time.time()
    res = evaluate_chains(env, ctrl, chains, jax.random.PRNGKey(a.seed), budget=a.budget, batch_size=a.batch,
                          progress=not a.no_progress, on_subtask=on_subtask, track=a.failures)
    wall = time.time() - t0
    # controller figures over the subtasks that ran (alive before the subtask)
    plans = np.concatenate([c.num_plans[m] for m, c, _, _ in stats])
    unreach = np.concatenate([c.num_unreachable[m] for m, c, _, _ in stats])
    trans = np.concatenate([c.num_transitions[m] for m, c, _, _ in stats])
    steps = np.concatenate([s[m] for m, _, s, _ in stats])
    report = closed_loop_summary(
        res["num_successes"], chains, seed=a.seed, planner=a.planner, checkpoint=os.path.abspath(ckpt),
        failure_counters=counter.counters(), steps=res["steps"],
        extra={**planner_info, "scene": a.scene, "budget": a.budget, "batch": a.batch, "d_s": a.d_s, "d_r": a.d_r,
               "subgoal_timeout": a.timeout, "num_subgoals": a.num_subgoals, "stride": a.stride,
               "max_plans_per_step": a.max_plans_per_step, "subtasks_run": int(len(plans)),
               "plans_per_subtask": float(plans.mean()),
               "unreachable_plan_share": float(unreach.sum() / max(plans.sum(), 1)),
               "transitions_per_subtask": float(trans.mean()), "steps_per_subtask": float(steps.mean()),
               "wall_s": round(wall, 1), "chain_successes": [int(x) for x in res["num_successes"]]})
    if a.failures:
        from clover_jax.evaluation.failures import failure_table

        report["failure_analysis"] = failure_table([(r["task"], r["mode"], r["wrong_object"]) for r in res["failures"]])
        report["failure_records"] = res["failures"]
    emit_report(report, a.out)
    print(f"{a.chains} chains on scene {a.scene} in {wall:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
