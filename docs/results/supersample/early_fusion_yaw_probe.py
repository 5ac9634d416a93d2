"""Can a network that sees both frames before any pooling read the yaw label? A small CNN on
[rgb_cur, rgb_goal, rgb_goal - rgb_cur] (9 channels, 64 px, no depth) trained to regress the
yaw action alone on the training split's pairs (t, t + k), k uniform in 1..5 within a task
segment, then scored on every scene-D validation pair (the IDM's offline pairs).
Beyond the paper's late-fusion IDM: a diagnostic, not a policy.

    python docs/results/supersample/early_fusion_yaw_probe.py [DATA] [STEPS]   (prints JSON)
"""
import json
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from clover_jax.data.loaders import FrameTable
from experiments.eval_policy import enumerate_pairs

data = sys.argv[1] if len(sys.argv) > 1 else "data/clover_rlds/1.0.0"
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 3000
t0 = time.time()
train = FrameTable.load(data, "train", height=64, width=64, progress=False)
val = FrameTable.load(data, "validation", height=64, width=64, progress=False)
tt, tg = enumerate_pairs(train, 5, None)
vt, vg = enumerate_pairs(val, 5, "D")


class Net(nn.Module):
    @nn.compact
    def __call__(self, x):
        for c in (32, 64, 128, 128):
            x = nn.relu(nn.Conv(c, (3, 3), strides=(2, 2))(x))
        x = nn.relu(nn.Dense(128)(x.reshape(x.shape[0], -1)))
        return nn.Dense(1)(x)[:, 0]


def inputs(table, t, g):
    a = table.rgb[t].astype(np.float32) / 255.0
    b = table.rgb[g].astype(np.float32) / 255.0
    return np.concatenate([a, b, b - a], axis=-1)


net = Net()
params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 9)))
opt = optax.adam(optax.cosine_decay_schedule(1e-3, steps))
state = opt.init(params)


@jax.jit
def step(params, state, x, y):
    loss, grad = jax.value_and_grad(lambda p: jnp.mean((net.apply(p, x) - y) ** 2))(params)
    upd, state = opt.update(grad, state, params)
    return optax.apply_updates(params, upd), state, loss


rng = np.random.default_rng(0)
for i in range(steps):
    j = rng.integers(0, len(tt), 64)
    params, state, loss = step(params, state, jnp.asarray(inputs(train, tt[j], tg[j])),
                               jnp.asarray(train.action[tt[j], 5]))
pred = jax.jit(net.apply)
p = np.concatenate([np.asarray(pred(params, jnp.asarray(inputs(val, vt[i:i + 512], vg[i:i + 512]))))
                    for i in range(0, len(vt), 512)])
a = val.action[vt, 5]
print(json.dumps({"data": data, "steps": steps, "batch": 64, "val_pairs": int(len(vt)),
                  "yaw_mse": float(np.mean((p - a) ** 2)), "zero_mse": float(np.mean(a ** 2)),
                  "corr_pred_label": float(np.corrcoef(p, a)[0, 1]), "last_train_loss": float(loss),
                  "wall_s": round(time.time() - t0, 1)}, indent=1))
