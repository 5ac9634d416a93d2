"""Plans from the committed diffusion planner on fresh env frames: the visual half of CLOVER, no dataset needed.

    python -m experiments.plan_demo --planner_ckpt checkpoints/planner_cpu --scene D --chains 4 --out outputs/demo/plans

For the first `--chains` chains of the evaluation set (seed 0) on scene D: reset the env to the
chain's start, plan K sub-goals for its first task with the task's held-out validation sentence,
and save `<i>_<task>.gif` (conditioning frame, then the plan: RGB beside depth) plus one grid PNG.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.configs import defaults


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--planner_ckpt", default=defaults.PLANNER_CHECKPOINT)
    p.add_argument("--scene", default="D")
    p.add_argument("--chains", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/demo/plans")
    a = p.parse_args(argv)

    from clover_jax import visualize
    from clover_jax.control.diffusion_planner import planner_from_checkpoint
    from clover_jax.envs import chains as chains_lib
    from clover_jax.envs import tasks
    from clover_jax.envs.env import EnvConfig, InitialCondition, PlayTableEnv

    chains = chains_lib.generate_chains(a.chains, seed=a.seed)
    planner = planner_from_checkpoint(a.planner_ckpt, loop="scan")
    env = PlayTableEnv(a.scene, EnvConfig(image_size=planner.image_size))
    conds = [InitialCondition.from_numeric(chains_lib.numeric_state(c.initial_state)) for c in chains]
    cond = jax.tree.map(lambda *x: jnp.stack(x), *conds)
    t0 = time.time()
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(a.seed), len(chains)), cond)
    task_ids = jnp.asarray([tasks.task_index(c.tasks[0]) for c in chains], jnp.int32)
    plan = jax.jit(planner.plan)(planner.params, task_ids, states, jax.random.split(jax.random.PRNGKey(a.seed + 1), len(chains)))
    rgb, depth = np.asarray(plan["rgb"]), np.asarray(plan["depth"])
    obs_rgb, obs_d = np.asarray(states.obs["rgb"]), np.asarray(states.obs["depth"])
    lo, hi = planner.norm["depth_lo"], planner.norm["depth_hi"]
    os.makedirs(a.out, exist_ok=True)
    for i, c in enumerate(chains):
        visualize.save_gif(os.path.join(a.out, f"{i}_{c.tasks[0]}.gif"),
                           visualize.plan_animation(obs_rgb[i], obs_d[i], rgb[i], depth[i], depth_range=(lo, hi)))
    visualize.save_png(os.path.join(a.out, "plans.png"),
                       visualize.plan_grid(obs_rgb, obs_d, rgb, depth, depth_range=(lo, hi)))
    for i, c in enumerate(chains):
        print(f"chain {i}: '{planner.sentences[int(task_ids[i])]}' ({c.tasks[0]}) -> {a.out}/{i}_{c.tasks[0]}.gif")
    print(f"{len(chains)} plans in {time.time() - t0:.0f} s (compile included)", file=sys.stderr)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
