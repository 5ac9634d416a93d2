"""Visual planner speed: train steps/s, compile time and peak memory; plan sampling cost per episode.

  python -m benchmarks.planner_speed [--preset cpu] [--batches 1,16,64] [--steps 10,20] [--loops python,unroll,scan]
                                     [--chunks 0,4]
  python -m benchmarks.planner_speed --preset paper --train_only --train_steps 2 --batch 2

Sampling: one plan = K future frames, classifier-free guidance (conditional and null branch in one
batched call), `steps` DDIM steps. Reported per episode: seconds per plan at each batch size B, so
batching pays when B = 16 costs less per episode than B = 1. Loops: "python" (one jitted DDIM step
called from Python), "unroll" (all steps traced into one program), "scan" (lax.scan). Chunks: the
sampler's micro-batch size (0: the whole batch in one call; c > 0: c episodes at a time under
lax.map, traced loops only). Random
weights: the cost does not depend on training. Numbers are for the machine this runs on; compare
ratios from one run.
"""
from __future__ import annotations

import argparse
import json
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.configs.overrides import apply_overrides
from clover_jax.configs.planner import PRESETS, get_config
from clover_jax.models.planner import build_planner, make_planner_loss
from clover_jax.training.step import make_train_fn
from clover_jax.training.train_state import create_train_state, make_optimizer


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _inputs(config, b: int, seed: int = 0):
    r = np.random.default_rng(seed)
    s, k = config.model.image_size, config.model.num_frames
    return {"cond_rgbd": r.uniform(-1, 1, (b, s, s, 4)).astype(np.float32),
            "frames_rgbd": r.uniform(-1, 1, (b, k, s, s, 4)).astype(np.float32),
            "lang_tokens": r.normal(size=(b, 32, 384)).astype(np.float32),
            "lang_mask": np.ones((b, 32), bool)}


def bench_train(config, planner, params, batch_size: int, steps: int) -> dict:
    tx, schedule = make_optimizer(config.optim, 1000)
    state = create_train_state(params, tx, jax.random.PRNGKey(1))
    train = make_train_fn(make_planner_loss(planner, config), tx, ema_decay=0.999, schedule=schedule)
    batch = {k: v[None] for k, v in _inputs(config, batch_size).items()}
    t0 = time.perf_counter()
    state, m = train(state, batch)
    jax.block_until_ready(m["loss"])
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = train(state, batch)
    jax.block_until_ready(m["loss"])
    dt = (time.perf_counter() - t0) / steps
    return {"batch": batch_size, "compile_plus_first_step_s": round(compile_s, 2), "step_s": round(dt, 3),
            "steps_per_s": round(1 / dt, 3), "clips_per_s": round(batch_size / dt, 2),
            "peak_rss_mb": round(_peak_rss_mb(), 1), "flow_weight": float(config.flow.weight)}


def bench_sample(config, planner, params, b: int, steps: int, loop: str, repeats: int, chunk: int = 0) -> dict:
    x = _inputs(config, b)
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    g = float(config.sample.guidance)
    if loop == "python":
        fn = lambda k: planner.sample(params, k, jnp.asarray(x["cond_rgbd"]), jnp.asarray(x["lang_tokens"]),
                                      jnp.asarray(x["lang_mask"]), num_steps=steps, guidance=g, loop="python")
    else:
        jitted = jax.jit(lambda k, c, t, m: planner.sample(params, k, c, t, m, num_steps=steps, guidance=g, loop=loop,
                                                           chunk=chunk))
        fn = lambda k: jitted(k, jnp.asarray(x["cond_rgbd"]), jnp.asarray(x["lang_tokens"]), jnp.asarray(x["lang_mask"]))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(keys))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(keys)
    jax.block_until_ready(out)
    dt = (time.perf_counter() - t0) / repeats
    return {"batch": b, "ddim_steps": steps, "loop": loop, "chunk": chunk, "compile_plus_first_s": round(first, 2),
            "plan_s": round(dt, 3), "s_per_episode": round(dt / b, 4)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu", choices=PRESETS)
    p.add_argument("--batches", default="1,16,64")
    p.add_argument("--steps", default="10,20")
    p.add_argument("--loops", default="python,unroll,scan")
    p.add_argument("--chunks", default="0", help="sampler micro-batch sizes to time (0: whole batch; traced loops)")
    p.add_argument("--batch", type=int, default=None, help="train batch (default: the preset's)")
    p.add_argument("--train_steps", type=int, default=5)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--train_only", action="store_true")
    p.add_argument("--sample_only", action="store_true")
    p.add_argument("--out", default="")
    args, rest = p.parse_known_args(argv)
    config = get_config(args.preset)
    apply_overrides(config, rest)
    planner = build_planner(config)
    t0 = time.perf_counter()
    params = planner.init(jax.random.PRNGKey(0))
    n_unet = sum(int(x.size) for x in jax.tree.leaves(params["params"]["unet"]))
    n_flow = sum(int(x.size) for x in jax.tree.leaves(params["params"]["flow"]))
    report = {"preset": args.preset, "device": str(jax.devices()[0]), "image_size": config.model.image_size,
              "num_frames": config.model.num_frames, "unet_params": n_unet, "flow_head_params": n_flow,
              "init_s": round(time.perf_counter() - t0, 2), "train": [], "sample": []}
    print(json.dumps({k: v for k, v in report.items() if k not in ("train", "sample")}), flush=True)
    if not args.sample_only:
        for w in (float(config.flow.weight), 0.0) if config.flow.weight > 0 else (0.0,):
            c = config.copy_and_resolve_references()
            c.flow.weight = w
            r = bench_train(c, planner, params, args.batch or int(config.train.batch_size), args.train_steps)
            report["train"].append(r)
            print(json.dumps(r), flush=True)
    if not args.train_only:
        for loop in [s for s in args.loops.split(",") if s]:
            for steps in [int(s) for s in args.steps.split(",") if s]:
                for b in [int(s) for s in args.batches.split(",") if s]:
                    for chunk in [int(s) for s in args.chunks.split(",") if s]:
                        if chunk and (loop == "python" or chunk >= b):
                            continue  # python loop: no micro-batches; chunk >= B is the whole batch
                        r = bench_sample(config, planner, params, b, steps, loop, args.repeats, chunk)
                        report["sample"].append(r)
                        print(json.dumps(r), flush=True)
    report["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
