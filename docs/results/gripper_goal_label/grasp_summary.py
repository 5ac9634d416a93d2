"""Summarise grasp_trace.py outputs: per episode, when the gripper first closes, whether the fingers
stop on a block (width > 0.02 m) or on nothing, how often the command flips, and the outcome.
python docs/results/gripper_goal_label/grasp_summary.py NAME=TRACE.npz [...] > OUT.json"""
import json
import sys

import numpy as np

from clover_jax.envs import layout

WIDTH = layout.GRIPPER_WIDTH  # robot_obs: gripper width (m)
BLOCKS = ("red", "blue", "pink")
report = {}
for arg in sys.argv[1:]:
    name, path = arg.split("=", 1)
    z = np.load(path)
    rows = []
    for i, task in enumerate(z["tasks"]):
        run = z["run"][i].astype(bool)  # steps the subtask was still running
        n = int(run.sum()) if run.any() else len(run)
        cmd = z["action"][i, :n, 6]
        width = z["robot"][i, :n, WIDTH]
        closes = np.nonzero(cmd < 0)[0]
        first = int(closes[0]) if len(closes) else None
        flips = int(np.sum(np.diff(np.sign(cmd)) != 0))
        closed_w = width[cmd < 0]
        b = BLOCKS.index(str(task).split("_")[1])
        bz = z["scene"][i, :n, 6 + 6 * b + 2]
        rows.append({"task": str(task), "success": bool(z["succ"][i] > 0), "steps": n,
                     "steps_block_lifted": int(np.sum(bz > bz[0] + 0.02)), "first_close": first, "command_flips": flips,
                     "closed_steps": int(np.sum(cmd < 0)),
                     "closed_on_block_steps": int(np.sum(closed_w > 0.02)),
                     "max_width_closed": float(closed_w.max()) if len(closed_w) else None,
                     "index_at_first_close": int(z["index"][i, first]) if first is not None else None})
    succ = np.asarray(z["succ"]) > 0
    report[name] = {"episodes": rows, "first_subtask_successes": int(succ.sum()), "n": int(len(succ)),
                    "median_first_close": float(np.median([r["first_close"] for r in rows if r["first_close"] is not None]))
                    if any(r["first_close"] is not None for r in rows) else None,
                    "episodes_never_closed": int(sum(r["first_close"] is None for r in rows)),
                    "median_flips": float(np.median([r["command_flips"] for r in rows])),
                    "episodes_closed_on_block": int(sum(r["closed_on_block_steps"] > 0 for r in rows)),
                    "episodes_block_lifted": int(sum(r["steps_block_lifted"] > 0 for r in rows))}
print(json.dumps(report, indent=1))
