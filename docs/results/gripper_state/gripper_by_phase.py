"""Where the IDM's gripper errs on the scene-D demonstrations: accuracy by context for a sweep of
close thresholds (no hysteresis), and for the "steady open" pairs (the command stays open until the
goal) by task family and by the anchor's position in its segment (quarters), and in the first quarter
by whether the tool rises, sinks or stays level (> 2 mm) between the current and the goal frame.
Ad-hoc check (stop 38).

    python docs/results/gripper_state/gripper_by_phase.py --ckpt checkpoints/policy_idm_self_cpu \
        --out docs/results/gripper_state/gripper_by_phase_policy_idm_self_cpu.json
"""
import argparse
import json

import numpy as np


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--ckpt", default="checkpoints/policy_idm_self_cpu")
    p.add_argument("--data", default="data/clover_rlds/1.0.0")
    p.add_argument("--out", default="")
    a = p.parse_args()
    import jax.numpy as jnp

    from clover_jax.data.loaders import FrameTable
    from clover_jax.envs.layout import TCP_POS
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
    from experiments.embedding_distance import depth_normalisation, embed_frames
    from experiments.eval_policy import enumerate_pairs, gripper_breakdown

    policy, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(a.ckpt, "--ckpt"))
    thr0 = float(meta["config"]["control"]["gripper_close_threshold"])
    table = FrameTable.load(a.data, "validation", height=policy.image_size, width=policy.image_size)
    t, g = enumerate_pairs(table, int(meta["config"]["data"]["k_max"]), "D")
    fr = np.unique(np.r_[t, g])
    emb = embed_frames(policy, params, table, fr, ("cur", "goal"), depth_normalisation(meta, table), progress=False)
    logit = np.asarray(policy.module.apply(params, jnp.asarray(emb["cur"][np.searchsorted(fr, t)]),
                                           jnp.asarray(emb["goal"][np.searchsorted(fr, g)]),
                                           method="from_embeddings")["gripper_logit"], np.float64)
    p_close = 1.0 - 1.0 / (1.0 + np.exp(-logit))
    out = {"checkpoint": a.ckpt, "pairs": int(len(t)), "by_close_threshold": {}}
    for thr in (0.3, 0.4, 0.5, 0.6, 0.7, 0.8):
        b = gripper_breakdown(table, t, g, ~(p_close > thr))
        b.pop("per_task")
        out["by_close_threshold"][str(thr)] = b
    cmd_open = table.action[:, 6] > 0
    sw = np.r_[0, np.cumsum(cmd_open[1:] != cmd_open[:-1])]
    steady_open = (sw[g - 1] == sw[t]) & cmd_open[t]
    fam = np.array([str(x).split("_")[0] for x in np.asarray(table.seg_task)[table.frame_seg[t]]])
    seg = table.frame_seg[t]
    phase = (t - table.seg_start[seg]) / (table.seg_end[seg] - table.seg_start[seg])
    right = ~(p_close > thr0) == cmd_open[t]
    dz = table.robot_obs[g, TCP_POS.start + 2] - table.robot_obs[t, TCP_POS.start + 2]  # tool height change
    quarters = {}
    for f in np.unique(fam):
        m = steady_open & (fam == f)
        if not m.any():
            continue
        cells = []
        for q in range(4):
            mq = m & (phase >= q / 4) & (phase < (q + 1) / 4)
            cells.append({"n": int(mq.sum()), "acc": float(right[mq].mean()) if mq.any() else None})
        early = m & (phase < 0.25)
        motion = {}
        for name, mm in (("rises", dz > 0.002), ("sinks", dz < -0.002), ("level", np.abs(dz) <= 0.002)):
            c = early & mm
            motion[name] = {"n": int(c.sum()), "acc": float(right[c].mean()) if c.any() else None}
        quarters[str(f)] = {"n": int(m.sum()), "acc": float(right[m].mean()), "by_quarter": cells,
                            "first_quarter_by_tool_motion": motion}
    out["steady_open_by_family"] = quarters
    out["threshold"] = thr0
    s = json.dumps(out, indent=1)
    print(s)
    if a.out:
        open(a.out, "w").write(s + "\n")


if __name__ == "__main__":
    main()
