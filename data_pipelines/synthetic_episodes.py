"""Synthetic episodes in the producer interface of data_pipelines.rlds_dataset (tests, benchmarks).

Images are a smooth table-like background with a few moving coloured boxes, so PNG sizes are
roughly those of rendered scenes (not incompressible noise); depth is a tilted plane with boxes
closer to the camera. Everything is a pure function of (seed, index).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from clover_jax.language import all_tasks, train_instructions


def synthetic_episode(index: int, *, height: int, width: int, num_steps: int = 60, seed: int = 0,
                      scene: str = "A", num_tasks: int = 1) -> dict:
    """One episode dict (rgb uint8 [T,H,W,3], depth float32 [T,H,W], ...; see rlds_dataset)."""
    rng = np.random.default_rng([seed, index])
    tasks_all = all_tasks()
    tasks = [tasks_all[int(i)] for i in rng.integers(0, len(tasks_all), size=num_tasks)]
    T = int(num_steps)
    ys = (np.arange(height, dtype=np.float32) + 0.5) / height
    xs = (np.arange(width, dtype=np.float32) + 0.5) / width
    base = np.stack([0.55 + 0.2 * ys[:, None] + 0.0 * xs, 0.45 + 0.1 * xs[None, :] + 0.0 * ys[:, None],
                     0.35 + 0.0 * xs[None, :] + 0.1 * ys[:, None]], -1)
    depth0 = (1.3 - 0.4 * ys[:, None] + 0.0 * xs[None, :]).astype(np.float32)
    n_box = 3
    pos0 = rng.uniform(0.2, 0.8, size=(n_box, 2))
    vel = rng.uniform(-0.006, 0.006, size=(n_box, 2))
    half = rng.uniform(0.06, 0.12, size=n_box)
    col = rng.uniform(0.0, 1.0, size=(n_box, 3))
    z = rng.uniform(0.6, 1.0, size=n_box)
    t = np.arange(T)[:, None, None]
    rgb = np.broadcast_to(base, (T, height, width, 3)).copy()
    depth = np.broadcast_to(depth0, (T, height, width)).copy()
    for b in range(n_box):
        cy = pos0[b, 0] + vel[b, 0] * t
        cx = pos0[b, 1] + vel[b, 1] * t
        m = (np.abs(ys[None, :, None] - cy) < half[b]) & (np.abs(xs[None, None, :] - cx) < half[b])
        rgb[m] = col[b]
        depth[m] = z[b]
    rgb = np.clip(rgb * 255 + rng.normal(0, 2, size=rgb.shape), 0, 255).astype(np.uint8)
    depth = (depth + rng.normal(0, 1e-3, size=depth.shape)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(T, 7)).astype(np.float32)
    action[:, 6] = np.where(np.arange(T) < T // 2, 1.0, -1.0)
    bounds = [int(round(i * T / num_tasks)) for i in range(num_tasks)]
    instr = [train_instructions(k)[int(rng.integers(0, len(train_instructions(k))))] for k in tasks]
    ep = {"rgb": rgb, "depth": depth,
          "robot_obs": rng.normal(size=(T, 15)).astype(np.float32),
          "scene_obs": rng.normal(size=(T, 24)).astype(np.float32),
          "action": action, "task": tasks[0], "scene": scene, "seed": int(seed),
          "episode_id": f"{scene}-{seed}-{index}"}
    if num_tasks == 1:
        ep["instruction"] = instr[0]
    else:
        ep.update(tasks=tasks, task_boundaries=bounds, instruction=instr)
    return ep


def synthetic_episodes(n: int, *, height: int, width: int, num_steps: int = 60, seed: int = 0, scene: str = "A",
                       multi_every: int = 3, start: int = 0) -> Iterator[dict]:
    """Episodes start..n-1; every `multi_every`-th is a 2-task sequence (0: never)."""
    for i in range(start, n):
        k = 2 if multi_every and i % multi_every == multi_every - 1 else 1
        yield synthetic_episode(i, height=height, width=width, num_steps=num_steps, seed=seed, scene=scene,
                                num_tasks=k)


class HashEncoder:
    """A deterministic stand-in for the MiniLM encoder (tests): same output dict and shapes.

    encode(list[str]) -> tokens float32 [B, L, 384], mask bool [B, L], pooled float32 [B, 384]
    (unit norm), derived from a hash of each sentence.
    """

    def __init__(self, max_length: int = 32, dim: int = 384):
        self.max_length, self.dim = max_length, dim

    def encode(self, sentences):
        import zlib

        out = {"tokens": [], "mask": [], "pooled": []}
        for s in ([sentences] if isinstance(sentences, str) else sentences):
            r = np.random.default_rng(zlib.crc32(s.encode()))
            n = min(len(s.split()) + 2, self.max_length)
            tok = r.normal(size=(self.max_length, self.dim)).astype(np.float32)
            mask = np.arange(self.max_length) < n
            tok[~mask] = 0
            p = tok[mask].mean(0)
            out["tokens"].append(tok)
            out["mask"].append(mask)
            out["pooled"].append((p / np.linalg.norm(p)).astype(np.float32))
        return {k: np.stack(v) for k, v in out.items()}
