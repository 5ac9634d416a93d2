"""When does each reach test advance on the expert's own trajectory? An offline check of the
controller's advance rules (clover_jax.control.closed_loop), no simulation.

For scene-D validation task segments, a "plan" is made at frame t0 of the segment: sub-goals
g_k = t0 + stride (k + 1), k = 0..K-1 (clipped to the segment's last frame), exactly the oracle
planner's spacing. A replayed robot then visits the recorded frames at `speed` expert steps per
control step (frame t0 + floor(speed * n) at control step n = 1, 2, ...): speed 1 is the expert
itself, speed < 1 a policy that trails it. At every control step the rule's test runs with the IDM's
embeddings (the paper's pair: "cur" query now, "goal" query of the sub-goal; --query goal: the
goal query on both sides) and the index advances
at most once per step. Recorded per advance: the lag, frame now minus the sub-goal's frame (0: the
robot is at the sub-goal; < 0: it advanced before getting there).

Rules: "ds" D < D_S; "pass" also D(now, g_k+1) < D(now, g_k) (the last sub-goal: D < half the
plan's last step); "pass_dwell3" the same after at least 3 steps on a sub-goal; "open_loop" every
stride / speed steps (the fixed cadence that matches the replayed robot's speed would be stride /
speed; open loop's real cadence is stride, which is what the closed loop uses).

    python docs/results/pass_test/reach_on_expert_replay.py --idm checkpoints/policy_idm_pose_cpu \
        --data data/clover_rlds/1.0.0 --full_plans --out docs/results/pass_test/reach_on_expert_replay_idm_pose_full.json
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from clover_jax.data.loaders import FrameTable
from experiments.embedding_distance import (cosine_distance_np, depth_normalisation, embed_frames, load_policy,
                                            segment_episodes)


def replay(emb_cur, emb_goal, frames_of, t0, end, rule, *, d_s, stride, k, speed):
    """Lags (frame now - sub-goal frame) of each advance of one plan made at t0 in a segment
    ending at `end` (exclusive); emb_* indexed through frames_of (global frame -> row)."""
    goals = np.minimum(t0 + stride * (np.arange(k) + 1), end - 1)
    g_emb = emb_goal[frames_of[goals]]
    step = cosine_distance_np(np.r_[emb_goal[frames_of[[t0]]], g_emb[:-1]], g_emb)
    idx, on, lags, n = 0, 0, [], 0
    while idx < k:
        n += 1
        t = min(t0 + int(np.floor(speed * n)), end - 1)
        if n > 4 * k * stride / speed:  # stalled: no advance for a long time
            break
        e = emb_cur[frames_of[t]]
        d = cosine_distance_np(e, g_emb[idx])
        on += 1
        if rule == "open_loop":
            adv = on >= round(stride / speed)
        else:
            adv = d < d_s
            if rule.startswith("pass"):
                if idx + 1 < k:
                    adv |= cosine_distance_np(e, g_emb[idx + 1]) < d
                else:
                    adv |= d < 0.5 * step[idx]
            if rule == "pass_dwell3":
                adv &= on >= 3
        if adv:
            lags.append(t - goals[idx])
            idx, on = idx + 1, 0
    return lags, idx


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--idm", default="checkpoints/policy_idm_pose_cpu")
    ap.add_argument("--data", default="data/clover_rlds/1.0.0")
    ap.add_argument("--scene", default="D")
    ap.add_argument("--plans", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--d_s", type=float, default=0.02)
    ap.add_argument("--full_plans", action="store_true",
                    help="only plans whose K sub-goals all lie inside the segment (no clipped, repeated last frame)")
    ap.add_argument("--query", default="cur", choices=("cur", "goal"),
                    help="the current frame's query (the controller's reach_query); sub-goals always use 'goal'")
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    policy, params, meta, d = load_policy(a.idm, "idm", "--idm")
    size = int(policy.image_size)
    table = FrameTable.load(a.data, "validation", height=size, width=size, progress=False)
    scenes = np.asarray(table.episode_scene)[segment_episodes(table)]
    k, stride = 8, 5
    need = k * stride + 1 if a.full_plans else 2 * stride + 1
    segs = np.flatnonzero((scenes == a.scene) & (table.seg_end - table.seg_start >= need))
    rng = np.random.default_rng(a.seed)
    plans = []
    for _ in range(a.plans):
        g = int(rng.choice(segs))
        s, e = int(table.seg_start[g]), int(table.seg_end[g])
        plans.append((int(rng.integers(s, e - need + 1)), e))
    frames = np.unique(np.concatenate([np.arange(t0, e) for t0, e in plans]))
    frames_of = np.zeros(int(frames.max()) + 1, np.int64)
    frames_of[frames] = np.arange(len(frames))
    embs = embed_frames(policy, params, table, frames, ("cur", "goal"), depth_normalisation(meta, table),
                        progress=False)
    report = {"idm": d, "data": a.data, "scene": a.scene, "plans": a.plans, "seed": a.seed, "d_s": a.d_s,
              "full_plans": a.full_plans, "query": a.query, "segments": int(len(segs)),
              "stride": stride, "num_subgoals": k, "results": {}}
    for speed in (1.0, 0.7, 0.5):
        for rule in ("open_loop", "ds", "pass", "pass_dwell3"):
            lags, reached = [], []
            for t0, e in plans:
                lg, idx = replay(embs[a.query], embs["goal"], frames_of, t0, e, rule, d_s=a.d_s, stride=stride, k=k,
                                 speed=speed)
                lags += lg
                reached.append(idx)
            lags = np.asarray(lags)
            r = {"advances_per_plan": float(np.mean(reached)), "stalled_share": float(np.mean(np.asarray(reached) < k)),
                 "lag_mean": float(lags.mean()) if len(lags) else None,
                 "lag_quartiles": [float(x) for x in np.percentile(lags, [25, 50, 75])] if len(lags) else None,
                 "early_share": float(np.mean(lags < -1)) if len(lags) else None}
            report["results"][f"speed{speed:g}_{rule}"] = r
            print(f"speed {speed:g} {rule:12s} advances/plan {r['advances_per_plan']:.2f}  stalled "
                  f"{r['stalled_share']:.0%}  lag mean {r['lag_mean'] if r['lag_mean'] is None else round(r['lag_mean'], 2)}"
                  f"  quartiles {r['lag_quartiles']}  advanced > 1 frame early {r['early_share']}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
