"""Is "the hand holds an object" linearly readable from a frozen IDM embedding? (ad-hoc, stop 38)

Embeds 40,000 random train-split frames and every validation frame with both queries, fits a
logistic read-out (standardised inputs, Adam, 1500 full-batch steps, L2 1e-4) of
loaders.holding_target, and of the last gripper command being "close", from each query's
embedding; reports accuracy on train and on the validation (scene D) frames.

    python docs/results/gripper_state/holding_probe.py --ckpt checkpoints/policy_idm_self_cpu \
        --out docs/results/gripper_state/holding_probe_idm_self.json
"""
import argparse
import json

import numpy as np


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--ckpt", default="checkpoints/policy_idm_self_cpu")
    p.add_argument("--data", default="data/clover_rlds/1.0.0")
    p.add_argument("--train_frames", type=int, default=40000)
    p.add_argument("--out", default="")
    a = p.parse_args()
    import jax
    import jax.numpy as jnp
    import optax

    from clover_jax.data.loaders import FrameTable, holding_target
    from clover_jax.envs.layout import GRIPPER_ACTION
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
    from experiments.embedding_distance import depth_normalisation, embed_frames

    policy, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(a.ckpt, "--ckpt"))

    def frames(split, n):
        tb = FrameTable.load(a.data, split, height=policy.image_size, width=policy.image_size)
        fr = np.sort(np.random.default_rng(0).choice(tb.num_frames, size=min(n, tb.num_frames), replace=False))
        e = embed_frames(policy, params, tb, fr, ("cur", "goal"), depth_normalisation(meta, tb), progress=False)
        ro = tb.robot_obs[fr]
        return e, {"holding": holding_target(ro) > 0.5, "close_command": ro[:, GRIPPER_ACTION] < 0}

    e_tr, y_tr = frames("train", a.train_frames)
    e_va, y_va = frames("validation", 10 ** 9)
    out = {"checkpoint": a.ckpt, "train_frames": int(len(y_tr["holding"])), "val_frames": int(len(y_va["holding"])),
           "share_train": {k: float(v.mean()) for k, v in y_tr.items()},
           "share_val": {k: float(v.mean()) for k, v in y_va.items()}}
    for q in ("cur", "goal"):
        x = jnp.asarray(e_tr[q])
        mu, sd = x.mean(0), x.std(0) + 1e-6
        for name in ("holding", "close_command"):
            y = jnp.asarray(y_tr[name].astype(np.float32))
            prm = (jnp.zeros(x.shape[1]), jnp.float32(0.0))
            opt = optax.adam(1e-2)
            st = opt.init(prm)

            def lossf(p):
                return optax.sigmoid_binary_cross_entropy(((x - mu) / sd) @ p[0] + p[1], y).mean() + 1e-4 * jnp.sum(p[0] ** 2)

            @jax.jit
            def step(prm, st):
                gr = jax.grad(lossf)(prm)
                u, st = opt.update(gr, st)
                return optax.apply_updates(prm, u), st

            for _ in range(1500):
                prm, st = step(prm, st)
            pred = lambda e: np.asarray(((jnp.asarray(e) - mu) / sd) @ prm[0] + prm[1]) > 0
            pt, pv = pred(e_tr[q]), pred(e_va[q])
            yv = y_va[name]
            out[f"{q}_{name}"] = {"train_acc": float((pt == y_tr[name]).mean()), "val_acc": float((pv == yv).mean()),
                                  "val_recall": float(pv[yv].mean()), "val_false_positive": float(pv[~yv].mean())}
    s = json.dumps(out, indent=1)
    print(s)
    if a.out:
        open(a.out, "w").write(s + "\n")


if __name__ == "__main__":
    main()
