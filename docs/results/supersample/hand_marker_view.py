"""Scene D reset, the hand yawing at full rate: frames every 4 steps, without (top) and with (bottom) the hand marker.

    python docs/results/supersample/hand_marker_view.py   (writes hand_marker_off_on.png here)
"""
import jax, jax.numpy as jnp, numpy as np
from PIL import Image
from clover_jax.envs.env import PlayTableEnv, EnvConfig
rows = []
for hm in (False, True):
    env = PlayTableEnv("D", EnvConfig(image_size=64, hand_marker=hm))
    st = env.reset(jax.random.PRNGKey(3))
    step = jax.jit(env.step)
    fr = [np.asarray(st.obs["rgb"])]
    for i in range(12):
        st = step(st, jnp.zeros(7).at[5].set(1.0).at[6].set(1.0))
        if i % 4 == 3: fr.append(np.asarray(st.obs["rgb"]))
    rows.append(np.concatenate(fr, 1))
img = np.concatenate(rows, 0)
Image.fromarray(img).resize((img.shape[1] * 3, img.shape[0] * 3), Image.NEAREST).save("docs/results/supersample/hand_marker_off_on.png")
