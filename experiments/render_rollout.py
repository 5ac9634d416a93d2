"""Look at the ray-cast camera: a rollout per scene, RGB and depth side by side, as PNGs + a GIF.

    .venv/bin/python -m experiments.render_rollout                        # experts, scenes A-D
    .venv/bin/python -m experiments.render_rollout --actions zero --scenes A --steps 20
    .venv/bin/python -m experiments.render_rollout --tasks open_drawer --res 128

Writes to --out (default outputs/render_rollout/): for each scene `<scene>_<task>.gif` (every
frame) and `<scene>_<task>_<step>.png` (every --png-every steps and the last one), each image
being [RGB | depth] upscaled by --zoom. Depth is shown as grey levels, near = bright, with the
"no hit" far value in dark blue.

Action sources are pluggable (`ACTION_SOURCES`): an `ActionSource(init, act)` where
`init(state) -> carry` and `act(carry, state, rng) -> (action [7], carry)`, all jit-able; the
rollout is one `lax.scan` over env steps with the camera rendering inside the env's step.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from typing import Any, Callable

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import imageio.v2 as imageio  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


DEFAULT_TASKS = ("open_drawer", "turn_on_led", "lift_red_block_table", "turn_on_lightbulb")


@dataclasses.dataclass(frozen=True)
class ActionSource:
    """init(state) -> carry; act(carry, state, rng) -> (action [7], carry)."""

    init: Callable[[Any], Any]
    act: Callable[[Any, Any, jax.Array], tuple[jax.Array, Any]]


def zero_actions(env, task: str) -> ActionSource:
    """Hold still (gripper open)."""
    a = jnp.zeros(7).at[6].set(1.0)
    return ActionSource(init=lambda s: (), act=lambda c, s, k: (a, c))


def random_actions(env, task: str) -> ActionSource:
    """Uniform in [-1, 1] (position/rotation at half scale), gripper sign at random."""
    def act(c, s, k):
        a = jax.random.uniform(k, (7,), minval=-1.0, maxval=1.0)
        return a * jnp.array([0.5, 0.5, 0.5, 0.2, 0.2, 0.2, 1.0]), c
    return ActionSource(init=lambda s: (), act=act)


def expert_actions(env, task: str) -> ActionSource:
    """The lead's scripted expert for `task` (clover_jax.envs.experts)."""
    from clover_jax.envs import tasks
    from clover_jax.envs.experts import ScriptedExpert

    expert = ScriptedExpert(env)
    tid = tasks.task_index(task)  # ValueError listing the tasks if unknown
    return ActionSource(init=lambda s: expert.init(jnp.int32(tid), s),
                        act=lambda c, s, k: expert.act(c, s))


ACTION_SOURCES = {"zero": zero_actions, "random": random_actions, "expert": expert_actions}


def rollout_frames(env, source: ActionSource, steps: int, seed: int = 0):
    """One env, `steps` control steps; returns rgb [T+1, H, W, 3] u8, depth [T+1, H, W] f32 and
    the (LED, light bulb) logical states [T+1, 2]."""
    from clover_jax.envs import layout

    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = env.reset(k_reset)
        carry = source.init(state)

        def body(c, k):
            st, ca = c
            action, ca = source.act(ca, st, k)
            st = env.step(st, action)
            return (st, ca), (st.obs["rgb"], st.obs["depth"], lights(st))

        def lights(st):
            so = st.obs["scene_obs"]
            return jnp.stack([so[layout.LED], so[layout.LIGHTBULB]])

        _, (rgb, depth, lit) = jax.lax.scan(body, (state, carry), jax.random.split(k_act, steps))
        cat = lambda first, rest: jnp.concatenate([first[None], rest])
        return (cat(state.obs["rgb"], rgb), cat(state.obs["depth"], depth),
                cat(lights(state), lit))

    return jax.jit(run)(jax.random.PRNGKey(seed))


def side_by_side(rgb: np.ndarray, depth: np.ndarray, far: float, zoom: int,
                 depth_range: tuple[float, float] | None = None) -> np.ndarray:
    """[H, W*2+gap, 3] uint8: RGB | depth as grey (near bright), no-hit in dark blue, zoomed."""
    hit = depth < 0.999 * far
    lo, hi = depth_range if depth_range else (depth[hit].min(), depth[hit].max()) if hit.any() else (0, 1)
    g = 1.0 - np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    dimg = (np.stack([g, g, g], -1) * 230 + 25).astype(np.uint8)
    dimg[~hit] = (10, 20, 60)
    gap = np.full((rgb.shape[0], 2, 3), 255, np.uint8)
    img = np.concatenate([rgb, gap, dimg], axis=1)
    return np.repeat(np.repeat(img, zoom, 0), zoom, 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["A", "B", "C", "D"])
    ap.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS),
                    help="task per scene (cycled); used by the expert source")
    ap.add_argument("--actions", choices=sorted(ACTION_SOURCES), default="expert")
    ap.add_argument("--steps", type=int, default=90)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--zoom", type=int, default=4)
    ap.add_argument("--png-every", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="outputs/render_rollout")
    args = ap.parse_args(argv)

    from clover_jax.envs.env import EnvConfig, PlayTableEnv

    os.makedirs(args.out, exist_ok=True)
    for i, scene_name in enumerate(args.scenes):
        task = args.tasks[i % len(args.tasks)]
        env = PlayTableEnv(scene_name, EnvConfig(image_size=args.res))
        cam = env.camera
        source = ACTION_SOURCES[args.actions](env, task)
        t0 = time.perf_counter()
        rgb, depth, lit = jax.device_get(rollout_frames(env, source, args.steps, args.seed))
        dt = time.perf_counter() - t0
        hit = depth < 0.999 * cam.far
        rng = (float(np.percentile(depth[hit], 1)), float(np.percentile(depth[hit], 99)))
        frames = [side_by_side(r, d, cam.far, args.zoom, rng) for r, d in zip(rgb, depth)]
        stem = os.path.join(args.out, f"{scene_name}_{task if args.actions == 'expert' else args.actions}")
        for t in sorted(set(range(0, len(frames), args.png_every)) | {len(frames) - 1}):
            imageio.imwrite(f"{stem}_{t:03d}.png", frames[t])
        imageio.mimsave(f"{stem}.gif", frames, duration=1 / 15, loop=0)
        print(f"scene {scene_name} ({args.actions}, {task}): {len(frames)} frames {rgb.shape[1:]} in "
              f"{dt:.0f}s incl. compile, depth {rng[0]:.2f}..{rng[1]:.2f} m, LED {lit[0, 0]:.0f}->"
              f"{lit[-1, 0]:.0f}, bulb {lit[0, 1]:.0f}->{lit[-1, 1]:.0f} -> {stem}.gif", flush=True)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
