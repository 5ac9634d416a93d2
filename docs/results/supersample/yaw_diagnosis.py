"""Where the IDM's yaw error comes from: per scene-D validation pair (t, t + k), the yaw label a,
the IDM's yaw prediction p and the tool's true yaw change dyaw(t -> t + k) from robot_obs.

    python docs/results/supersample/yaw_diagnosis.py CKPT [DATA]   (prints JSON)
"""
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.data.loaders import FrameTable, normalize_policy_frames
from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
from experiments.embedding_distance import depth_normalisation
from experiments.eval_policy import enumerate_pairs

ckpt = sys.argv[1]
policy, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(ckpt, "ckpt"))
data = sys.argv[2] if len(sys.argv) > 2 else meta["config"]["data"]["path"]
table = FrameTable.load(data, "validation", height=policy.image_size, width=policy.image_size, progress=False)
t, g = enumerate_pairs(table, int(meta["config"]["data"]["k_max"]), "D")
norm = depth_normalisation(meta, table)
pred = jax.jit(lambda b: policy.apply(params, b)["action"])
p = np.empty(len(t), np.float32)
bs = 512
for i in range(0, len(t), bs):
    idx = np.arange(i, min(i + bs, len(t)))
    idx = np.r_[idx, np.full(bs - len(idx), idx[-1])]
    rc, dc = normalize_policy_frames(table.rgb[t[idx]], table.depth[t[idx]], norm)
    rg, dg = normalize_policy_frames(table.rgb[g[idx]], table.depth[g[idx]], norm)
    out = np.asarray(pred({"rgb_cur": jnp.asarray(rc), "depth_cur": jnp.asarray(dc),
                           "rgb_goal": jnp.asarray(rg), "depth_goal": jnp.asarray(dg)}))[:, 5]
    n = min(bs, len(t) - i)
    p[i:i + n] = out[:n]
a = table.action[t, 5].astype(np.float64)
wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi
dyaw = wrap(table.robot_obs[g, 5].astype(np.float64) - table.robot_obs[t, 5])
k = g - t
corr = lambda x, y: float(np.corrcoef(x, y)[0, 1])
rep = {"checkpoint": ckpt, "data": data, "pairs": int(len(t)), "yaw_mse": float(np.mean((p - a) ** 2)),
       "label_var": float(np.var(a)), "frac_abs_label_gt_0.5": float(np.mean(np.abs(a) > 0.5)),
       "corr_pred_label": corr(p, a), "corr_pred_dyaw": corr(p, dyaw), "corr_label_dyaw": corr(a, dyaw),
       "by_k": {}, "by_dyaw_deg": {}}
for kk in range(1, k.max() + 1):
    s = k == kk
    rep["by_k"][kk] = {"n": int(s.sum()), "yaw_mse": float(np.mean((p[s] - a[s]) ** 2)),
                       "corr_label_dyaw": corr(a[s], dyaw[s]), "corr_pred_dyaw": corr(p[s], dyaw[s]),
                       "mean_abs_dyaw_deg": float(np.degrees(np.abs(dyaw[s])).mean())}
edges = [0, 1, 3, 6, 10, 1000]
for lo, hi in zip(edges[:-1], edges[1:]):
    s = (np.degrees(np.abs(dyaw)) >= lo) & (np.degrees(np.abs(dyaw)) < hi)
    if s.any():
        rep["by_dyaw_deg"][f"{lo}-{hi}"] = {"n": int(s.sum()), "yaw_mse": float(np.mean((p[s] - a[s]) ** 2)),
                                            "zero_mse": float(np.mean(a[s] ** 2)),
                                            "mean_label": float(np.mean(np.abs(a[s]))),
                                            "sign_agree_pred_dyaw": float(np.mean(np.sign(p[s]) == np.sign(dyaw[s])))}
print(json.dumps(rep, indent=1))
