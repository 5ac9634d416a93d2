"""Demonstration-data throughput: writer episodes/s, MB on disk per 1k episodes, loader batches/s.

  .venv/bin/python -m benchmarks.loader_throughput [--episodes 64] [--size 64] [--steps 60] [--workdir DIR]

Writes synthetic episodes (data_pipelines.synthetic_episodes; smooth images with moving boxes,
so PNG sizes are realistic) with a hash stand-in for the sentence encoder (MiniLM time excluded),
then measures:
  * write episodes/s and bytes per episode -> MB per 1k episodes;
  * FrameTable decode (episodes/s), once per split;
  * PlannerClipLoader (B=32, K=8, stride 5) and PolicyPairLoader (B=128, k_max=5) batches/s,
    through batches_from (prefetch thread) after a warm-up;
  * for comparison, a grain MapDataset over the TFDS data source that decodes one episode
    record per sample (what per-record loading would cost), policy pairs B=128, if grain is installed.
Prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time

import numpy as np

from clover_jax.data.loaders import FrameTable, PlannerClipLoader, PolicyPairLoader
from data_pipelines.rlds_dataset import write_split
from data_pipelines.synthetic_episodes import HashEncoder, synthetic_episodes


def _rate(it, n):
    next(it)  # warm-up
    t = time.perf_counter()
    for _ in range(n):
        next(it)
    return n / (time.perf_counter() - t)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--batches", type=int, default=30)
    p.add_argument("--workdir", default=None)
    p.add_argument("--data", default=None, help="time the loaders on this existing dataset (train split) instead")
    a = p.parse_args(argv)
    if a.data:
        return real_data(a.data, a.batches)
    root = a.workdir or tempfile.mkdtemp(prefix="loader_bench_")
    path = os.path.join(root, "clover_rlds", "1.0.0")
    shutil.rmtree(path, ignore_errors=True)
    S = a.size
    t = time.perf_counter()
    eps = list(synthetic_episodes(a.episodes, height=S, width=S, num_steps=a.steps))
    t_gen = time.perf_counter() - t
    summ = write_split(path, "train", eps, height=S, width=S, episodes_per_shard=32, encoder=HashEncoder(),
                       progress=False)
    del eps
    out = {"size": S, "episodes": a.episodes, "steps": a.steps,
           "synthetic_gen_s": round(t_gen, 2),
           "write_episodes_per_s": round(summ["episodes_per_s"], 2),
           "write_frames_per_s": round(summ["steps_written"] / summ["seconds"], 1),
           "mb_per_1k_episodes": round(summ["bytes"] / a.episodes * 1000 / 2**20, 1),
           "raw_mb_per_1k_episodes": round(a.steps * S * S * (3 + 4) * 1000 / 2**20, 1)}
    t = time.perf_counter()
    table = FrameTable.load(path, "train", height=S, width=S)
    out["decode_episodes_per_s"] = round(a.episodes / (time.perf_counter() - t), 1)
    out["table_mb"] = round((table.rgb.nbytes + table.depth.nbytes) / 2**20, 1)
    planner = PlannerClipLoader(table, 32, num_frames=8, stride=5, encoder=HashEncoder())
    policy = PolicyPairLoader(table, 128, k_max=5)
    out["planner_B32_batches_per_s"] = round(_rate(planner.batches_from(0), a.batches), 1)
    out["policy_B128_batches_per_s"] = round(_rate(policy.batches_from(0), a.batches), 1)
    try:
        import grain
        import tensorflow_datasets as tfds
    except ImportError:
        grain = None
    if grain is not None:
        src = tfds.builder_from_directory(path).as_data_source("train")

        def pair(ex, rng=np.random.default_rng(0)):
            steps = list(ex["steps"])
            t0 = int(rng.integers(0, len(steps) - 1))
            g = min(t0 + int(rng.integers(1, 6)), len(steps) - 1)
            return {"rgb_cur": steps[t0]["observation"]["rgb"].astype(np.float32) / 127.5 - 1,
                    "rgb_goal": steps[g]["observation"]["rgb"].astype(np.float32) / 127.5 - 1,
                    "action": steps[t0]["action"]}

        ds = grain.MapDataset.source(src).shuffle(seed=0).repeat().map(pair).batch(128)
        it = iter(ds)
        out["grain_per_record_policy_B128_batches_per_s"] = round(_rate(it, 3), 2)
    if a.workdir is None:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps(out))


def real_data(path: str, batches: int) -> None:
    """Decode time and loader batches/s on an existing dataset (e.g. the generated one)."""
    t = time.perf_counter()
    table = FrameTable.load(path, "train")
    dt = time.perf_counter() - t
    n_frames = len(table.rgb)
    out = {"path": path, "frames": n_frames, "decode_s": round(dt, 1), "decode_frames_per_s": round(n_frames / dt, 1),
           "table_mb": round((table.rgb.nbytes + table.depth.nbytes) / 2**20, 1)}
    planner = PlannerClipLoader(table, 32, num_frames=8, stride=5)
    policy = PolicyPairLoader(table, 64, k_max=5)
    out["planner_B32_batches_per_s"] = round(_rate(planner.batches_from(0), batches), 1)
    out["policy_B64_batches_per_s"] = round(_rate(policy.batches_from(0), batches), 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
