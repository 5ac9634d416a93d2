"""Run from the repository root: python docs/results/motion_input/identifiability_with_motion.py

Least-squares MSE of the 6-D action from the true pose change t -> t+k (k the pair's
goal offset, 1..5) with and without the change t-d -> t (clamped to the segment start)."""
import numpy as np
from clover_jax.data.loaders import FrameTable, PolicyPairLoader, previous_frames

tb = FrameTable.load("data/clover_rlds/1.0.0", "train")
ld = PolicyPairLoader(tb, 4096, seed=0, k_max=5)
rows, ep = np.concatenate([ld.sample_ids(s)[0] for s in range(12)]), np.concatenate([ld.sample_ids(s)[1] for s in range(12)])
t = ld.anchors[rows]; k = ld.goal_offsets(rows, ep); g = t + k
ro = tb.robot_obs.astype(np.float64)
def pose(i): return np.concatenate([ro[i, 0:3], ro[i, 3:6], ro[i, 6:7]], axis=1)
def delta(a, b):
    d = pose(a) - pose(b); d[:, 3:6] = (d[:, 3:6] + np.pi) % (2 * np.pi) - np.pi; return d
y = tb.action[t, :6].astype(np.float64)
onehot = np.eye(6)[k]
half = len(t) // 2
def fit(X):
    X = np.concatenate([X, X * 0 + 1], 1)
    # interactions with 1/k so that the map can scale with the goal offset
    X = np.concatenate([X, X / k[:, None]], 1)
    w, *_ = np.linalg.lstsq(X[:half], y[:half], rcond=None)
    e = (X[half:] @ w - y[half:]) ** 2
    return e.mean(0)
base = delta(g, t)
print("goal only      ", np.round(fit(base), 4), round(fit(base).mean(), 4))
for d in (1, 2, 3, 5):
    p = previous_frames(tb, t, d)
    e = fit(np.concatenate([base, delta(t, p)], 1))
    print(f"goal + prev d={d}", np.round(e, 4), round(e.mean(), 4))
print("zero           ", np.round((y[half:] ** 2).mean(0), 4))
