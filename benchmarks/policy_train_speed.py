"""Policy training speed: train steps/s and peak memory (max RSS) at a preset (default cpu).

  python -m benchmarks.policy_train_speed [--preset cpu] [--model idm|bc] [--calls 3] [--config.x=y ...]

Times `--calls` jit calls of `train.steps_per_call` scanned steps each on pre-made synthetic
batches (data generation excluded; it runs in a background thread during real training), after
one warm-up call that compiles. Prints one JSON line; cores_used (CPU seconds / wall seconds)
shows how much of the machine the run actually got when others share it.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import jax
import numpy as np

from clover_jax.configs.overrides import apply_overrides
from clover_jax.configs.policy import PRESETS, get_config
from clover_jax.data.synthetic import SyntheticMovingSquares
from clover_jax.models.policy import build_policy, make_policy_loss
from clover_jax.training.step import make_mesh, make_train_fn, replicate, shard_batch
from clover_jax.training.train_state import create_train_state, make_optimizer


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="cpu", choices=PRESETS)
    p.add_argument("--model", default="idm", choices=("idm", "bc"))
    p.add_argument("--calls", type=int, default=3)
    args, rest = p.parse_known_args(sys.argv[1:] if argv is None else argv)
    config = get_config(args.preset)
    config.model.kind = args.model
    apply_overrides(config, rest)

    policy = build_policy(config)
    mesh = make_mesh()
    tx, schedule = make_optimizer(config.optim, config.train.num_steps)
    params = policy.init(jax.random.PRNGKey(0))
    n_params = sum(int(x.size) for x in jax.tree.leaves(params))
    state = replicate(create_train_state(params, tx, jax.random.PRNGKey(1)), mesh)
    train_fn = make_train_fn(make_policy_loss(policy, config.loss, config.get("augment")), tx, ema_decay=config.ema.decay,
                             ema_every=config.ema.every, schedule=schedule, mesh=mesh)
    s = config.train.steps_per_call
    data = SyntheticMovingSquares(config.model.image_size, config.train.batch_size, num_distractors=config.data.num_distractors)
    items = [data.batch_at(i) for i in range(s)]
    stacked = shard_batch({k: np.stack([b[k] for b in items]) for k in items[0]}, mesh)

    t0 = time.perf_counter()
    state, m = train_fn(state, stacked)
    jax.block_until_ready(m["loss"])
    compile_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), _cpu_seconds()
    for _ in range(args.calls):
        state, m = train_fn(state, stacked)
    jax.block_until_ready(m["loss"])
    dt, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    sps = args.calls * s / dt
    n_steps = args.calls * s
    out = {"preset": args.preset, "model": args.model, "params": n_params, "image_size": config.model.image_size,
           "batch_size": config.train.batch_size, "steps_per_call": s, "devices": jax.local_device_count(),
           "first_call_s": round(compile_s, 2), "steps_per_sec": round(sps, 3),
           "examples_per_sec": round(sps * config.train.batch_size, 1),
           "est_10k_steps_min": round(10_000 / sps / 60, 1),
           # CPU time per step / wall time per step: how many cores this process really got
           # (below the core count when the machine is shared, which slows steps_per_sec)
           "cpu_s_per_step": round(cpu / n_steps, 3), "cores_used": round(cpu / dt, 2),
           "cores": os.cpu_count(),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
