"""Scripted-expert success per task (from start states drawn like the chain protocol's) and the
expert-driven chain protocol's SR_1..SR_5 / average length.

    python -m benchmarks.expert_success --scenes A,B,C,D --seeds 8 --chains 100 --chain-scene D
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.envs import chains, layout, tasks
from clover_jax.envs.env import ACTION_FRAMES, EnvConfig, InitialCondition, PlayTableEnv
from clover_jax.envs.experts import ScriptedExpert
from clover_jax.envs.rollout import evaluate_chains, rollout_subtask


def task_start_conditions(name: str, n: int, rng: np.random.Generator):
    """n numeric initial conditions among CALVIN's start states in which `name` applies."""
    ok = [s for s in chains.initial_states() if chains.can_apply(s, name)]
    if not ok:
        raise ValueError(f"no CALVIN start state admits {name!r}")
    return [InitialCondition.from_numeric(chains.numeric_state(ok[i])) for i in rng.integers(0, len(ok), n)]


def per_task_success(scene: str, seeds: int, budget: int, seed: int = 0,
                     env_config: EnvConfig | None = None) -> dict[str, np.ndarray]:
    """{task: bool[seeds]} for every task whose precondition a start state can satisfy directly.
    Tasks that need a grasped or stacked block first (place_*, stack, unstack) are run after the
    expert of the task that creates that precondition (lift / stack) from the same episode."""
    env = PlayTableEnv(scene, env_config)
    expert = ScriptedExpert(env)
    rng = np.random.default_rng(seed)
    names, conds, pre = [], [], []
    setup = {"place_in_slider": "lift_{c}_block_table", "place_in_drawer": "lift_{c}_block_table",
             "stack_block": "lift_{c}_block_table", "unstack_block": "stack_block"}
    for name in tasks.TASK_NAMES:
        first = setup.get(name)
        for k in range(seeds):
            color = layout.BLOCKS[k % 3]
            if name.startswith("lift_") and name.endswith("_drawer"):
                # CALVIN's start states never have a block in the drawer: start with one there
                target = layout.BLOCKS.index(name.split("_")[1])
                loc = [0, 0, 0]
                loc[target] = 3
                if k % 2:
                    loc[(target + 1) % 3] = 1
                conds += [InitialCondition.from_numeric(dict(led=k % 2, lightbulb=0, slider="right", drawer="open", block_location=loc))]
                pre.append(-1)
            elif first is None:
                conds += task_start_conditions(name, 1, rng)
                pre.append(-1)
            elif name == "unstack_block":
                conds += [InitialCondition.from_numeric(dict(led=0, lightbulb=0, slider="right", drawer="closed", block_location=[0, 0, 0]))]
                pre.append(tasks.task_index(f"lift_{color}_block_table"))
            else:
                drawer = "open" if name == "place_in_drawer" else "closed"
                # the other block sits in the compartment the door covers, leaving the open one free
                loc = [0, 0, 0] if name == "stack_block" else [0, 0, 2 if k % 2 else 1]
                loc[k % 3] = 0
                conds += [InitialCondition.from_numeric(dict(led=0, lightbulb=0, slider="right" if k % 2 else "left", drawer=drawer, block_location=loc))]
                pre.append(tasks.task_index(first.format(c=color)))
            names.append(name)
    stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
    cond = stack(conds)
    tid = jnp.asarray([tasks.task_index(n) for n in names])
    pre_id = jnp.asarray(pre)
    stack_id = tasks.task_index("stack_block")

    # one compiled subtask program, run three times: an inactive row does not move, so each phase's
    # final states are the next phase's starts (three inlined loops cost three times the compile)
    reset = jax.jit(jax.vmap(env.reset))
    sub = jax.jit(lambda task_id, st, active: rollout_subtask(env, expert, task_id, st, budget, active=active))
    t0 = time.time()
    st = reset(jax.random.split(jax.random.PRNGKey(seed), len(names)), cond)
    has_pre = np.asarray(pre) >= 0
    r0 = sub(jnp.maximum(pre_id, 0), st, jnp.asarray(has_pre))
    # unstack needs a stack after the lift
    is_unstack = np.asarray(tid) == tasks.task_index("unstack_block")
    r1 = sub(jnp.full_like(tid, stack_id), r0.final, jnp.asarray(is_unstack & np.asarray(r0.success)))
    pre_ok = np.where(has_pre, np.asarray(r0.success), True) & np.where(is_unstack, np.asarray(r1.success), True)
    r = sub(tid, r1.final, jnp.ones(len(names), bool))
    ok, steps = np.asarray(r.success), np.asarray(r.steps)
    print(f"scene {scene}: {len(names)} episodes in {time.time() - t0:.0f} s (incl. compile)", flush=True)
    out = {}
    for name in tasks.TASK_NAMES:
        sel = np.array([n == name for n in names])
        out[name] = dict(success=ok[sel & pre_ok], setup_failures=int((sel & ~pre_ok).sum()),
                         mean_steps=float(steps[sel & pre_ok & ok].mean()) if (sel & pre_ok & ok).any() else float("nan"))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default="A,B,C,D")
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--budget", type=int, default=360)
    p.add_argument("--chains", type=int, default=100)
    p.add_argument("--chain-scene", default="D")
    p.add_argument("--action_frame", default="target", choices=ACTION_FRAMES,
                   help="the env's relative-action frame (clover_jax.envs.env.EnvConfig.action_frame)")
    p.add_argument("--pos_scale", type=float, default=EnvConfig.pos_scale, help="m per unit position action")
    p.add_argument("--rot_scale", type=float, default=EnvConfig.rot_scale, help="rad per unit rotation action")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    env_config = EnvConfig(action_frame=args.action_frame, pos_scale=args.pos_scale, rot_scale=args.rot_scale)
    report = {"per_task": {}, "chains": None}
    scenes = [s for s in args.scenes.split(",") if s]
    for scene in scenes:
        report["per_task"][scene] = per_task_success(scene, args.seeds, args.budget, env_config=env_config)
    if scenes:
        print(f"\n{'task':28s} " + " ".join(f"{s:>9s}" for s in scenes) + "   (successes / episodes; setup failures excluded)")
        for name in tasks.TASK_NAMES:
            cells = []
            for s in scenes:
                r = report["per_task"][s][name]
                cells.append(f"{int(r['success'].sum()):>4d}/{len(r['success']):<4d}")
            print(f"{name:28s} " + " ".join(cells))
        for s in scenes:
            allok = np.concatenate([r["success"] for r in report["per_task"][s].values()])
            worst = min(report["per_task"][s].items(), key=lambda kv: kv[1]["success"].mean() if len(kv[1]["success"]) else 1)
            print(f"scene {s}: overall {allok.mean():.3f}; worst task {worst[0]} {worst[1]['success'].mean():.2f}")
    if args.chains > 0:
        env = PlayTableEnv(args.chain_scene, env_config)
        cs = chains.generate_chains(args.chains, seed=0)
        t0 = time.time()
        res = evaluate_chains(env, ScriptedExpert(env), list(cs), jax.random.PRNGKey(0), budget=args.budget)
        print(f"\nexpert chains on scene {args.chain_scene} ({args.action_frame} action frame, "
              f"pos_scale {args.pos_scale}, rot_scale {args.rot_scale}): {args.chains} chains "
              f"in {time.time() - t0:.0f} s")
        print("SR_1..SR_5:", " ".join(f"{x:.3f}" for x in res["sr"]), f" average length {res['avg_len']:.3f}")
        fails = {}
        for c, n in zip(cs, res["num_successes"]):
            if n < len(c.tasks):
                fails[c.tasks[n]] = fails.get(c.tasks[n], 0) + 1
        print("first failed subtask counts:", dict(sorted(fails.items(), key=lambda kv: -kv[1])))
        report["chains"] = {"scene": args.chain_scene, "action_frame": args.action_frame, "pos_scale": args.pos_scale, "rot_scale": args.rot_scale, "n": args.chains, "sr": res["sr"].tolist(), "avg_len": res["avg_len"], "first_failures": fails}
    if args.json:
        ser = {"per_task": {s: {k: {"success_rate": float(v["success"].mean()) if len(v["success"]) else None, "n": int(len(v["success"])), "setup_failures": v["setup_failures"]} for k, v in d.items()} for s, d in report["per_task"].items()}, "chains": report["chains"]}
        with open(args.json, "w") as f:
            json.dump(ser, f, indent=1)


if __name__ == "__main__":
    main()
