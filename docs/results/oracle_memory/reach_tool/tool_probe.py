"""Ad-hoc diagnostic (kept beside its output): per-step tool reach distance under Algorithm 1 with
reach_query=tool, D_S 0.04 m, the first N seed-0 chains, 120-step budget. Run from the repository root:
    PYTHONPATH=. python docs/results/oracle_memory/reach_tool/tool_probe.py 4 > tool_probe_first4chains.txt
"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
from clover_jax.compile_cache import enable_compilation_cache
enable_compilation_cache()
from clover_jax.configs.evaluation import get_config
from clover_jax.configs.overrides import apply_overrides
from clover_jax.control.closed_loop import tool_state
from clover_jax.envs.rollout import evaluate_chains
from clover_jax.control import methods as methods_lib
from experiments import evaluate as ev

n = int(sys.argv[1])
cfg = apply_overrides(get_config("cpu"), ["--config.methods=clover_oracle", f"--config.chains={n}",
                                          "--config.control.reach_query=tool", "--config.control.d_s=0.04"])
rows = ev.check_config(cfg)
chains, seed = ev.evaluation_chains(cfg)
env, _ = ev.evaluation_env(cfg, "idm_ckpt")
ctrl = ev.build_controller("oracle", cfg, env, size=env.config.image_size)

def rec(before, action, after, run, cs):
    cs = ev.loop_state(cs)
    b = cs.index.shape[0]
    idx = jnp.minimum(cs.index, cs.plan_tool.shape[1] - 1)
    sub = cs.plan_tool[jnp.arange(b), idx]
    return cs.distance, cs.index, tool_state(before.obs["robot_obs"]), sub, action[:, 6], run

res = evaluate_chains(env, ctrl, list(chains), jax.random.PRNGKey(0), budget=120, batch_size=n, progress=True,
                      row_params=methods_lib.row_settings(rows, n), record=rec)
for c, subtasks in enumerate(res["recordings"]):
    for si, (d, index, now, sub, grip, run) in enumerate(subtasks):
        t = np.nonzero(run)[0]
        print(f"chain {c} subtask {si} task {chains[c].tasks[si]} steps {len(t)}")
        for s in t[::3][:40]:
            print(f"  t{s:3d} idx {index[s]} D {d[s]:.3f} pos_gap {np.linalg.norm(now[s,:3]-sub[s,:3]):.3f} w_now {now[s,3]:.3f} w_sub {sub[s,3]:.3f} grip {grip[s]:+.0f}")
