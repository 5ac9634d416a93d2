"""Synthetic policy data: coloured squares on a table, one of which moves; action = its displacement.

Policy batch interface (what every policy data source yields; the real demonstration loader
will yield the same):
  rgb_cur, rgb_goal      [B, H, W, 3] float32 in [-1, 1]
  depth_cur, depth_goal  [B, H, W, 1] float32, normalised: (depth - depth_mean) / depth_std
  action                 [B, 7] float32: 6-D relative action (each in [-1, 1]), then the gripper
                         in {-1, +1} (+1 = open)
  lang_emb               [B, 384] float32 instruction embedding (used by the BC baseline only)
  rgb_prev, depth_prev   an earlier frame (read only by an IDM with model.motion_offset > 0; here
                         the agent square a random small step back, which the action ignores)
A data source has `batches_from(start_step) -> iterator` of such dicts (numpy), where item n of
batches_from(0) is the batch of optimizer step n, and `statistics() -> dict` (JSON-able; saved in
checkpoints).

The synthetic scene: a background with a depth gradient, `num_distractors` static squares, and
an "agent" square. Between the current and the goal frame the agent square moves by (dx, dy),
changes depth by dz and half-size by ds; the goal square is hollow when the gripper is open.
action[:6] = (dx / max_shift, dy / max_shift, dz / max_dz, ds / max_ds, 0, 0), action[6] = +-1.
Edges are anti-aliased so sub-pixel displacements are visible. lang_emb is a fixed random unit
vector per (motion octant, gripper) pair, so a goal-less BC policy can learn a coarse action.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

DEPTH_MEAN = 0.9
DEPTH_STD = 0.3
LANG_DIM = 384


def _square_masks(cy, cx, half, size):
    """Soft masks [B, S, S] of axis-aligned squares, centre (cy, cx) and half-size `half` in pixels."""
    coords = np.arange(size, dtype=np.float32) + 0.5
    my = np.clip(half[:, None] + 0.5 - np.abs(coords[None] - cy[:, None]), 0.0, 1.0)
    mx = np.clip(half[:, None] + 0.5 - np.abs(coords[None] - cx[:, None]), 0.0, 1.0)
    return my[:, :, None] * mx[:, None, :]


def _paint(img, mask, value):
    """img [B,S,S,C] <- blend towards value [B,C] with mask [B,S,S]."""
    m = mask[..., None]
    return img * (1.0 - m) + value[:, None, None, :] * m


class SyntheticMovingSquares:
    """Deterministic synthetic IDM/BC batches; see the module docstring for the batch format."""

    def __init__(self, image_size: int, batch_size: int, seed: int = 0, num_distractors: int = 2,
                 lang_dim: int = LANG_DIM):
        self.image_size = int(image_size)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.num_distractors = int(num_distractors)
        s = float(self.image_size)
        self.max_shift = 0.2 * s
        self.max_dz = 0.2
        self.max_ds = 0.04 * s
        table = np.random.default_rng([self.seed, 7]).normal(size=(16, lang_dim)).astype(np.float32)
        self.lang_table = table / np.linalg.norm(table, axis=1, keepdims=True)

    def statistics(self) -> dict:
        return {"source": "synthetic_moving_squares", "depth_mean": DEPTH_MEAN, "depth_std": DEPTH_STD,
                "action_scale": [self.max_shift, self.max_shift, self.max_dz, self.max_ds, 1.0, 1.0],
                "image_size": self.image_size, "seed": self.seed}

    def batch_at(self, index: int) -> dict:
        """The batch for step `index` (a pure function of seed and index)."""
        rng = np.random.default_rng([self.seed, int(index)])
        b, s = self.batch_size, self.image_size
        f32 = np.float32
        ys = (np.arange(s, dtype=f32) + 0.5) / s
        bg_rgb = rng.uniform(-0.9, -0.3, size=(b, 3)).astype(f32)
        rgb = np.broadcast_to(bg_rgb[:, None, None, :], (b, s, s, 3)).copy()
        tilt = rng.uniform(0.2, 0.4, size=(b,)).astype(f32)
        depth = np.broadcast_to((1.2 - tilt[:, None] * ys[None])[:, :, None, None], (b, s, s, 1)).astype(f32).copy()
        for _ in range(self.num_distractors):
            half = rng.uniform(0.06, 0.12, size=b).astype(f32) * s
            cy, cx = (rng.uniform(0.1, 0.9, size=(2, b)).astype(f32) * s)
            m = _square_masks(cy, cx, half, s)
            rgb = _paint(rgb, m, rng.uniform(-1.0, 1.0, size=(b, 3)).astype(f32))
            depth = _paint(depth, m, rng.uniform(0.8, 1.0, size=(b, 1)).astype(f32))
        half0 = rng.uniform(0.08, 0.14, size=b).astype(f32) * s
        dy, dx = rng.uniform(-1.0, 1.0, size=(2, b)).astype(f32)
        dz, ds = rng.uniform(-1.0, 1.0, size=(2, b)).astype(f32)
        margin = 0.14 * s + 0.04 * s + 1.0
        lo, hi = margin + self.max_shift * np.maximum(0, -np.stack([dy, dx])), s - margin - self.max_shift * np.maximum(0, np.stack([dy, dx]))
        cy0, cx0 = lo + rng.uniform(0.0, 1.0, size=(2, b)).astype(f32) * (hi - lo)
        z0 = rng.uniform(0.45, 0.75, size=(b, 1)).astype(f32)
        colour = rng.uniform(0.3, 1.0, size=(b, 3)).astype(f32) * rng.choice([-1.0, 1.0], size=(b, 3)).astype(f32)
        colour[:, 0] = np.abs(colour[:, 0])  # always a visible red component
        gripper = rng.choice([-1.0, 1.0], size=b).astype(f32)
        open_prev = rng.choice([-1.0, 1.0], size=b).astype(f32)

        def frame(cy, cx, half, z, grip):
            m = _square_masks(cy, cx, half, s)
            hole = _square_masks(cy, cx, half * 0.45, s) * (grip > 0)[:, None, None]
            m_full = m
            m = m * (1.0 - hole)
            im = _paint(rgb, m, colour)
            de = _paint(depth, m_full, z)
            return im, de

        rgb_cur, depth_cur = frame(cy0, cx0, half0, z0, open_prev)
        vy, vx = rng.uniform(-1.0, 1.0, size=(2, b)).astype(f32) * 0.04 * s  # the square's recent motion
        rgb_prev, depth_prev = frame(cy0 - vy, cx0 - vx, half0, z0, open_prev)
        rgb_goal, depth_goal = frame(cy0 + dy * self.max_shift, cx0 + dx * self.max_shift, half0 + ds * self.max_ds,
                                     z0 + dz[:, None] * self.max_dz, gripper)
        action = np.stack([dx, dy, dz, ds, np.zeros_like(dx), np.zeros_like(dx), gripper], axis=1).astype(f32)
        octant = (np.floor((np.arctan2(dy, dx) + np.pi) / (2 * np.pi) * 8).astype(np.int64) % 8)
        lang = self.lang_table[octant * 2 + (gripper > 0)]
        norm = lambda d: ((d - DEPTH_MEAN) / DEPTH_STD).astype(f32)
        return {"rgb_cur": np.clip(rgb_cur, -1, 1).astype(f32), "depth_cur": norm(depth_cur),
                "rgb_goal": np.clip(rgb_goal, -1, 1).astype(f32), "depth_goal": norm(depth_goal),
                "rgb_prev": np.clip(rgb_prev, -1, 1).astype(f32), "depth_prev": norm(depth_prev),
                "action": action, "lang_emb": lang.astype(f32), "goal_steps": np.ones(b, f32),
                "gripper_open_cur": (open_prev > 0).astype(f32)}

    def batches_from(self, start_step: int = 0) -> Iterator[dict]:
        step = int(start_step)
        while True:
            yield self.batch_at(step)
            step += 1
