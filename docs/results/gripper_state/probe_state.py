"""Does the current frame's embedding carry what the gripper head lacks? (ad-hoc check, stop 38)

The IDM's heads read only the error e_goal - e_cur (the paper's design). This script freezes an IDM,
embeds train-split frames (a random share of the segments) and every scene-D validation frame
once with both queries, and fits two gripper heads of the IDM's head shape on the frozen
embeddings, with the same data and steps:
  error   the head reads e_goal - e_cur (what the IDM's own gripper head reads)
  state   the head reads [e_goal - e_cur, e_cur]
It reports, on the scene-D validation pairs, the gripper accuracy at the controller's threshold by
context (the recorded command stays open / stays closed / changes before the goal), for both
heads and for the IDM's own head, and per task family.

    python docs/results/gripper_state/probe_state.py --ckpt checkpoints/policy_idm_self_cpu \
        --out docs/results/gripper_state/probe_state_idm_self.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--ckpt", default="checkpoints/policy_idm_self_cpu")
    p.add_argument("--data", default="data/clover_rlds/1.0.0")
    p.add_argument("--train_share", type=float, default=0.35, help="share of train segments embedded")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    a = p.parse_args()

    import jax
    import jax.numpy as jnp
    import optax

    from clover_jax.data.loaders import FrameTable
    from clover_jax.models.policy import ActionHeads, gripper_closes
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
    from experiments.embedding_distance import depth_normalisation, embed_frames
    from experiments.eval_policy import enumerate_pairs, gripper_breakdown

    t0 = time.time()
    policy, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(a.ckpt, "--ckpt"))
    cfg = meta["config"]
    k_max = int(cfg["data"]["k_max"])
    thr = float(cfg["control"]["gripper_close_threshold"])
    hidden = tuple(cfg["model"]["head_hidden"])
    size = policy.image_size
    rng = np.random.default_rng(a.seed)

    def pairs_and_embeddings(split, scene, share):
        table = FrameTable.load(a.data, split, height=size, width=size, progress=True)
        t, g = enumerate_pairs(table, k_max, scene)
        if share < 1.0:
            segs = np.unique(table.frame_seg[t])
            keep = rng.choice(segs, size=max(1, int(share * len(segs))), replace=False)
            m = np.isin(table.frame_seg[t], keep)
            t, g = t[m], g[m]
        frames = np.unique(np.r_[t, g])
        norm = depth_normalisation(meta, table)
        emb = embed_frames(policy, params, table, frames, ("cur", "goal"), norm, desc=f"embed {split}")
        pos = np.searchsorted(frames, t), np.searchsorted(frames, g)
        e_cur, e_goal = emb["cur"][pos[0]], emb["goal"][pos[1]]
        label_open = table.action[t, 6] > 0
        return table, t, g, e_cur, e_goal, label_open

    tr = pairs_and_embeddings("train", None, a.train_share)
    va = pairs_and_embeddings("validation", "D", 1.0)
    print(f"train pairs {len(tr[1])}, val pairs {len(va[1])}, {time.time() - t0:.0f}s", file=sys.stderr)

    def features(e_cur, e_goal, kind):
        err = e_goal - e_cur
        return err if kind == "error" else np.concatenate([err, e_cur], axis=-1)

    heads = ActionHeads(hidden)

    def fit(kind):
        x = jnp.asarray(features(tr[3], tr[4], kind))
        y = jnp.asarray(tr[5].astype(np.float32))
        hp = heads.init(jax.random.PRNGKey(a.seed), x[:2])
        opt = optax.adamw(optax.cosine_decay_schedule(1e-3, a.steps), weight_decay=1e-4)
        st = opt.init(hp)

        @jax.jit
        def step(hp, st, key):
            idx = jax.random.randint(key, (a.batch,), 0, x.shape[0])

            def loss(hp):
                _, logit = heads.apply(hp, x[idx])
                return optax.sigmoid_binary_cross_entropy(logit, y[idx]).mean()

            l, gr = jax.value_and_grad(loss)(hp)
            up, st = opt.update(gr, st, hp)
            return optax.apply_updates(hp, up), st, l

        key = jax.random.PRNGKey(a.seed + 1)
        for i in range(a.steps):
            key, k = jax.random.split(key)
            hp, st, l = step(hp, st, k)
        _, logit = jax.jit(heads.apply)(hp, jnp.asarray(features(va[3], va[4], kind)))
        _, logit_tr = jax.jit(heads.apply)(hp, x)
        return np.asarray(logit), float(np.mean((np.asarray(logit_tr) > 0) == tr[5])), float(l)

    def report(logit):
        p_close = 1.0 - 1.0 / (1.0 + np.exp(-logit.astype(np.float64)))
        pred_open = ~gripper_closes(p_close, thr)
        table, t, g = va[0], va[1], va[2]
        br = gripper_breakdown(table, t, g, pred_open)
        fam = {}
        for task, c in br.pop("per_task").items():
            f = task.split("_")[0]
            d = fam.setdefault(f, [0, 0.0])
            d[0] += c["n"]
            d[1] += (c["acc"] or 0.0) * c["n"]
        br["per_family"] = {f: {"n": n, "acc": s / n} for f, (n, s) in fam.items() if n}
        br["acc"] = float(np.mean(pred_open == va[5]))
        return br

    own = np.asarray(jax.jit(lambda e_c, e_g: policy.module.apply(params, e_c, e_g, method="from_embeddings"))(
        jnp.asarray(va[3]), jnp.asarray(va[4]))["gripper_logit"])
    out = {"checkpoint": a.ckpt, "data": a.data, "train_share": a.train_share, "steps": a.steps,
           "batch": a.batch, "seed": a.seed, "threshold": thr, "head_hidden": hidden,
           "train_pairs": int(len(tr[1])), "val_pairs_D": int(len(va[1])), "idm_own_head": report(own)}
    for kind in ("error", "state"):
        logit, acc_tr, last = fit(kind)
        out[kind] = {**report(logit), "train_acc": acc_tr, "last_loss": last}
        print(kind, json.dumps({k: out[kind][k] for k in ("acc", "steady_open", "steady_closed", "changes")}),
              file=sys.stderr)
    out["wall_s"] = round(time.time() - t0, 1)
    s = json.dumps(out, indent=1)
    print(s)
    if a.out:
        with open(a.out, "w") as f:
            f.write(s + "\n")


if __name__ == "__main__":
    main()
