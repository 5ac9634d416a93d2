"""Offline evaluation of a trained policy (IDM or BC) on demonstration pairs of a split.

    python -m experiments.eval_policy --ckpt runs/policy [--data data/clover_rlds/1.0.0] \
        --split validation --scene D [--out outputs/eval_policy/idm.json]

--data defaults to the dataset the checkpoint trained on; data rendered differently from it
(another scene version or supersampling, by the appearance signatures) is refused.

Pairs: every frame t of every task segment (on --scene) that has a later frame in its segment,
with *every* goal offset k in 1..min(k_max, frames left) (the training distribution of k is
uniform on the same range, so each k is weighted equally per anchor). Frames are normalised as in
training with the depth statistics stored in the checkpoint.

Figures (JSON on stdout and in --out):
  action_mse          mean over pairs and the 6 dims of (pred - recorded)^2 (actions in [-1, 1])
  action_mse_per_dim  the same per dim (x, y, z, roll, pitch, yaw)
  gripper_acc         sign of the gripper logit == recorded gripper command (open = +1)
  gripper_acc_goal_label  the same sign test against the command in force at the goal frame
                      (what an IDM trained with data.gripper_label "goal" learns)
  gripper_acc_at_threshold  the controller's rule (close when 1 - sigmoid > control threshold)
  per_k               action_mse and gripper_acc per goal offset k
  gripper_by_context  gripper_acc (controller rule) split by what the recorded command does over
                      [t, t + k): "steady_open", "steady_closed" (no change) or "changes" (it
                      switches before the goal frame), each with its pair count; and per task
  gripper_hysteresis  accuracy of the controller's two-threshold rule (an open gripper closes when
                      P(close) > c, a closed one opens when P(close) < o) for a grid of (c, o),
                      with the recorded previous command as the rule's memory (optimistic: in
                      closed loop the memory is the policy's own last command)
  gripper_probe       (IDMs trained with the gripper-state probe only) the probes' mean absolute
                      error on the recorded opening (0 closed .. 1 open) of the current and the
                      goal frame, and how often "opening > 0.5" is right, overall and for
                      frames whose recorded opening is above / below 0.5
  empty_grasp         (IDMs whose gripper head reads the opening only) the same pairs with the
                      current opening replaced by EMPTY_GRASP_PROBE_OPENING (fingers closed on
                      nothing, a state demonstrations never show): the share on which the
                      controller's rule opens the gripper (a retry), overall and on the pairs whose
                      goal frame shows a held block (data.empty_grasp_fraction trains it)
  pose_probe          (IDMs trained with the tool-pose probe only) the probes' held-out R^2 per
                      target dim (clover_jax.data.loaders.tool_pose_target: x, y, z, yaw,
                      cos 2 yaw, sin 2 yaw) for the current and the goal frame, and the probes'
                      yaw-change error: |(probe(goal) - probe(cur)) - true change| of the yaw,
                      rad, against predicting no change
  action_magnitude    per dim (x, y, z, roll, pitch, yaw), on the pairs whose label moves that dim
                      (|label| > MOVING_LABEL): how much of the label's size the prediction
                      carries, mean(pred * sign(label)) / mean(|label|) ("ratio"; 1 = full speed,
                      below 1 the policy moves slower than the demonstrations), the slope of a
                      least-squares fit pred ~ label over all pairs, and the share of moving pairs;
                      1 / ratio measured on the training scenes is what `control.arm_gain`
                      (experiments.evaluate) takes to restore the demonstrations' speed
  baselines           the same MSE for predicting 0 and for predicting the train split's mean
                      action, and the majority-class gripper accuracy, to read the figures against
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from clover_jax.data.loaders import (POSE_TARGET_DIM, POSE_YAW, POSE_YAW_SCALE, FrameTable, goal_gripper_label,
                                     gripper_opening, holding_target, normalize_policy_frames, previous_frames, tool_pose_target)
from clover_jax.envs import scene as scene_lib
from clover_jax.training.checkpoint import resolve_checkpoint_dir
from experiments.embedding_distance import depth_normalisation
from experiments.reporting import emit_report

DIM_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
MOVING_LABEL = 0.3  # |label| above this: the demonstration moves that dim at that step (actions in [-1, 1])


def enumerate_pairs(table: FrameTable, k_max: int, scene: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(anchor frame t [P], goal frame g [P]): all pairs g = t + k, 1 <= k <= k_max, inside a segment."""
    if k_max < 1:
        raise ValueError(f"k_max must be >= 1, got {k_max}")
    last = table.seg_end[table.frame_seg] - 1
    keep = np.arange(table.num_frames) < last
    if scene:
        from experiments.embedding_distance import segment_episodes

        seg_scene = np.asarray(table.episode_scene)[segment_episodes(table)]
        if not np.any(seg_scene == scene):
            raise ValueError(f"split {table.split!r} has no episode on scene {scene!r} "
                             f"(scenes: {sorted(set(table.episode_scene))})")
        keep &= seg_scene[table.frame_seg] == scene
    t_all = np.flatnonzero(keep)
    room = np.minimum(last[t_all] - t_all, k_max)
    ts, gs = [], []
    for k in range(1, k_max + 1):
        sel = t_all[room >= k]
        ts.append(sel)
        gs.append(sel + k)
    return np.concatenate(ts), np.concatenate(gs)


