"""How near the lookup's nearest clip is to scene-D frames, for one table against a larger one.

    python docs/results/planner_s63/lookup_density.py OUT.json TABLE_A [TABLE_B ...]

Each TABLE is a `retrieval_data` spec (one dataset, or several comma-separated). The queries are the
scene-D validation frames of data/clover_rlds/1.0.0 every 10 steps of each subtask segment, with the
segment's task; the lookup is the closed loop's (tail clips, object weight 3000, block shift
"full"), normalised with checkpoints/planner_cpu_fullres's statistics as the refining planner does.
Per task group it prints the mean lookup distance (feature distance + the weighted object term) and
the mean pixel offset between the task's block in the query and in the retrieved clip's first frame
(the shift that block_shift "full" then applies).
"""
import gc
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.control.retrieval_planner import TASK_BLOCK, retrieval_features, retrieval_planner_from_dataset
from clover_jax.data.loaders import FrameTable, normalize_planner_frames
from clover_jax.envs import tasks
from clover_jax.training.checkpoint import load_model_from_checkpoint


def group(name):
    for g in ("push_into_drawer", "push_", "lift_", "rotate_"):
        if name.startswith(g):
            return g.rstrip("_")
    return "other"


def main(out, *specs):
    _, _, meta = load_model_from_checkpoint("checkpoints/planner_cpu_fullres")
    stats = meta["dataset_stats"]
    val = FrameTable.load("data/clover_rlds/1.0.0", "validation", height=64, width=64)
    rows = np.concatenate([np.arange(s, e, 10) for s, e in zip(val.seg_start, val.seg_end)])
    names = [val.seg_task[s] for s in val.frame_seg[rows]]
    tids = jnp.asarray([tasks.task_index(n) for n in names], jnp.int32)
    lookup = {"tail_clips": True, "object_weight": 3000.0, "block_shift": "full"}
    report = {"queries": int(len(rows)), "lookup": lookup, "tables": {}}
    for spec in specs:
        rp = retrieval_planner_from_dataset(spec, 64, for_model=stats, lookup=lookup)
        q = normalize_planner_frames(val.rgb[rows], val.depth[rows], rp.norm)
        near = jax.jit(rp._nearest, static_argnums=())
        dist, offs = [], []
        for lo in range(0, len(rows), 256):
            qq = jnp.asarray(q[lo:lo + 256])
            j, found, offset = near(rp.params, tids[lo:lo + 256], qq, None)
            f = retrieval_features(qq, rp.pool)
            d = ((f - rp.params["feats"][j]) ** 2).sum(-1)
            dist.append(np.asarray(d))
            offs.append(np.asarray(jnp.linalg.norm(offset * 64.0, axis=-1)))
        dist, offs = np.concatenate(dist), np.concatenate(offs)
        per = {}
        for g in sorted({group(n) for n in names}):
            m = np.asarray([group(n) == g for n in names])
            blk = m & (TASK_BLOCK[np.asarray(tids)] >= 0)
            per[g] = {"queries": int(m.sum()), "feature_distance": float(dist[m].mean()),
                      "block_offset_px": float(offs[blk].mean()) if blk.any() else None}
        report["tables"][spec] = {"clips": rp.num_clips, **rp.table_identity, "by_group": per,
                                  "feature_distance": float(dist.mean())}
        print(spec, rp.num_clips, json.dumps(per, indent=1))
        del rp, near  # the next table is built after this one is freed (a union of three needs ~9 GB)
        gc.collect()
    with open(out, "w") as fh:
        json.dump(report, fh, indent=1)


if __name__ == "__main__":
    main(*sys.argv[1:])
