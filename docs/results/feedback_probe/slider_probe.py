"""Ad-hoc diagnostic (kept beside its output): slider lifts under the release's rule + dwell 5 against open
loop dt 5, IDM ensemble checkpoints/policy_idm_ens3_cpu, oracle planner with memory, the given chains of the
100 seed-1 chains (one batch of chains x 2 rows), per step: plan number, sub-goal index, steps on it, D, tool xyz
and opening now and at the sub-goal (the oracle's tool state), gripper command, the target block's xyz. From the
repository root: PYTHONPATH=. python docs/results/feedback_probe/slider_probe.py 43,50,70,74 > out.txt"""
import sys
import jax, jax.numpy as jnp, numpy as np
from clover_jax.compile_cache import enable_compilation_cache
enable_compilation_cache()
from clover_jax.configs.evaluation import get_config
from clover_jax.configs.overrides import apply_overrides
from clover_jax.control.closed_loop import tool_state
from clover_jax.envs.rollout import evaluate_chains
from clover_jax.envs import layout
from clover_jax.control import methods as methods_lib
from experiments import evaluate as ev

ids = [int(x) for x in sys.argv[1].split(",")]
cfg = apply_overrides(get_config("cpu"), ["--config.methods=timeout,open_loop", "--config.chains=100", "--config.chain_seed=1",
                                          "--config.idm_ckpt=checkpoints/policy_idm_ens3_cpu", "--config.control.min_dwell=5"])
rows = ev.check_config(cfg)
chains, seed = ev.evaluation_chains(cfg)
chains = [chains[i] for i in ids]
n = len(chains)
env, _ = ev.evaluation_env(cfg, "idm_ckpt")
ctrl = ev.build_controller("oracle", cfg, env, size=env.config.image_size)

def rec(before, action, after, run, cs):
    cs = ev.loop_state(cs)
    b = cs.index.shape[0]
    idx = jnp.minimum(cs.index, cs.plan_tool.shape[1] - 1)
    sub = cs.plan_tool[jnp.arange(b), idx]
    return (cs.distance, cs.index, cs.steps_on_subgoal, tool_state(before.obs["robot_obs"]), sub, action[:, 6], run,
            before.info["scene_obs"][:, 6:24], cs.num_plans)

res = evaluate_chains(env, ctrl, chains * len(rows), jax.random.PRNGKey(seed), budget=cfg.budget, batch_size=n * len(rows),
                      progress=True, row_params=methods_lib.row_settings(rows, n), record=rec, chain_ids=np.tile(np.asarray(ids), len(rows)))
names = [r.label for r in rows]
for e, subtasks in enumerate(res["recordings"]):
    c = ids[e % n]; m = names[e // n]
    for si, (d, index, sos, now, sub, grip, run, blocks, nplans) in enumerate(subtasks):
        task = chains[e % n].tasks[si]
        t = np.nonzero(run)[0]
        ok = si < res["num_successes"][e]
        print(f"== {m} chain {c} subtask {si} {task} steps {len(t)} success {ok}")
        if "slider" not in task or "lift" not in task:
            continue
        bi = [b for b in layout.BLOCKS if b in task][0]; bi = layout.BLOCKS.index(bi)
        for s in t[:200]:
            bp = blocks[s, 6 * bi:6 * bi + 3]
            print(f"  t{s:3d} plan{nplans[s]} idx {index[s]} sos {sos[s]:2d} D {d[s]:.3f} tool {now[s,0]:+.3f},{now[s,1]:+.3f},{now[s,2]:.3f} "
                  f"w {now[s,3]:.3f} | sub {sub[s,0]:+.3f},{sub[s,1]:+.3f},{sub[s,2]:.3f} w {sub[s,3]:.3f} | grip {grip[s]:+.0f} | block {bp[0]:+.3f},{bp[1]:+.3f},{bp[2]:.3f}")
