"""Batched MJX control steps/s (physics + IK, no camera) at several batch sizes, compile time,
and the same scene stepped by native MuJoCo (`mujoco.mj_step` in a Python loop over envs), as
ratios from one run.

    python -m benchmarks.env_throughput [--batches 1,16,64,256] [--steps 20] [--scene A]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from clover_jax.envs.env import PlayTableEnv


def mjx_rate(env: PlayTableEnv, batch: int, steps: int) -> tuple[float, float]:
    """(compile seconds, control steps/s summed over the batch) for a scan of `steps` steps."""

    def run(states, actions):
        def body(st, a):
            return jax.vmap(env.step)(st, a), None

        return jax.lax.scan(body, states, actions)[0]

    reset = jax.jit(jax.vmap(env.reset))
    states = reset(jax.random.split(jax.random.PRNGKey(0), batch))
    actions = 0.3 * jax.random.uniform(jax.random.PRNGKey(1), (steps, batch, 7), minval=-1, maxval=1)
    f = jax.jit(run)
    t0 = time.perf_counter()
    compiled = f.lower(states, actions).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(states, actions))  # warm-up
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(states, actions))
    return compile_s, batch * steps / (time.perf_counter() - t0)


def native_rate(env: PlayTableEnv, batch: int, steps: int) -> float:
    """Control steps/s of native MuJoCo: n_substeps mj_step per env per control step, one thread."""
    m = env.mj_model
    datas = []
    for _ in range(batch):
        d = mujoco.MjData(m)
        d.qpos[env._arm_qadr] = env._home_qpos
        d.ctrl[:7] = env._home_qpos
        mujoco.mj_forward(m, d)
        datas.append(d)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        for d in datas:
            d.ctrl[:7] = env._home_qpos + 0.05 * rng.uniform(-1, 1, 7)
            for _ in range(env.config.n_substeps):
                mujoco.mj_step(m, d)
    return batch * steps / (time.perf_counter() - t0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="1,16,64,256")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--scene", default="A")
    args = p.parse_args(argv)
    env = PlayTableEnv(args.scene)
    native = native_rate(env, 16, 50)
    print(f"device: {jax.devices()[0].platform}; scene {args.scene}; {env.config.n_substeps} physics substeps per control step")
    print(f"native mujoco (python loop, 1 thread): {native:,.0f} control steps/s")
    print(f"{'B':>5} {'compile s':>10} {'mjx steps/s':>12} {'mjx/native':>11}")
    for b in [int(x) for x in args.batches.split(",")]:
        c, r = mjx_rate(env, b, args.steps)
        print(f"{b:>5} {c:>10.1f} {r:>12,.0f} {r / native:>11.3f}", flush=True)


if __name__ == "__main__":
    main()
