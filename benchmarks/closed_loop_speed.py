"""Closed-loop control steps/s at several batch sizes, where the time goes, and the batching gain.

    python -m benchmarks.closed_loop_speed [--batches 1,16] [--steps 20] [--planner oracle|diffusion]
        [--max_plans_per_step 0] [--ckpt checkpoints/policy_idm_cpu] [--planner_ckpt checkpoints/planner_cpu]
        [--no_oracle_memory]

For each batch size B it times, on scene D at the policy's image size, each piece as its own
compiled program (median of 3 runs after a warm-up):
  physics   B env steps without rendering (MJX physics + IK)
  render    B RGB-D frames of the ray-cast camera
  policy    the IDM's two embeddings + action heads for B (current, goal) pairs
  planner   one plan (K sub-goals) for B episodes
  loop      `--steps` steps of the whole batched closed loop (Algorithm 1 + env), as run by the
            chain protocol: control steps/s = B * steps / seconds
and prints the ratio of batched loop throughput to B x the B = 1 throughput (the gain of running
episodes together rather than one at a time through the same compiled models). Figures print
as a table and JSON; compare ratios from one run (this machine is noisy).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.configs import defaults


def _time(fn, *args, repeats: int = 3) -> tuple[float, float]:
    """(compile + first run seconds, median seconds of `repeats` further runs)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return first, statistics.median(runs)


def measure(batch: int, steps: int, a) -> dict:
    from clover_jax.control.closed_loop import controller_from_checkpoint, env_config_from_checkpoint
    from clover_jax.control.oracle_planner import OraclePlanner
    from clover_jax.data.loaders import normalize_policy_frames
    from clover_jax.envs import tasks
    from clover_jax.envs.env import InitialCondition, PlayTableEnv
    from clover_jax.envs.rollout import rollout_subtask
    from clover_jax.training.checkpoint import resolve_checkpoint_dir

    ckpt = resolve_checkpoint_dir(a.ckpt, "--ckpt")
    env = PlayTableEnv("D", env_config_from_checkpoint(ckpt, "--ckpt"))
    if a.planner == "oracle":
        planner = OraclePlanner(env, num_frames=8, stride=5, memory=a.oracle_memory)
    else:
        from clover_jax.control.diffusion_planner import planner_from_checkpoint

        planner = planner_from_checkpoint(a.planner_ckpt, loop="scan", num_steps=a.ddim_steps, chunk=a.chunk)
    ctrl = controller_from_checkpoint(ckpt, planner, 8, d_s=0.02, d_r=1.0,
                                      max_plans_per_step=a.max_plans_per_step)
    cond = InitialCondition.from_numeric(dict(led=0, lightbulb=0, slider="right", drawer="closed",
                                              block_location=[0, 1, 2]))
    states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), batch), cond)
    actions = 0.3 * jax.random.uniform(jax.random.PRNGKey(1), (batch, 7), minval=-1, maxval=1)
    tid = jnp.full((batch,), tasks.task_index("open_drawer"), jnp.int32)
    out = {"batch": batch}

    blind = PlayTableEnv("D", dataclasses.replace(env.config, image_size=0))
    blind_states = jax.jit(jax.vmap(blind.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), batch), cond)
    _, out["physics_s"] = _time(jax.jit(jax.vmap(blind.step)), blind_states, actions)
    render = jax.jit(jax.vmap(lambda d, info: env.camera.render(env.mjx_model, d, env.geom_rgba(info))))
    _, out["render_s"] = _time(render, states.data, states.info)
    rgb, depth = states.obs["rgb"], states.obs["depth"]

    def policy(rgb, depth):  # the controller's per-step policy work: both queries of the frame, the heads
        p = ctrl.params["policy"]
        e_cur, e_goal = ctrl.policy.embed_both(p, *normalize_policy_frames(rgb, depth, ctrl.norm))
        # a motion IDM's earlier embedding comes from the controller's history: no encoder work
        e_prev = e_cur if ctrl.policy.motion_offset else None
        return ctrl.policy.predict_action_from_embeddings(p, e_cur, e_goal, e_prev=e_prev)

    _, out["policy_s"] = _time(jax.jit(policy), rgb, depth)
    keys = jax.random.split(jax.random.PRNGKey(2), batch)
    if getattr(planner, "has_memory", False):  # as evaluate runs it: a plan continues each episode's memory
        memory = jax.jit(planner.init_memory)(tid, states)
        plan = jax.jit(lambda params, t, st, k, m: planner.plan(params, t, st, k, memory=m))
        _, out["planner_s"] = _time(plan, planner.params, tid, states, keys, memory)
    else:
        _, out["planner_s"] = _time(jax.jit(planner.plan), planner.params, tid, states, keys)
    loop = jax.jit(lambda st, key: rollout_subtask(env, ctrl, tid, st, budget=steps, rng=key).steps)
    out["loop_compile_s"], out["loop_s"] = _time(loop, states, keys)
    out["loop_steps_per_s"] = batch * steps / out["loop_s"]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", default="1,16")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--planner", default="oracle", choices=("oracle", "diffusion"))
    p.add_argument("--ddim_steps", type=int, default=5)
    p.add_argument("--max_plans_per_step", type=int, default=0)
    p.add_argument("--chunk", type=int, default=0, help="diffusion planner: episodes per sampler micro-batch (0: all)")
    p.add_argument("--ckpt", default=defaults.IDM_CHECKPOINT)
    p.add_argument("--planner_ckpt", default=defaults.PLANNER_CHECKPOINT)
    p.add_argument("--no_oracle_memory", dest="oracle_memory", action="store_false",
                   help="the memoryless oracle planner (evaluate's control.oracle_memory=False)")
    a = p.parse_args(argv)
    batches = [int(x) for x in a.batches.split(",")]
    if min(batches) < 1 or a.steps < 1:
        p.error("batch sizes and --steps must be >= 1")
    rows = [measure(b, a.steps, a) for b in batches]
    base = next((r for r in rows if r["batch"] == 1), None)
    print(f"device {jax.devices()[0].platform}, planner {a.planner}, {a.steps} loop steps, "
          f"max_plans_per_step {a.max_plans_per_step}, oracle memory {a.oracle_memory}")
    print("| B | physics s | render s | policy s | planner s (one plan) | loop steps/s | gain vs B x (B=1) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        if base:
            r["batching_gain"] = r["loop_steps_per_s"] / base["loop_steps_per_s"]
        gain = f"{r['batching_gain']:.2f}" if base else "-"
        print(f"| {r['batch']} | {r['physics_s']:.3f} | {r['render_s']:.3f} | {r['policy_s']:.3f} | "
              f"{r['planner_s']:.3f} | {r['loop_steps_per_s']:.1f} | {gain} |")
    print(json.dumps({"planner": a.planner, "steps": a.steps, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
