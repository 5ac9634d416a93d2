"""RGB-D frames/s of the JAX ray-cast camera vs MuJoCo's own `mujoco.Renderer`, in one run.

    .venv/bin/python -m benchmarks.render_throughput            # table at 32/64/128 px, B=1/16/64
    .venv/bin/python -m benchmarks.render_throughput --env      # + full env step (physics+render)
    .venv/bin/python -m benchmarks.render_throughput --quick    # 64 px, B=16 only

What is timed:
    ray cast: `jax.jit(jax.vmap(cam.render))` over B environments in distinct arm poses, RGB +
        depth, after compilation; best of a few repetitions (this machine is shared, so the best
        is the least disturbed), frames/s = B / seconds per call.
    mujoco.Renderer: the same scene rendered one env at a time (update_scene + render for RGB,
        then again with depth rendering on), in a subprocess per GL backend (MUJOCO_GL=egl, then
        osmesa), frames/s = RGB+depth pairs per second. The ratio column is ray-cast / MuJoCo at
        the same resolution.
    parts: cast (intersections) vs shade (normals, colour), and mjx.ray's per-pixel vmap.
    env (--env): `BatchedEnv.step` of the lead's env with and without the camera, steps/s.
Also printed: depth agreement with MuJoCo's depth buffer over pixels both see geometry in.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from clover_jax.render import RGBDCamera  # noqa: E402


def scene_xml(name: str) -> tuple[str, str]:
    """(xml, description): the benchmark scene variant if it exists, else the render test scene."""
    try:
        from clover_jax.envs.scene import build_scene_xml

        return build_scene_xml(name), f"clover_jax.envs.scene variant {name}"
    except ImportError:
        from clover_jax.render.testscene import TEST_SCENE_XML

        return TEST_SCENE_XML, "clover_jax.render.testscene (benchmark scene not available)"


def random_states(m: mujoco.MjModel, n: int, seed: int = 0) -> list[mujoco.MjData]:
    """n MjData with the arm joints (if any) at random in their ranges, after mj_forward."""
    rng = np.random.default_rng(seed)
    out = []
    hinge = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    for _ in range(n):
        d = mujoco.MjData(m)
        for j in hinge:
            lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-0.5, 0.5)
            d.qpos[m.jnt_qposadr[j]] = rng.uniform(0.3 * lo + 0.7 * 0.5 * (lo + hi),
                                                   0.3 * hi + 0.7 * 0.5 * (lo + hi))
        mujoco.mj_forward(m, d)
        out.append(d)
    return out


def stack_data(m, ds):
    return jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(m, d) for d in ds])


def best_time(f, *args, reps: int, budget_s: float = 3.0) -> float:
    """Best wall time of `reps` calls of f(*args) (after one warm-up), stopping after budget_s."""
    jax.block_until_ready(f(*args))
    best, t_start = np.inf, time.perf_counter()
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
        if time.perf_counter() - t_start > budget_s:
            break
    return best


_MJ_RENDER_SNIPPET = r"""
import json, sys, time, numpy as np, mujoco
xml, res_list, n_frames = sys.stdin.read(), json.loads(sys.argv[1]), int(sys.argv[2])
m = mujoco.MjModel.from_xml_string(xml)
d = mujoco.MjData(m); mujoco.mj_forward(m, d)
out = {}
for res in res_list:
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, res)
    m.vis.global_.offheight = max(m.vis.global_.offheight, res)
    r = mujoco.Renderer(m, res, res)
    r.update_scene(d, "static"); r.render()  # warm-up
    r.enable_depth_rendering(); r.update_scene(d, "static"); r.render(); r.disable_depth_rendering()
    n = n_frames if res <= 64 else max(2, n_frames // 2)
    t0 = time.perf_counter()
    for _ in range(n):
        r.update_scene(d, "static"); rgb = r.render()
        r.enable_depth_rendering(); r.update_scene(d, "static"); dep = r.render()
        r.disable_depth_rendering()
    dt = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        r.update_scene(d, "static"); r.render()
    dt_rgb = (time.perf_counter() - t0) / n
    out[res] = {"fps": 1.0 / dt, "rgb_fps": 1.0 / dt_rgb}
    if res == res_list[len(res_list) // 2]:
        np.save(sys.argv[3], dep)
    r.close()
print("RESULT" + json.dumps(out))
"""


def mujoco_renderer_fps(xml: str, res_list, n_frames: int, depth_path: str):
    """{backend: {res: {fps, rgb_fps}} or error string}, one subprocess per MUJOCO_GL backend."""
    results = {}
    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        try:
            p = subprocess.run([sys.executable, "-c", _MJ_RENDER_SNIPPET, json.dumps(list(res_list)),
                                str(n_frames), depth_path], input=xml, capture_output=True,
                               text=True, env=env, timeout=600)
        except subprocess.TimeoutExpired:
            results[backend] = "timeout"
            continue
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT")]
        if p.returncode == 0 and line:
            results[backend] = {int(k): v for k, v in json.loads(line[0][6:]).items()}
            break  # the first backend that works is the one compared against
        results[backend] = (p.stderr.strip().splitlines() or ["failed"])[-1][:200]
    return results


def env_steps(cams: dict, scene: str, batch: int, n_steps: int, rounds: int = 3) -> dict:
    """{label: (steps/s, compile s)} of the lead's BatchedEnv.step at batch `batch` for each
    camera in `cams` (None = no camera); after compiling all, timed in alternating rounds of
    n_steps (best round kept) so that machine load hits every variant alike."""
    from clover_jax.envs.env import BatchedEnv, EnvConfig, PlayTableEnv

    act = jnp.zeros((batch, 7)).at[:, 0].set(0.3)
    envs, states, compile_s = {}, {}, {}
    for label, cam in cams.items():
        env = BatchedEnv(PlayTableEnv(scene, EnvConfig(camera=cam)))
        state = env.reset(jax.random.split(jax.random.PRNGKey(0), batch))
        t0 = time.perf_counter()
        states[label] = jax.block_until_ready(env.step(state, act))
        compile_s[label] = time.perf_counter() - t0
        envs[label] = env
    best = {label: 0.0 for label in cams}
    for _ in range(rounds):
        for label, env in envs.items():
            st = states[label]
            t0 = time.perf_counter()
            for _ in range(n_steps):
                st = env.step(st, act)
            jax.block_until_ready(st)
            best[label] = max(best[label], batch * n_steps / (time.perf_counter() - t0))
            states[label] = st
    return {label: (best[label], compile_s[label]) for label in cams}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="A")
    ap.add_argument("--quick", action="store_true", help="64 px, B=16 only")
    ap.add_argument("--env", action="store_true", help="also time the full env step")
    ap.add_argument("--env-batch", type=int, default=16)
    ap.add_argument("--env-steps", type=int, default=10)
    ap.add_argument("--no-mujoco", action="store_true", help="skip mujoco.Renderer")
    ap.add_argument("--only-env", action="store_true", help="only the env step timing")
    args = ap.parse_args(argv)

    xml, desc = scene_xml(args.scene)
    m = mujoco.MjModel.from_xml_string(xml)
    res_list = (64,) if args.quick else (32, 64, 128)
    batches = (16,) if args.quick else (1, 16, 64)
    states = random_states(m, max(batches))
    print(f"scene: {desc}; ngeom {m.ngeom}; backend {jax.default_backend()}, "
          f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.1f}")

    if args.only_env:
        res_list, batches, args.no_mujoco, args.env = (), (), True, True
    # ---- ray cast
    table = {}
    for res in res_list:
        cam = RGBDCamera.create(m, "static", res, res)
        f = jax.jit(jax.vmap(lambda d, c=cam: c.render(None, d)))
        for b in batches:
            data = stack_data(m, states[:b])
            t0 = time.perf_counter()
            jax.block_until_ready(f(data))
            compile_s = time.perf_counter() - t0
            reps = 10 if res * res * b <= 64 * 64 * 16 else 3
            dt = best_time(f, data, reps=reps)
            table[(res, b)] = b / dt
            print(f"  raycast {res:4d}px B={b:3d}: {b / dt:9.1f} frames/s "
                  f"({dt * 1e3:8.2f} ms/call, compile {compile_s:.1f}s)", flush=True)

    # ---- parts at 64 px, B=16: what costs what (alternating rounds, best kept)
    if not args.only_env:
        cam = RGBDCamera.create(m, "static", 64, 64)
        cam_nc = RGBDCamera.create(m, "static", 64, 64, static_cache=False)
        cam_t4 = RGBDCamera.create(m, "static", 64, 64, tile=8, max_per_tile=4)
        cam_t8 = RGBDCamera.create(m, "static", 64, 64, tile=8, max_per_tile=8)
        data = stack_data(m, states[:16])
        mm = mjx.put_model(m)
        cast = jax.jit(jax.vmap(lambda d: cam.cast(d)[:2]))
        t, k = cast(data)
        vm = lambda f: jax.jit(jax.vmap(f))
        fns = {
            "render (default)": (vm(lambda d: cam.render(None, d)), (data,)),
            "  cast (static cache)": (cast, (data,)),
            "  shade": (vm(lambda d, t_, k_: cam.shade(d, t_, k_, *cam.camera.world_rays(d))), (data, t, k)),
            "render, no static cache": (vm(lambda d: cam_nc.render(None, d)), (data,)),
            "render, tiles 8px, 8/tile": (vm(lambda d: cam_t8.render(None, d)), (data,)),
            "render, tiles 8px, 4/tile (lossy)": (vm(lambda d: cam_t4.render(None, d)), (data,)),
        }
        has_cyl = bool(np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER))
        fns["render via mjx.ray" + (" (no cylinders)" if has_cyl else "")] = (
            vm(lambda d: cam.render_mjx_ray(mm, d)), (data,))
        for f, a in fns.values():
            jax.block_until_ready(f(*a))
        parts = {name: np.inf for name in fns}
        for r in range(5):
            for name, (f, a) in fns.items():
                if r >= 2 and "mjx.ray" in name:
                    continue
                t0 = time.perf_counter()
                jax.block_until_ready(f(*a))
                parts[name] = min(parts[name], time.perf_counter() - t0)
        ov4 = int(jax.vmap(cam_t4.tile_overflow)(data).max())
        print(f"parts at 64 px, B=16, alternating rounds (ms per call; 4/tile drops up to {ov4} "
              f"geoms in the worst tile here):")
        for name, dt in parts.items():
            print(f"  {name:40s} {dt * 1e3:8.2f} ms  ({16 / dt:8.1f} frames/s)")

    # ---- MuJoCo's renderer
    mj = {}
    if not args.no_mujoco:
        depth_path = "/tmp/_render_bench_mj_depth.npy"
        mj = mujoco_renderer_fps(xml, res_list, 20, depth_path)
        ok = {k: v for k, v in mj.items() if isinstance(v, dict)}
        for k_, v in mj.items():
            if not isinstance(v, dict):
                print(f"mujoco.Renderer MUJOCO_GL={k_}: failed ({v})")
        if ok:
            backend, fps = next(iter(ok.items()))
            print(f"mujoco.Renderer MUJOCO_GL={backend}, one env at a time:")
            for res in res_list:
                print(f"  {res:4d}px: {fps[res]['fps']:8.1f} RGB+depth frames/s "
                      f"(RGB only {fps[res]['rgb_fps']:.1f})")
            # depth agreement (mid resolution, default state)
            res = res_list[len(res_list) // 2]
            d0 = mujoco.MjData(m)
            mujoco.mj_forward(m, d0)
            c = RGBDCamera.create(m, "static", res, res)
            dep = np.asarray(jax.jit(c.render)(None, mjx.put_data(m, d0))[1])
            mdep = np.load(depth_path)
            both = (dep < 0.99 * c.far) & (mdep < 0.99 * c.far)
            diff = np.abs(dep - mdep)[both]
            print(f"  depth vs MuJoCo's depth buffer at {res}px over {both.mean():.0%} of pixels: "
                  f"median |diff| {np.median(diff) * 1e3:.3f} mm, 99th pct {np.percentile(diff, 99) * 1e3:.2f} mm, "
                  f"{np.mean(diff > 0.01):.2%} pixels off by > 1 cm (silhouette edges)")
            print("ray-cast / mujoco.Renderer (RGB+depth frames/s ratio):")
            hdr = "  res   " + "".join(f"  B={b:<5d}" for b in batches)
            print(hdr)
            for res in res_list:
                print(f"  {res:4d}  " + "".join(f"  {table[(res, b)] / fps[res]['fps']:7.1f}" for b in batches))

    # ---- the env
    if args.env:
        try:
            import clover_jax.envs.env  # noqa: F401
        except ImportError as e:
            print(f"env: not available ({e})")
        else:
            cams = {"physics only": None,
                    "physics + 64px RGB-D": RGBDCamera.create(m, "static", 64, 64)}
            for label, (sps, comp) in env_steps(cams, args.scene, args.env_batch, args.env_steps).items():
                print(f"env step B={args.env_batch} {label:24s}: {sps:8.1f} steps/s (compile {comp:.0f}s)",
                      flush=True)


if __name__ == "__main__":
    main()
