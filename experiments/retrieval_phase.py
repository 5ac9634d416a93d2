"""How well the retrieval planner's plans steer the IDM at each phase of a task (a diagnostic).

  python -m experiments.retrieval_phase --policy checkpoints/policy_idm_ens3_cpu \
      --data data/clover_rlds/1.0.0 --out docs/results/planner_s53/retrieval_phase.json

Validation clips (scene D) are grouped by where they start in their demonstration segment: at its
first frame (where the closed loop makes a subtask's first plan), 20-29 and 40-49 frames in, and
in its last 10 frames (clips that run past the segment's end repeat its last frame). For each group
and each retrieval table (with and without `tail_clips`, clover_jax.data.loaders.planner_clip_anchors)
it reports the IDM's action agreement towards the lookup's plan frames against its action towards
the true frame 1 (`experiments.eval_planner.action_agreement`) and the goal-embedding distance of
the plan frames to the true ones, beside copy-frame's. A closed loop that plans again in the middle
of a task (a second plan, or a receding horizon) is as good as the plans it gets there.

--object_weights W1,W2 adds tail-clip tables whose lookup also weighs where the task's block is
(RetrievalPlanner.object_weight); --block_shifts full,ramp,hand adds, for each of those, the same table
with the clip's change moved by its block's (or, "hand", its hand's) offset (RetrievalPlanner.block_shift); --tasks blocks
draws the clips from the tasks that name a block only (rotate, push, lift), where those terms act;
--match_holding adds each object table again with RetrievalPlanner.match_holding. Every table also
reports its holding agreement: the share of lookups whose clip's hand holds an object exactly when
the episode's does (a clip of the other grasp phase shows the wrong half of a task).
Tables of the same split share one copy of its frames.
"""
from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments.reporting import emit_report

PHASES = ("start", "20-29", "40-49", "last 10")


