"""P(close) of an IDM on the scene-D demonstrations where a held block must stay held (rotations)
and where it must be let go (places, stacks): per segment, the lowest P(close) over the held window
and over the release window. A gripper hysteresis with open threshold o keeps a closed gripper
closed while P(close) >= o, so o drops a rotation where the held window's minimum falls below it
and lets a place go where the release window's minimum does. Ad-hoc check (stop 38).

    python docs/results/gripper_state/pclose_windows.py --ckpt checkpoints/policy_idm_self_cpu \
        --out docs/results/gripper_state/pclose_windows_idm_self.json

Goal: the frame `k` steps ahead (the segment's last frame where fewer remain), as an oracle
sub-goal about one cadence ahead. Held window: anchors whose recorded command is "close" and
stays so until the goal, in rotate_* segments, after the first 5 closed frames (the grasp).
Release window: the anchors from 3 frames before the segment's last close->open switch to 5 after,
in place_* / stack_* segments.
"""
import argparse
import json

import numpy as np


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--ckpt", default="checkpoints/policy_idm_self_cpu")
    p.add_argument("--data", default="data/clover_rlds/1.0.0")
    p.add_argument("--k", type=int, default=5)
    p.add_argument("--out", default="")
    a = p.parse_args()
    import jax
    import jax.numpy as jnp

    from clover_jax.data.loaders import FrameTable
    from clover_jax.training.checkpoint import load_model_from_checkpoint
    from experiments.embedding_distance import depth_normalisation, embed_frames, segment_episodes

    policy, params, meta = load_model_from_checkpoint(a.ckpt)
    table = FrameTable.load(a.data, "validation", height=policy.image_size, width=policy.image_size)
    seg_scene = np.asarray(table.episode_scene)[segment_episodes(table)]
    segs = [s for s in range(len(table.seg_start)) if seg_scene[s] == "D"]
    frames = np.concatenate([np.arange(table.seg_start[s], table.seg_end[s]) for s in segs])
    emb = embed_frames(policy, params, table, frames, ("cur", "goal"), depth_normalisation(meta, table))
    pos = {f: i for i, f in enumerate(frames.tolist())}
    heads = jax.jit(lambda c, g: policy.module.apply(params, c, g, method="from_embeddings")["gripper_logit"])
    closed = table.action[:, 6] <= 0
    held, release = [], []
    for s in segs:
        task = str(table.seg_task[s])
        fam = task.split("_")[0]
        if fam not in ("rotate", "place", "stack"):
            continue
        t = np.arange(table.seg_start[s], table.seg_end[s] - 1)
        g = np.minimum(t + a.k, table.seg_end[s] - 1)
        it, ig = [pos[x] for x in t.tolist()], [pos[x] for x in g.tolist()]
        p_close = 1.0 - np.asarray(jax.nn.sigmoid(heads(jnp.asarray(emb["cur"][it]), jnp.asarray(emb["goal"][ig]))))
        c = closed[t]
        if fam == "rotate":
            stays = np.array([closed[ti:gi].all() if gi > ti else c[j] for j, (ti, gi) in enumerate(zip(t, g))])
            m = c & stays
            idx = np.flatnonzero(m)[5:]
            if len(idx):
                held.append({"task": task, "n": int(len(idx)), "min": float(p_close[idx].min()),
                             "q10": float(np.quantile(p_close[idx], 0.1))})
        else:
            sw = np.flatnonzero(c[:-1] & ~c[1:])
            if len(sw):
                j = sw[-1] + 1
                w = np.arange(max(0, j - 3), min(len(t), j + 6))
                release.append({"task": task, "min": float(p_close[w].min()),
                                "min_after": float(p_close[j:j + 6].min())})
    grid = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)
    out = {"checkpoint": a.ckpt, "k": a.k, "rotations": len(held), "releases": len(release),
           "by_open_threshold": {str(o): {"rotations_dropped": float(np.mean([h["min"] < o for h in held])),
                                          "releases_let_go": float(np.mean([r["min"] < o for r in release]))}
                                 for o in grid},
           "held": held, "release": release}
    s = json.dumps(out, indent=1)
    print(json.dumps(out["by_open_threshold"], indent=1))
    if a.out:
        open(a.out, "w").write(s + "\n")


if __name__ == "__main__":
    main()