def action_magnitude(pred: np.ndarray, label: np.ndarray, moving: float = MOVING_LABEL) -> dict:
    """pred, label [P, 6] -> {dim name: {"ratio", "slope", "moving_share"}} (module docstring,
    action_magnitude). A dim with no moving pair has ratio None."""
    if pred.shape != label.shape or pred.ndim != 2 or pred.shape[1] != len(DIM_NAMES):
        raise ValueError(f"pred and label must both be [P, {len(DIM_NAMES)}], got {pred.shape} and {label.shape}")
    out = {}
    for j, name in enumerate(DIM_NAMES):
        p, a = pred[:, j].astype(np.float64), label[:, j].astype(np.float64)
        m = np.abs(a) > moving
        ratio = float(np.mean(p[m] * np.sign(a[m])) / np.mean(np.abs(a[m]))) if m.any() else None
        slope = float(np.polyfit(a, p, 1)[0]) if a.std() > 0 else None
        out[name] = {"ratio": ratio, "slope": slope, "moving_share": float(m.mean())}
    return out


def gripper_breakdown(table: FrameTable, t: np.ndarray, g: np.ndarray, pred_open: np.ndarray) -> dict:
    """Gripper accuracy of `pred_open` (bool [P], the prediction for pair (t, g)) by context: the
    recorded command (open = action[..., 6] > 0) over frames t..g-1 stays open, stays closed, or
    changes; and per task of the pair's segment. {"steady_open" | "steady_closed" | "changes":
    {"n", "acc"}, "per_task": {task: {"n", "closed_share", "acc"}}} (acc None where n = 0)."""
    cmd_open = table.action[:, 6] > 0
    # a switch inside [t, g - 1]: compare against a prefix count of switches between neighbours
    switches = np.r_[0, np.cumsum(cmd_open[1:] != cmd_open[:-1])]
    changes = switches[g - 1] != switches[t]
    label = cmd_open[t]
    right = pred_open == label

    def cell(m):
        n = int(m.sum())
        return {"n": n, "acc": float(right[m].mean()) if n else None}

    out = {"steady_open": cell(~changes & label), "steady_closed": cell(~changes & ~label), "changes": cell(changes)}
    task = np.asarray(table.seg_task)[table.frame_seg[t]]
    out["per_task"] = {str(k): dict(cell(task == k), closed_share=float(np.mean(~label[task == k])))
                       for k in sorted(set(task.tolist()))}
    return out


HYSTERESIS_GRID = ((0.4, 0.4), (0.4, 0.1), (0.6, 0.1), (0.8, 0.1), (0.9, 0.1), (0.95, 0.05))


