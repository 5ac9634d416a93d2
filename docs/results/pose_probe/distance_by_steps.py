"""Mean / median embedding distance at s = 0..5 steps from the goal, from the curves that
`python -m experiments.embedding_distance --idm CKPT --bc "" --out DIR` writes to DIR/curves.npz.

    python docs/results/pose_probe/distance_by_steps.py DIR/curves.npz   (prints JSON)
"""
import json
import sys

import numpy as np

curves = np.load(sys.argv[1])
offsets = curves["offset"]  # one goal offset k per curve; distances are flattened, s = k .. 0 per curve
out = {}
for name in ("idm", "idm_goal_goal", "idm_cur_cur", "raw_pixels"):
    dist = curves[name + "_distance"]
    by_s = {s: [] for s in range(6)}
    i = 0
    for k in offsets:
        k = int(k)
        curve = dist[i:i + k + 1]
        i += k + 1
        for s in range(min(k, 5) + 1):
            by_s[s].append(curve[k - s])
    out[name] = {str(s): {"mean": float(np.mean(v)), "median": float(np.median(v)), "frac_below_0.02": float(np.mean(np.asarray(v) < 0.02))}
                 for s, v in by_s.items()}
print(json.dumps(out, indent=1))
