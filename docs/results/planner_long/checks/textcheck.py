"""Do plans depend on the instruction? Sample the same clips with each clip's own sentence and with
another clip's (rolled by one in the batch); compare to the truth (ad hoc check)."""
import sys, numpy as np, jax, jax.numpy as jnp
from clover_jax.data.loaders import FrameTable, PlannerClipLoader, denormalize_planner_frames
from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
from experiments.eval_planner import action_agreement
from clover_jax.evaluation.video_metrics import change_metrics

ckpt, n, split = sys.argv[1], int(sys.argv[2]), sys.argv[3]
planner, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(ckpt, "ckpt"))
pol, pp, pm = load_model_from_checkpoint(resolve_checkpoint_dir("checkpoints/policy_idm_cpu", "p"))
table = FrameTable.load("data/clover_rlds/1.0.0", split, height=64, width=64)
loader = PlannerClipLoader(table, n, seed=0, num_frames=8, stride=5, stats=meta["dataset_stats"]["dataset"])
clips = loader.batch_at(0); norm = loader.norm
t_rgb, t_d = denormalize_planner_frames(clips["frames_rgbd"], norm)
c_rgb, c_d = denormalize_planner_frames(clips["cond_rgbd"], norm)
pol_t = (pol, pp, pm["dataset_stats"])
def plans(tok, mask):
    gen = []
    for lo in range(0, n, 16):
        sl = slice(lo, lo + 16)
        keys = jax.random.split(jax.random.PRNGKey(lo), len(clips["cond_rgbd"][sl]))
        gen.append(np.asarray(planner.sample(params, keys, jnp.asarray(clips["cond_rgbd"][sl]), jnp.asarray(tok[sl]),
                                             jnp.asarray(mask[sl]), num_steps=10, guidance=4.0, loop="python")))
    return denormalize_planner_frames(np.concatenate(gen), norm)
own = plans(clips["lang_tokens"], clips["lang_mask"])
other = plans(np.roll(clips["lang_tokens"], 1, 0), np.roll(clips["lang_mask"], 1, 0))
for name, (g, gd) in (("own sentence", own), ("another clip's sentence", other)):
    aa = action_agreement(*pol_t, c_rgb, c_d, g[:, 0], gd[:, 0], t_rgb[:, 0], t_d[:, 0])
    cm = change_metrics(g, t_rgb, c_rgb)
    print(split, name, aa, "iou", np.round(cm["change_iou"], 3).tolist(), flush=True)
diff = np.abs(own[0].astype(np.float32) - other[0].astype(np.float32)).mean(axis=(0, 2, 3, 4)) / 255.0
print(split, "mean |own - other| per k", np.round(diff, 4).tolist())