def gripper_hysteresis(table: FrameTable, t: np.ndarray, p_close: np.ndarray, grid=HYSTERESIS_GRID) -> dict:
    """{"close>c,open<o": accuracy} of the two-threshold gripper rule on pairs anchored at t
    (p_close [P]); the memory is the recorded command of frame t - 1 (the table's previous frame:
    at an episode's first frame, one per episode, that is the previous episode's last command).
    The rule is the controller's (`clover_jax.models.policy.gripper_closes`)."""
    from clover_jax.models.policy import gripper_closes

    cmd_open = table.action[:, 6] > 0
    prev_open = np.where(t > 0, cmd_open[np.maximum(t - 1, 0)], True)
    label = cmd_open[t]
    out = {}
    for c, o in grid:
        pred_open = ~gripper_closes(p_close, c, ~prev_open, o)
        out[f"close>{c:g},open<{o:g}"] = float(np.mean(pred_open == label))
    return out


def probe_report(table: FrameTable, t: np.ndarray, g: np.ndarray, pred_w: np.ndarray) -> dict:
    """The gripper-state probes against the recorded opening; pred_w [2, N] (current, goal frame)."""
    out = {}
    for j, (name, frames) in enumerate((("cur", t), ("goal", g))):
        true = gripper_opening(table.robot_obs[frames])
        pred = pred_w[j]
        right = (pred > 0.5) == (true > 0.5)
        out[name] = {"mae": float(np.mean(np.abs(pred - true))), "open_closed_acc": float(right.mean()),
                     "acc_when_open": float(right[true > 0.5].mean()) if np.any(true > 0.5) else None,
                     "acc_when_closed": float(right[true <= 0.5].mean()) if np.any(true <= 0.5) else None,
                     "fraction_open": float(np.mean(true > 0.5))}
    return out


POSE_DIM_NAMES = ("x", "y", "z", "yaw", "cos2yaw", "sin2yaw")


def pose_probe_report(table: FrameTable, t: np.ndarray, g: np.ndarray, pred_pose: np.ndarray) -> dict:
    """The tool-pose probes against the recorded pose; pred_pose [2, N, POSE_TARGET_DIM] (current, goal)."""
    out = {}
    truths = []
    for j, (name, frames) in enumerate((("cur", t), ("goal", g))):
        true = tool_pose_target(table.robot_obs[frames])
        truths.append(true)
        ss_res = np.sum((pred_pose[j] - true) ** 2, axis=0)
        ss_tot = np.sum((true - true.mean(0)) ** 2, axis=0)
        out[f"r2_{name}"] = {nm: float(1.0 - r / max(tt, 1e-12)) for nm, r, tt in zip(POSE_DIM_NAMES, ss_res, ss_tot)}
    turn = np.angle(np.exp(1j * (truths[1][:, POSE_YAW] - truths[0][:, POSE_YAW]) * POSE_YAW_SCALE))
    probed = (pred_pose[1, :, POSE_YAW] - pred_pose[0, :, POSE_YAW]) * POSE_YAW_SCALE
    out["yaw_change_mae_rad"] = float(np.mean(np.abs(probed - turn)))
    out["yaw_change_mae_rad_if_zero"] = float(np.mean(np.abs(turn)))
    return out