def phase_rows(offset: np.ndarray, seg_len: np.ndarray) -> dict:
    """Anchor rows of each phase group: offset [N] of each clip's first frame within its segment,
    seg_len [N] that segment's length."""
    return {"start": np.nonzero(offset == 0)[0], "20-29": np.nonzero((offset >= 20) & (offset < 30))[0],
            "40-49": np.nonzero((offset >= 40) & (offset < 50))[0], "last 10": np.nonzero(seg_len - offset <= 10)[0]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy", default="checkpoints/policy_idm_ens3_cpu")
    p.add_argument("--data", default="data/clover_rlds/1.0.0")
    p.add_argument("--clips", type=int, default=96, help="clips per phase group (fewer where a group has fewer)")
    p.add_argument("--num_frames", type=int, default=8)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--object_weights", default="", help="comma-separated object_weight values for extra "
                   "tail-clip tables (beyond the paper)")
    p.add_argument("--block_shifts", default="", help="comma-separated block_shift modes (full, ramp, hand) added to "
                   "each --object_weights table")
    p.add_argument("--match_holding", action="store_true", help="adds each --object_weights table again with "
                   "match_holding (beyond the paper: clips in the episode's grasp phase, from robot_obs)")
    p.add_argument("--tasks", default="all", choices=("all", "blocks"), help="which tasks' clips are scored")
    p.add_argument("--out", default="outputs/retrieval_phase.json")
    a = p.parse_args(argv)
    if a.clips < 1:
        p.error("--clips must be >= 1")
    try:
        weights = [float(w) for w in a.object_weights.split(",") if w.strip()]
    except ValueError:
        p.error(f"--object_weights must be comma-separated numbers, got {a.object_weights!r}")
    from clover_jax.control.retrieval_planner import (BLOCK_SHIFTS, TASK_BLOCK, Observed, RetrievalPlanner,
                                                      check_object_weight)

    shifts = [m.strip() for m in a.block_shifts.split(",") if m.strip()]
    try:
        for w in weights:
            check_object_weight(w)
    except ValueError as e:
        p.error(str(e))
    bad = [m for m in shifts if m not in BLOCK_SHIFTS or m == "off"]
    if bad:
        p.error(f"--block_shifts takes modes from {BLOCK_SHIFTS[1:]}, got {bad}")
    if a.match_holding and not weights:
        p.error("--match_holding adds variants of the --object_weights tables: give --object_weights")
    if shifts and not weights:
        p.error("--block_shifts needs --object_weights (the shift uses the object term's block centres)")
    from clover_jax.data.loaders import (FrameTable, PlannerClipLoader, denormalize_planner_frames, holding_target,
                                         normalize_planner_frames)
    from clover_jax.envs import tasks
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir
    from data_pipelines.rlds_dataset import default_encoder
    from experiments.eval_planner import action_agreement, goal_distance

    policy, params, meta = load_model_from_checkpoint(resolve_checkpoint_dir(a.policy, "--policy"))
    norm, size, k = meta["dataset_stats"], policy.image_size, a.num_frames
    val = FrameTable.load(a.data, "validation", height=size, width=size)
    train = FrameTable.load(a.data, "train", height=size, width=size)
    report = {"data": a.data, "policy": a.policy, "seed": a.seed, "num_frames": k, "stride": a.stride, "tables": {}}
    if a.tasks != "all":
        report["tasks"] = a.tasks
    tables: dict = {}

    def lookup_table(**options):
        """A RetrievalPlanner over the train split whose frames are the first table's: one copy
        (several GB at the CPU preset), each new one dropped as soon as it is built."""
        ret = RetrievalPlanner(train, num_frames=k, stride=a.stride, require_all_tasks=False, **options)
        if tables:
            first = next(iter(tables.values())).params
            ret.params["rgb"], ret.params["depth"] = first["rgb"], first["depth"]
        return ret

    tables["fitting_clips"] = lookup_table()
    tables["tail_clips"] = lookup_table(tail_clips=True)
    for w in weights:
        tables[f"tail_clips_object{w:g}"] = obj = lookup_table(tail_clips=True, object_weight=w)
        for m in shifts:  # the same table (params) with another shift
            tables[f"tail_clips_object{w:g}_shift_{m}"] = obj.with_lookup(block_shift=m)
        if a.match_holding:  # each of those tables again, looking up clips in the episode's grasp phase
            for name in [n for n in tables if n.startswith(f"tail_clips_object{w:g}")]:
                tables[f"{name}_holding"] = tables[name].with_lookup(match_holding=True)
    stats = tables["fitting_clips"].dataset_stats  # the train split's, the same for every table
    ld = PlannerClipLoader(val, 8, num_frames=k, stride=a.stride, stats=stats, encoder=default_encoder(),
                           tail_clips=True)
    seg = val.frame_seg[ld.anchors]
    groups = phase_rows(ld.anchors - val.seg_start[seg], (val.seg_end - val.seg_start)[seg])
    if a.tasks == "blocks":
        names_block = TASK_BLOCK[[tasks.task_index(val.seg_task[s]) for s in seg]] >= 0
        groups = {g: r[names_block[r]] for g, r in groups.items()}
    rng = np.random.default_rng(a.seed)
    out = {name: {} for name in tables}
    for name in PHASES:
        rows = np.sort(rng.choice(groups[name], min(a.clips, len(groups[name])), replace=False))
        clips = ld.clips_at(rows)
        tids = jnp.asarray([tasks.task_index(val.seg_task[s]) for s in seg[rows]], jnp.int32)
        cr, cd = denormalize_planner_frames(clips["cond_rgbd"], ld.norm)
        tr, td = denormalize_planner_frames(clips["frames_rgbd"], ld.norm)
        t_cond = ld.anchors[rows]
        now = Observed(obs={"rgb": jnp.asarray(cr), "depth": jnp.asarray(cd), "robot_obs": jnp.asarray(val.robot_obs[t_cond])})
        hold_now = holding_target(val.robot_obs[t_cond]) > 0
        copy = goal_distance(policy, params, norm, np.repeat(cr[:, None], k, 1), np.repeat(cd[:, None], k, 1), tr, td)
        for table, ret in tables.items():
            plan = jax.jit(ret.plan)(ret.params, tids, now)
            pr, pd = np.asarray(plan["rgb"]), np.asarray(plan["depth"])
            agree = action_agreement(policy, params, norm, cr, cd, pr, pd, tr[:, 0], td[:, 0])
            cur = normalize_planner_frames(jnp.asarray(cr), jnp.asarray(cd), ret.norm)  # as ret.plan normalises
            j = np.asarray(jax.jit(ret.neighbours)(ret.params, tids, cur, holding=ret.holding_of(now)))
            hold_clip = np.asarray(ret.params["holding"])[j]
            out[table][name] = {"clips": int(len(rows)), **agree,
                               # the grasp phase: the share of lookups whose clip's hand holds as the episode's does
                               "holding_agreement": round(float((hold_clip == hold_now).mean()), 4),
                               "episodes_holding": int(hold_now.sum()),
                               "goal_embedding_distance": [round(float(x), 5) for x in goal_distance(
                                   policy, params, norm, pr, pd, tr, td)],
                               "copy_frame_goal_embedding_distance": [round(float(x), 5) for x in copy]}
            print(f"{table} {name:8s} clips {len(rows)} action cosine by plan frame "
                  f"{np.round(agree['action_cosine_by_goal'], 2)}, holding agreement "
                  f"{out[table][name]['holding_agreement']:.2f}", file=sys.stderr)
    for table, ret in tables.items():
        report["tables"][table] = {"train_clips": ret.num_clips, "phases": out[table]}
    emit_report(report, a.out)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
