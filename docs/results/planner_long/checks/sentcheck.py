"""Scene-D clips planned with their held-out sentence vs a training paraphrase of the same task (ad hoc)."""
import numpy as np, jax, jax.numpy as jnp
from clover_jax.data.loaders import FrameTable, PlannerClipLoader, denormalize_planner_frames
from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
from clover_jax.language import instructions
from clover_jax.envs import tasks
from data_pipelines.rlds_dataset import default_encoder
from experiments.eval_planner import action_agreement
from clover_jax.evaluation.video_metrics import change_metrics

n = 48
planner, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir("runs/planner_long", "ckpt"))
pol, pp, pm = load_model_from_checkpoint(resolve_checkpoint_dir("checkpoints/policy_idm_cpu", "p"))
table = FrameTable.load("data/clover_rlds/1.0.0", "validation", height=64, width=64)
loader = PlannerClipLoader(table, n, seed=0, num_frames=8, stride=5, stats=meta["dataset_stats"]["dataset"], prefetch=0)
orig = loader._gather
def gather(rows, epochs):
    out = orig(rows, epochs)
    out["task"] = np.asarray(table.seg_task)[table.frame_seg[loader.anchors[rows]]]
    return out
loader._gather = gather
clips = loader.batch_at(0); norm = loader.norm
task = clips["task"]
names = [tasks.TASK_NAMES[int(t)] if not isinstance(t, (str, bytes)) else (t.decode() if isinstance(t, bytes) else t) for t in task]
enc = default_encoder().encode([instructions.train_instructions(t)[0] for t in names])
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
print("tasks", names[:6])
for name, (tok, mask) in (("held-out sentence", (clips["lang_tokens"], clips["lang_mask"])),
                          ("training paraphrase", (np.asarray(enc["tokens"], np.float32), np.asarray(enc["mask"], bool)))):
    g, gd = plans(tok, mask)
    aa = action_agreement(*pol_t, c_rgb, c_d, g[:, 0], gd[:, 0], t_rgb[:, 0], t_d[:, 0])
    cm = change_metrics(g, t_rgb, c_rgb)
    print("scene D,", name, aa, "iou", np.round(cm["change_iou"], 3).tolist(), flush=True)
