"""How much of the recorded action a_t the robot's own motion explains: a diagnostic for the IDM.

    python -m experiments.action_identifiability --data data/clover_rlds/1.0.0 --split validation

The IDM infers a_t from the current frame and a goal frame k steps ahead. In this env an action
moves a *target* pose that the arm then tracks with lag (CALVIN's relative actions, PD-tracked
joints), so the motion between t and t+k also depends on the state of that tracking, which one
frame does not show. This script fits least-squares maps, on the stored `robot_obs` (tool pose
and gripper width, which the policy never sees), from
  next     the pose change t -> t+1
  next+prev     that and the change t-1 -> t (the tracking state's velocity)
  k=5      the pose change t -> t+5 (the goal interval's end)
to the 6-D action, and prints the held-out MSE per dimension beside predicting zero (the IDM's
offline figure of merit, same units). A large gap between "next" and "next+prev" says a_t is
not identifiable from (O_t, O_t+k) alone. Fits on the first half of the episodes, scores on
the second half.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

DIMS = ("x", "y", "z", "roll", "pitch", "yaw")


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def episodes(path: str, split: str):
    """(robot_obs [T, 15], action [T, 7]) per episode of the split."""
    from clover_jax.data.rlds_format import open_split

    source, _ = open_split(path, split)
    for i in range(len(source)):
        steps = list(source[i]["steps"])
        yield (np.stack([np.asarray(s["observation"]["robot_obs"], np.float64) for s in steps]),
               np.stack([np.asarray(s["action"], np.float64) for s in steps]))


def features(robot: np.ndarray, action: np.ndarray, which: str):
    pose = robot[:, :6]

    def delta(a, b):
        d = pose[b] - pose[a]
        d[:, 3:] = _wrap(d[:, 3:])
        return d

    t = np.arange(1, len(pose) - 5)
    if which == "next":
        x = delta(t, t + 1)
    elif which == "next+prev":
        x = np.concatenate([delta(t, t + 1), delta(t - 1, t)], axis=1)
    elif which == "k=5":
        x = delta(t, t + 5)
    else:
        raise ValueError(which)
    return np.concatenate([x, np.ones((len(t), 1))], axis=1), action[t, :6]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/clover_rlds/1.0.0")
    p.add_argument("--split", default="validation")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    eps = [e for e in episodes(a.data, a.split) if len(e[0]) > 8]
    if len(eps) < 2:
        raise SystemExit(f"{a.data} split {a.split}: need at least 2 episodes longer than 8 steps")
    half = len(eps) // 2
    report = {"data": a.data, "split": a.split, "episodes": len(eps)}
    for which in ("next", "next+prev", "k=5"):
        fit = [features(r, act, which) for r, act in eps[:half]]
        test = [features(r, act, which) for r, act in eps[half:]]
        x, y = np.concatenate([f[0] for f in fit]), np.concatenate([f[1] for f in fit])
        xt, yt = np.concatenate([f[0] for f in test]), np.concatenate([f[1] for f in test])
        w, *_ = np.linalg.lstsq(x, y, rcond=None)
        err = ((xt @ w - yt) ** 2).mean(axis=0)
        report[which] = {"mse": float(err.mean()), "mse_per_dim": dict(zip(DIMS, err.round(4).tolist()))}
        report["zero_mse"] = float((yt ** 2).mean())
        report["zero_mse_per_dim"] = dict(zip(DIMS, (yt ** 2).mean(axis=0).round(4).tolist()))
    text = json.dumps(report, indent=1)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    print("held-out action MSE: " + ", ".join(f"{k} {report[k]['mse']:.4f}" for k in ("next", "next+prev", "k=5"))
          + f", zero {report['zero_mse']:.4f}", file=sys.stderr)


if __name__ == "__main__":
    main()
