"""Per-step trace of the first subtask of scene-D chains whose first task starts with PREFIX, under
one controller row: robot_obs (tool pose, gripper width, last gripper command), scene_obs, the
action, the sub-goal index and distance. Ad-hoc diagnostic (stop 45, grasps of gripper heads).
python docs/results/gripper_goal_label/grasp_trace.py PREFIX OUT.npz [--config.x=y ...]

The first `chains` chains of chain seed 0's 1000 whose first task starts with PREFIX; every subtask
runs as a fixed budget-step scan (evaluate_chains with a record function); the npz keeps the first."""
import sys
import numpy as np
import jax
from clover_jax.configs.evaluation import get_config
from clover_jax.configs.overrides import apply_overrides
from clover_jax.control import methods as methods_lib
from clover_jax.control.expert_assist import loop_state
from clover_jax.envs import chains as C
from clover_jax.envs.rollout import evaluate_chains
from experiments.evaluate import build_controller, check_config, evaluation_env

prefix, out = sys.argv[1], sys.argv[2]
cfg = get_config("cpu")
apply_overrides(cfg, sys.argv[3:])
rows = check_config(cfg)
allc = C.generate_chains(1000, seed=0)
chains = [c for c in allc if c.tasks[0].startswith(prefix)][: int(cfg.chains)]
env, _ = evaluation_env(cfg, "idm_ckpt")
ctrl = build_controller(rows[0].planner, cfg, env, size=env.config.image_size)

def rec(before, action, after, run, cs):
    ls = loop_state(cs)
    return after.obs["robot_obs"], after.obs["scene_obs"], action, run, ls.index, ls.distance, ls.num_plans

n = len(chains)
res = evaluate_chains(env, ctrl, chains, jax.random.PRNGKey(int(cfg.chain_seed)), budget=int(cfg.budget),
                      batch_size=n, progress=False, row_params=methods_lib.row_settings(rows[:1], n),
                      chain_ids=np.arange(n), record=rec)
first = [r[0] for r in res["recordings"]]
np.savez(out, tasks=np.array([c.tasks[0] for c in chains]), succ=np.asarray(res["num_successes"]),
         **{k: np.stack([f[i] for f in first]) for i, k in enumerate(("robot", "scene", "action", "run", "index", "dist", "plans"))})
print("first-subtask successes", int((np.asarray(res["num_successes"]) > 0).sum()), "of", n)
