"""Does zeroing small residuals (background speckle) make plans steer the IDM better? (ad hoc check)"""
import sys, numpy as np, jax, jax.numpy as jnp
from clover_jax.data.loaders import FrameTable, PlannerClipLoader, denormalize_planner_frames
from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
from experiments.eval_planner import action_agreement
from clover_jax.evaluation.video_metrics import change_metrics

ckpt = sys.argv[1]; n = int(sys.argv[2]); steps = int(sys.argv[3])
planner, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(ckpt, "ckpt"))
pol, pp, pm = load_model_from_checkpoint(resolve_checkpoint_dir("checkpoints/policy_idm_cpu", "p"))
table = FrameTable.load("data/clover_rlds/1.0.0", "validation", height=64, width=64)
loader = PlannerClipLoader(table, n, seed=0, num_frames=8, stride=5, stats=meta["dataset_stats"]["dataset"])
clips = loader.batch_at(0); norm = loader.norm
t_rgb, t_d = denormalize_planner_frames(clips["frames_rgbd"], norm)
c_rgb, c_d = denormalize_planner_frames(clips["cond_rgbd"], norm)
gen = []
for lo in range(0, n, 16):
    sl = slice(lo, lo + 16)
    keys = jax.random.split(jax.random.PRNGKey(lo), len(clips["cond_rgbd"][sl]))
    gen.append(np.asarray(planner.sample(params, keys, jnp.asarray(clips["cond_rgbd"][sl]), jnp.asarray(clips["lang_tokens"][sl]),
                                         jnp.asarray(clips["lang_mask"][sl]), num_steps=steps, guidance=4.0, loop="python")))
g_rgb, g_d = denormalize_planner_frames(np.concatenate(gen), norm)
pol_t = (pol, pp, pm["dataset_stats"])
for tau in (0.0, 0.05, 0.1, 0.2):
    d = np.abs(g_rgb[:, 0].astype(np.float32) - c_rgb.astype(np.float32)).max(-1) / 255.0
    keep = d > tau
    r = np.where(keep[..., None], g_rgb[:, 0], c_rgb); dd = np.where(keep, g_d[:, 0], c_d)
    aa = action_agreement(*pol_t, c_rgb, c_d, r, dd, t_rgb[:, 0], t_d[:, 0])
    cm = change_metrics(r[:, None], t_rgb[:, :1], c_rgb)
    print(f"steps {steps} tau {tau}: {aa} motion {float(cm['motion_pred'][0]):.4f} iou {float(cm['change_iou'][0]):.3f}", flush=True)
# reference: true frame 1 with small residuals kept only where the truth changes > 0.1 (what a perfect shrink keeps)
for k in (1, 2):
    aa = action_agreement(*pol_t, c_rgb, c_d, t_rgb[:, k], t_d[:, k], t_rgb[:, 0], t_d[:, 0])
    print(f"true frame {k+1} as sub-goal 1: {aa}")
