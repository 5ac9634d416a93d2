"""Ad-hoc diagnostic (kept beside its output): replay the first 16 seed-0 chains (one batch of 16, so
per-chain results match the full run) under `timeout` with reach_query=tool, D_S 0.02 m, and print
the steps of chain 5 around its diverged physics steps. Run from the repository root:
    PYTHONPATH=. python docs/results/oracle_memory/reach_tool/diverge_probe.py 5 > diverge_probe.txt
(diverge_probe_chain5_before_fix.txt: the env before MAX_QVEL and the velocity reset; _after_fix: now.)
"""
import sys
import jax, jax.numpy as jnp, numpy as np
from clover_jax.compile_cache import enable_compilation_cache
enable_compilation_cache()
from clover_jax.configs.evaluation import get_config
from clover_jax.configs.overrides import apply_overrides
from clover_jax.envs import layout
from clover_jax.envs.rollout import evaluate_chains
from clover_jax.control import methods as methods_lib
from experiments import evaluate as ev

CHAIN = int(sys.argv[1]) if len(sys.argv) > 1 else 5
cfg = apply_overrides(get_config("cpu"), ["--config.methods=timeout", "--config.chains=16",
                                          "--config.control.reach_query=tool", "--config.control.d_s=0.02"])
rows = ev.check_config(cfg)
chains, seed = ev.evaluation_chains(cfg)
env, _ = ev.evaluation_env(cfg, "idm_ckpt")
ctrl = ev.build_controller("oracle", cfg, env, size=env.config.image_size)

def rec(before, action, after, run, cs):
    return dict(div=after.metrics["diverged_steps"], qvel=jnp.max(jnp.abs(after.data.qvel), axis=-1),
                qvel_before=jnp.max(jnp.abs(before.data.qvel), axis=-1),
                tcp=after.info["robot_obs"][..., layout.TCP_POS], target=after.info["target_pos"],
                joints=after.info["robot_obs"][..., layout.ARM_JOINTS], width=after.info["robot_obs"][..., layout.GRIPPER_WIDTH],
                action=action, run=run, ncon=jnp.sum(after.data.contact.dist < 0, axis=-1) if hasattr(after.data, "contact") else run,
                mindist=jnp.min(after.data.contact.dist, axis=-1) if hasattr(after.data, "contact") else run)

res = evaluate_chains(env, ctrl, list(chains), jax.random.PRNGKey(int(cfg.chain_seed)), budget=int(cfg.budget),
                      batch_size=int(cfg.batch), progress=True, row_params=methods_lib.row_settings(rows, 16), record=rec)
print("num_successes", res["num_successes"].tolist())
for si, r in enumerate(res["recordings"][CHAIN]):
    t = np.nonzero(r["run"])[0]
    div = np.diff(np.concatenate([[r["div"][0]], r["div"]]))
    first = np.nonzero(r["div"] > (r["div"][0] if False else 0))[0]
    print(f"chain {CHAIN} subtask {si} task {chains[CHAIN].tasks[si]}: steps {len(t)}, diverged (cumulative at end) {int(r['div'][t[-1]]) if len(t) else 0}")
    if len(first):
        f = first[0]
        for s in range(max(0, f - 6), min(len(t), f + 8)):
            print(f"  t{s:3d} div {int(r['div'][s])} qvel {r['qvel_before'][s]:.2f}->{r['qvel'][s]:.2f} tcp {np.round(r['tcp'][s], 3)} target {np.round(r['target'][s], 3)} "
                  f"width {r['width'][s]:.3f} act {np.round(r['action'][s], 2)} ncon {r['ncon'][s]} mindist {r['mindist'][s]:.4f}")
        print("  joints at first divergence", np.round(r["joints"][f], 3))
print("per chain: max |qvel| over the steps it ran, diverged steps (cumulative over the chain)")
for c, subs in enumerate(res["recordings"]):
    q = [float(r["qvel"][np.nonzero(r["run"])[0]].max()) for r in subs if r["run"].any()]
    d = [int(r["div"][np.nonzero(r["run"])[0][-1]]) for r in subs if r["run"].any()]
    print(c, "max qvel per subtask", np.round(q, 1).tolist(), "diverged", d)