def evaluate(ckpt: str, data: str, *, split: str = "validation", scene: str | None = "D", batch_size: int = 256,
             use_ema: bool = True, progress: bool = True, max_pairs: int = 0, seed: int = 0) -> dict:
    import jax
    import jax.numpy as jnp

    from clover_jax.models.policy import gripper_closes
    from clover_jax.training.checkpoint import load_model_from_checkpoint

    t0 = time.time()
    d = resolve_checkpoint_dir(ckpt, "--ckpt")
    policy, params, meta = load_model_from_checkpoint(d, use_ema=use_ema)
    cfg = meta["config"]
    k_max = int(cfg["data"]["k_max"])
    threshold = float(cfg["control"]["gripper_close_threshold"])
    size = int(policy.image_size)
    data = data or cfg["data"]["path"]
    table = FrameTable.load(data, split, height=size, width=size, progress=progress)
    scene_lib.check_frames_match(table.scene_signature, meta.get("dataset_stats"), f"--ckpt {d!r}", data)
    t, g = enumerate_pairs(table, k_max, scene)
    if max_pairs and max_pairs < len(t):
        sel = np.sort(np.random.default_rng(seed).choice(len(t), size=max_pairs, replace=False))
        t, g = t[sel], g[sel]
    norm = depth_normalisation(meta, table)

    module = getattr(policy, "module", None)  # an IDM ensemble has no probes' outputs
    probe = bool(getattr(module, "gripper_probe", False))
    pose_probe = bool(getattr(module, "pose_probe", False))

    @jax.jit
    def predict(p, batch):
        out = policy.apply(p, batch)
        widths = (out["gripper_open_cur_pred"], out["gripper_open_goal_pred"]) if probe else ()
        poses = (out["tool_pose_cur_pred"], out["tool_pose_goal_pred"]) if pose_probe else ()
        return out["action"], out["gripper_logit"], widths, poses

    n = len(t)
    bs = min(batch_size, n)
    pred_a = np.empty((n, 6), np.float32)
    pred_l = np.empty((n,), np.float32)
    pred_w = np.empty((2, n), np.float32)
    pred_pose = np.empty((2, n, POSE_TARGET_DIM), np.float32) if pose_probe else None
    empty_probe = policy.kind == "idm" and bool(policy.reads_opening)
    pred_l_empty = np.empty((n,), np.float32) if empty_probe else None
    starts = range(0, n, bs)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="eval pairs", unit="batch", file=sys.stderr)
    for i in starts:
        idx = np.arange(i, min(i + bs, n))
        pad = bs - len(idx)
        idx_p = np.r_[idx, np.full(pad, idx[-1])] if pad else idx
        rc, dc = normalize_policy_frames(table.rgb[t[idx_p]], table.depth[t[idx_p]], norm)
        batch = {"rgb_cur": rc, "depth_cur": dc}
        if policy.kind == "idm":
            rg, dg = normalize_policy_frames(table.rgb[g[idx_p]], table.depth[g[idx_p]], norm)
            batch.update(rgb_goal=rg, depth_goal=dg)
            if policy.motion_offset:
                pv = previous_frames(table, t[idx_p], policy.motion_offset)
                batch["rgb_prev"], batch["depth_prev"] = normalize_policy_frames(table.rgb[pv], table.depth[pv], norm)
            if policy.reads_opening:
                batch["gripper_open_cur"] = gripper_opening(table.robot_obs[t[idx_p]])
        else:
            batch["lang_emb"] = table.sentence_emb[table.seg_sentence[table.frame_seg[t[idx_p]]]]
        a, lg, w, ps = predict(params, jax.tree.map(jnp.asarray, batch))
        pred_a[idx] = np.asarray(a)[:len(idx)]
        pred_l[idx] = np.asarray(lg)[:len(idx)]
        for j, wj in enumerate(w):
            pred_w[j, idx] = np.asarray(wj)[:len(idx)]
        for j, pj in enumerate(ps):
            pred_pose[j, idx] = np.asarray(pj)[:len(idx)]
        if empty_probe:
            batch["gripper_open_cur"] = np.full(len(idx_p), EMPTY_GRASP_PROBE_OPENING, np.float32)
            pred_l_empty[idx] = np.asarray(predict(params, jax.tree.map(jnp.asarray, batch))[1])[:len(idx)]
    if not (np.all(np.isfinite(pred_a)) and np.all(np.isfinite(pred_l))):
        raise FloatingPointError(f"{d}: the policy produced non-finite outputs on {split} pairs")

    target = table.action[t]
    err2 = (pred_a - target[:, :6]) ** 2
    open_t = target[:, 6] > 0
    acc = (pred_l > 0) == open_t
    p_close = close_probability(pred_l)
    pred_open = ~gripper_closes(p_close, threshold)
    acc_thr = pred_open == open_t
    k = g - t
    st = meta.get("dataset_stats") or {}
    mean_a = np.asarray(st.get("action_mean") or np.zeros(7), np.float32)[:6]
    report = {
        "checkpoint": os.path.abspath(d), "step": meta.get("step"), "kind": policy.kind, "use_ema": use_ema,
        "data": os.path.abspath(data), "split": split, "scene": scene, "num_pairs": int(n),
        "num_segments": int(len(np.unique(table.frame_seg[t]))),
        "action_mse": float(err2.mean()),
        "action_mse_per_dim": {nm: float(v) for nm, v in zip(DIM_NAMES, err2.mean(0))},
        "gripper_acc": float(acc.mean()),
        "gripper_acc_goal_label": float(((pred_l > 0) == (goal_gripper_label(table, t, g) > 0)).mean()),
        "gripper_acc_at_threshold": float(acc_thr.mean()), "gripper_close_threshold": threshold,
        "gripper_by_context": gripper_breakdown(table, t, g, pred_open),
        "gripper_hysteresis": gripper_hysteresis(table, t, p_close),
        "action_magnitude": action_magnitude(pred_a, target[:, :6]),
        "per_k": {str(int(kk)): {"n": int(np.sum(k == kk)), "action_mse": float(err2[k == kk].mean()),
                                 "gripper_acc": float(acc[k == kk].mean())} for kk in np.unique(k)},
        **({"gripper_probe": probe_report(table, t, g, pred_w)} if probe else {}),
        **({"pose_probe": pose_probe_report(table, t, g, pred_pose)} if pose_probe else {}),
        **({"empty_grasp": empty_grasp_report(table, g, pred_l_empty, threshold)} if empty_probe else {}),
        "baselines": {
            "zero_action_mse": float((target[:, :6] ** 2).mean()),
            "train_mean_action_mse": float(((target[:, :6] - mean_a) ** 2).mean()),
            "gripper_majority_acc": float(max(open_t.mean(), 1 - open_t.mean())),
        },
        "wall_s": round(time.time() - t0, 2),
    }
    return report


