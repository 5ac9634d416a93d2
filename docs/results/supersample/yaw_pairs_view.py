"""Four scene-D validation pairs (k = 5) where the tool turns > 10 deg and moves < 1 cm: current | goal | 3x |difference|, 4x upscaled.

    python docs/results/supersample/yaw_pairs_view.py   (writes yaw_pairs_view.png here)
"""
import numpy as np
from PIL import Image
from clover_jax.data.loaders import FrameTable
from experiments.eval_policy import enumerate_pairs
tb = FrameTable.load("data/clover_rlds/1.0.0", "validation", height=64, width=64, progress=False)
t, g = enumerate_pairs(tb, 5, "D")
k = g - t
wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi
dyaw = np.degrees(wrap(tb.robot_obs[g, 5] - tb.robot_obs[t, 5]))
dpos = np.linalg.norm(tb.robot_obs[g, :3] - tb.robot_obs[t, :3], axis=1)
sel = np.flatnonzero((k == 5) & (np.abs(dyaw) > 10) & (dpos < 0.01))
print(len(sel), "pairs with >10 deg yaw, <1 cm motion")
rows = []
for i in sel[:: max(1, len(sel) // 4)][:4]:
    a, b = tb.rgb[t[i]].astype(np.int16), tb.rgb[g[i]].astype(np.int16)
    d = np.clip(np.abs(a - b).sum(-1, keepdims=True) * 3, 0, 255).repeat(3, -1)
    print(i, "dyaw", dyaw[i], "dpos", dpos[i], "label", tb.action[t[i], 5], "changed px", int((np.abs(a - b).sum(-1) > 10).sum()))
    rows.append(np.concatenate([a, b, d], 1).astype(np.uint8))
img = np.concatenate(rows, 0)
Image.fromarray(img).resize((img.shape[1] * 4, img.shape[0] * 4), Image.NEAREST).save("docs/results/supersample/yaw_pairs_view.png")
