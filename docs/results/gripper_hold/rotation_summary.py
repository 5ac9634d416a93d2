"""Summarise rotation_trace.py outputs as JSON: first-subtask successes, how often the gripper was
commanded open while the block was lifted (> 2 cm above its start), steps lifted, |block turn| at
the end (deg), steps commanded closed with the fingers on nothing (opening < 1 cm). python docs/results/gripper_hold/rotation_summary.py A.npz [B.npz ...]"""
import json
import sys

import numpy as np

from clover_jax.envs import layout

blocks = ("red", "blue", "pink")
wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi
out = {}
for f in sys.argv[1:]:
    d = np.load(f)
    robot, scene, action, run = d["robot"], d["scene"], d["action"], d["run"]
    eps = []
    for e, t in enumerate(d["tasks"]):
        b = blocks.index(str(t).split("_")[1])
        n = int(run[e].sum())
        bz = scene[e, :n, 6 + 6 * b + 2]
        up = bz > bz[0] + 0.02
        opened_up = np.flatnonzero(up[:-1] & (action[e, 1:n, 6] > 0) & (action[e, :n - 1, 6] < 0))
        closed_empty = (robot[e, :n, layout.GRIPPER_ACTION] < 0) & (robot[e, :n, layout.GRIPPER_WIDTH] < 0.01)
        eps.append({"task": str(t), "success": bool(d["succ"][e] > 0), "steps": n, "steps_lifted": int(up.sum()),
                    "steps_closed_empty": int(closed_empty.sum()),
                    "opened_while_lifted": int(len(opened_up)),
                    "block_turn_deg": round(float(np.degrees(abs(wrap(scene[e, n - 1, 6 + 6 * b + 5] - scene[e, 0, 6 + 6 * b + 5])))), 1)})
    out[f] = {"episodes": len(eps), "first_subtask_successes": sum(e["success"] for e in eps),
              "episodes_that_opened_while_lifted": sum(e["opened_while_lifted"] > 0 for e in eps),
              "median_steps_lifted": float(np.median([e["steps_lifted"] for e in eps])),
              "median_steps_closed_empty": float(np.median([e["steps_closed_empty"] for e in eps])), "per_episode": eps}
print(json.dumps(out, indent=1))