def close_probability(logits: np.ndarray) -> np.ndarray:
    """P(close) = 1 - sigmoid(gripper logit) [P], float64 (what the controller's rule thresholds)."""
    return 1.0 - 1.0 / (1.0 + np.exp(-np.asarray(logits, np.float64)))


EMPTY_GRASP_PROBE_OPENING = 0.05  # opening (width / max width) of fingers closed on nothing


def empty_grasp_report(table, g, logit_empty, threshold) -> dict:
    """How often the controller's rule opens the gripper when the current opening says "closed on
    nothing" (logit_empty [P], the gripper logits of the pairs with goal frames g [P] so probed)."""
    from clover_jax.models.policy import gripper_closes

    opens = ~gripper_closes(close_probability(logit_empty), threshold)
    goal_holds = holding_target(table.robot_obs[g]) > 0
    return {"opening": EMPTY_GRASP_PROBE_OPENING, "open_rate": float(opens.mean()),
            "open_rate_goal_holding": float(opens[goal_holds].mean()) if goal_holds.any() else None,
            "num_goal_holding": int(goal_holds.sum())}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="runs/policy", help="training workdir or its checkpoints/ folder")
    p.add_argument("--data", default="", help="RLDS dataset directory (default: the one the checkpoint trained on)")
    p.add_argument("--split", default="validation")
    p.add_argument("--scene", default="D", help="only episodes on this scene ('' for all)")
    p.add_argument("--batch_size", type=int, default=256)
    p.add_argument("--max_pairs", type=int, default=0, help="evaluate a random subset of this many pairs (0: all)")
    p.add_argument("--raw_params", action="store_true", help="evaluate the raw instead of the EMA parameters")
    p.add_argument("--out", default="", help="also write the JSON report here")
    p.add_argument("--no_progress", action="store_true")
    return p.parse_args(argv)


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    rep = evaluate(a.ckpt, a.data, split=a.split, scene=a.scene or None, batch_size=a.batch_size,
                   use_ema=not a.raw_params, progress=not a.no_progress, max_pairs=a.max_pairs)
    emit_report(rep, a.out)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
