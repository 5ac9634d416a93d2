"""Does the IDM's per-frame embedding encode the tool's absolute pose? Ridge probes from the
"cur" embedding of every scene-D validation frame to the tool's x, y, z and to (cos 2 yaw,
sin 2 yaw) (the hand's bar looks the same after a half turn), fit on the frames of the first half of
the task segments and scored (R^2) on the second. The heads see e_goal - e_cur, so a turn shows in the
difference only as far as each embedding encodes the yaw it was taken at.

    python docs/results/supersample/embedding_pose_probe.py CKPT [DATA [QUERY]]   (prints JSON; QUERY cur | goal)
"""
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.data.loaders import FrameTable, normalize_policy_frames
from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
from experiments.embedding_distance import depth_normalisation

ckpt = sys.argv[1]
policy, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(ckpt, "ckpt"))
data = sys.argv[2] if len(sys.argv) > 2 and sys.argv[2] else meta["config"]["data"]["path"]
table = FrameTable.load(data, "validation", height=policy.image_size, width=policy.image_size, progress=False)
norm = depth_normalisation(meta, table)
query = sys.argv[3] if len(sys.argv) > 3 else "cur"
embed = jax.jit(lambda r, d: policy.embed(params, r, d, query))
n, bs = table.num_frames, 512
emb = []
for i in range(0, n, bs):
    idx = np.arange(i, min(i + bs, n))
    idx = np.r_[idx, np.full(bs - len(idx), idx[-1])]
    r, d = normalize_policy_frames(table.rgb[idx], table.depth[idx], norm)
    emb.append(np.asarray(embed(jnp.asarray(r), jnp.asarray(d)))[: min(bs, n - i)])
emb = np.concatenate(emb).astype(np.float64)
ro = table.robot_obs.astype(np.float64)
targets = {"x": ro[:, 0], "y": ro[:, 1], "z": ro[:, 2], "cos2yaw": np.cos(2 * ro[:, 5]), "sin2yaw": np.sin(2 * ro[:, 5])}
train = np.arange(n) < table.seg_start[len(table.seg_start) // 2]  # frames of the first half of the segments
x = np.c_[emb, np.ones(n)]
rep = {"checkpoint": ckpt, "data": data, "query": query, "frames": int(n), "embedding_dim": int(emb.shape[1]), "r2": {}}
for name, y in targets.items():
    a = x[train]
    w = np.linalg.solve(a.T @ a + 1e-3 * np.eye(a.shape[1]), a.T @ y[train])
    res = y[~train] - x[~train] @ w
    rep["r2"][name] = float(1 - res.var() / y[~train].var())
    rep.setdefault("std_fit_half", {})[name] = float(y[train].std())
    rep.setdefault("std_scored_half", {})[name] = float(y[~train].std())
print(json.dumps(rep, indent=1))
