"""Score visual planners on held-out clips: SSIM / PSNR (RGB), depth RMSE (metres) and the policy's
goal-embedding distance, per sub-goal k, against the "repeat the conditioning frame" baseline.

  python -m experiments.eval_planner --ckpt runs/planner [--ckpt_noflow runs/planner_noflow] \
      --policy checkpoints/policy_idm_cpu --data data/clover_rlds/1.0.0 --clips 64 --out outputs/eval_planner.json

Clips come from the validation split (scene D, held-out sentences), drawn with a fixed seed,
normalised with each planner checkpoint's own depth range. Methods: every planner given
(`flow` = --ckpt, `no_flow` = --ckpt_noflow: the paper's Table 4 ablation) and `copy_frame`
(every sub-goal = the conditioning frame; most of the scene is static, so it scores high) and
`true_one_ahead` (sub-goal k = the true frame k + 1: a plan that runs one stride ahead; its action
agreement says how much of the IDM's steering survives a goal that is right but too far; there is
no frame K + 1, so its sub-goal K is the truth itself and scores perfectly: read it for k < K).
With --retrieval (a diagnostic beyond the paper, no generative model): `retrieval` is the plan of
`clover_jax.control.retrieval_planner.RetrievalPlanner` over the train split: the change of the
training clip of the same task whose conditioning frame is nearest, added to this clip's
conditioning frame. It says how predictable the future is from one frame and the task at this
data size, without learning. With --init_strength s < 1 (beyond the paper) every planner's sampler
starts at time s * T from that same retrieved change, noised (SDEdit): the lookup refined by the
model. With --tail_clips that retrieval table also holds the clips that start in a demonstration's last
K * stride frames (`clover_jax.data.loaders.planner_clip_anchors`, beyond the paper); --object_weight W,
--block_shift MODE and --match_holding are the closed loop's other lookup options (its
`retrieval_object_weight`, `retrieval_block_shift`, `retrieval_match_holding`; see
`RetrievalPlanner`), so the lookup scored or refined here is the one an evaluation runs. The table is
built as the closed loop builds it (`retrieval_planner_from_dataset`, normalised in each planner's
own units). With --change_threshold tau > 0 (beyond the paper) every planner's pixels whose change
against the conditioning frame is at most tau in every channel are reset to it (the low-amplitude
haze over the static scene; `clover_jax.models.planner.keep_large_changes`).
Goal-embedding distance: 1 - cos between the IDM's goal-query embeddings of the generated and the
true frame k: whether a plan carries the motion the policy needs. Change metrics: the mean RGB change
against the conditioning frame of the generated and of the true frame k (motion_pred, motion_true)
and the IoU of their changed-pixel masks (change_iou; copy-frame scores 0 wherever the truth moves).
Action agreement: the IDM's action from the conditioning frame towards sub-goal 1 of the plan
against its action towards the true frame 1 (mean cosine of the 6-D actions, gripper agreement);
action_cosine_by_goal[k-1] is the same cosine with the plan's frame k as the goal instead (a
goal further ahead whose motion stands out of the planner's noise may steer the IDM better).
With --reconstruction (a diagnostic beyond the paper) every planner is also started from the *true*
change of each clip, noised to a low time (s = 0.01 with one DDIM step, and s = 0.1 with five), and
its frames are compared with the truth: the mean over pixels of the largest channel error
(normalised [-1, 1] units), apart for pixels the truth moves (largest channel change > 0.2) and
static ones. A denoiser that keeps a nearly clean input should score near 0; a large error on
moving pixels says the network cannot rebuild what it is given (the output layer's resolution).
LPIPS / FID / FVD need pretrained networks that cannot be had offline and are left out.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.configs import defaults
from clover_jax.envs import scene as scene_lib
from experiments.reporting import emit_report


def goal_distance(policy, params, norm, pred_rgb, pred_depth, true_rgb, true_depth, batch: int = 256) -> np.ndarray:
    """Mean distance (the policy's: cosine, or an ensemble's mean cosine) per sub-goal [K] between
    goal-query embeddings of predicted and true frames."""
    from clover_jax.data.loaders import normalize_policy_frames

    n, k = pred_rgb.shape[:2]
    flat = lambda x: x.reshape((n * k,) + x.shape[2:])
    embed = jax.jit(lambda r, d: policy.embed(params, *normalize_policy_frames(r, d, norm), "goal"))
    pr, pd, tr, td = flat(pred_rgb), flat(pred_depth), flat(true_rgb), flat(true_depth)
    out = []
    for lo in range(0, n * k, batch):
        sl = slice(lo, lo + batch)
        out.append(np.asarray(policy.distance(embed(jnp.asarray(pr[sl]), jnp.asarray(pd[sl])),
                                              embed(jnp.asarray(tr[sl]), jnp.asarray(td[sl])))))
    return np.concatenate(out).reshape(n, k).mean(axis=0)


def action_agreement(policy, params, norm, cond_rgb, cond_depth, goal_rgb, goal_depth, true_rgb, true_depth,
                     batch: int = 256) -> dict:
    """Does a sub-goal steer the IDM as the true first one does? goal_rgb [N, K, H, W, 3] /
    goal_depth [N, K, H, W]: a plan; true_rgb / true_depth [N, H, W, ...]: the true frame 1. For
    each clip and plan frame k, the IDM's action from (conditioning frame, goal_k) against its
    action from (conditioning frame, true frame 1): mean cosine of the 6-D relative actions
    (action_cosine_by_goal [K]; its first entry is action_cosine_k1) and, for k = 1, the fraction
    of equal gripper commands."""
    from clover_jax.models.policy import cosine_distance

    n, k = goal_rgb.shape[:2]
    act = jax.jit(lambda cr, cd, gr, gd: _idm_action(policy, params, norm, cr, cd, gr, gd))
    cos, grip = [[] for _ in range(k)], []
    for lo in range(0, n, batch):
        sl = slice(lo, lo + batch)
        b = np.asarray(act(cond_rgb[sl], cond_depth[sl], true_rgb[sl], true_depth[sl]))
        for j in range(k):
            a = np.asarray(act(cond_rgb[sl], cond_depth[sl], goal_rgb[sl, j], goal_depth[sl, j]))
            cos[j].append(1.0 - np.asarray(cosine_distance(a[:, :6], b[:, :6])))
            if j == 0:
                grip.append(a[:, 6] == b[:, 6])
    by_goal = [float(np.concatenate(c).mean()) for c in cos]
    return {"action_cosine_k1": by_goal[0], "gripper_agree_k1": float(np.concatenate(grip).mean()),
            "action_cosine_by_goal": by_goal}


def _idm_action(policy, params, norm, cur_rgb, cur_depth, goal_rgb, goal_depth):
    from clover_jax.data.loaders import normalize_policy_frames

    rc, dc = normalize_policy_frames(cur_rgb, cur_depth, norm)
    rg, dg = normalize_policy_frames(goal_rgb, goal_depth, norm)
    return policy.predict_action(params, {"rgb_cur": rc, "depth_cur": dc, "rgb_goal": rg, "depth_goal": dg})


def score(pred_rgb, pred_depth, true_rgb, true_depth, policy=None, cond_rgb=None, cond_depth=None) -> dict:
    """All metrics per sub-goal for one method (lists of K floats); with the conditioning frame
    cond_rgb [N, H, W, 3] also the change metrics (motion_pred, motion_true, change_iou)."""
    from clover_jax.evaluation.video_metrics import change_metrics, depth_rmse, rgb_metrics

    m = rgb_metrics(pred_rgb, true_rgb)
    out = {"ssim": m["ssim"], "psnr": m["psnr"], "depth_rmse_m": depth_rmse(pred_depth, true_depth)}
    if cond_rgb is not None:
        out.update(change_metrics(pred_rgb, true_rgb, cond_rgb))
    if policy is not None:
        out["goal_embedding_distance"] = goal_distance(*policy, pred_rgb, pred_depth, true_rgb, true_depth)
    res = {k: [round(float(x), 5) for x in v] for k, v in out.items()}
    if policy is not None and cond_rgb is not None and cond_depth is not None:
        agree = action_agreement(*policy, cond_rgb, cond_depth, pred_rgb, pred_depth, true_rgb[:, 0], true_depth[:, 0])
        res.update({k: [round(x, 5) for x in v] if isinstance(v, list) else round(v, 5) for k, v in agree.items()})
    return res


RECONSTRUCTION_SETTINGS = ((0.01, 1), (0.1, 5))  # (start strength s, DDIM steps) of --reconstruction
MOVING_THRESHOLD = 0.2  # largest channel change (normalised units) above which a true pixel "moves"


def reconstruction_errors(sample, cond: np.ndarray, truth: np.ndarray) -> dict:
    """--reconstruction: `sample(init_change, strength, steps) -> frames [N,K,H,W,C]` started from
    the true change (truth - cond); cond [N,H,W,C], truth [N,K,H,W,C] in normalised units. Returns
    {"s<s>_steps<n>": {"moving": e, "static": e}} with e the mean largest channel |frames - truth|."""
    change = truth - cond[:, None]
    moving = np.abs(change).max(-1) > MOVING_THRESHOLD
    out = {}
    for strength, steps in RECONSTRUCTION_SETTINGS:
        err = np.abs(np.asarray(sample(change, strength, steps)) - truth).max(-1)
        out[f"s{strength}_steps{steps}"] = {"moving": round(float(err[moving].mean()), 5) if moving.any() else None,
                                            "static": round(float(err[~moving].mean()), 5)}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="runs/planner", help="planner checkpoint (flow regulariser on)")
    p.add_argument("--ckpt_noflow", default="", help="the same planner trained without the flow regulariser")
    p.add_argument("--policy", default=defaults.IDM_CHECKPOINT, help="IDM for the goal-embedding distance ('' skips)")
    p.add_argument("--data", default="data/clover_rlds/1.0.0")
    p.add_argument("--split", default="validation")
    p.add_argument("--clips", type=int, default=64)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default: the checkpoint's)")
    p.add_argument("--ckpt_step", type=int, default=None,
                   help="training step of the checkpoints to score, the same for every planner (default: latest)")
    p.add_argument("--guidance", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/eval_planner.json")
    p.add_argument("--samples", default="", help="folder for a PNG grid / GIF per planner ('' skips)")
    p.add_argument("--init_strength", type=float, default=1.0,
                   help="< 1: start each planner's sampler at this fraction of the schedule from the retrieved "
                        "change (beyond the paper; loads the train split); 1: from pure noise")
    p.add_argument("--change_threshold", type=float, default=0.0,
                   help="> 0: reset plan pixels whose change is at most this (normalised units) to the conditioning "
                        "frame (beyond the paper); 0: off")
    p.add_argument("--retrieval", action="store_true",
                   help="also score the nearest training clip's motion (a diagnostic baseline; loads the train split)")
    p.add_argument("--tail_clips", action="store_true",
                   help="the retrieval table (--retrieval, --init_strength < 1, hinted planners) also holds the clips "
                        "that start in a demonstration's last K * stride frames (beyond the paper)")
    p.add_argument("--object_weight", type=float, default=0.0,
                   help="> 0: the lookup also weighs the task's block position (beyond the paper; as the closed "
                        "loop's retrieval_object_weight)")
    p.add_argument("--block_shift", default="off",
                   help="off | full | ramp | hand: move the looked-up change by the block's (or hand's) offset "
                        "(beyond the paper; needs --object_weight; as retrieval_block_shift)")
    p.add_argument("--match_holding", action="store_true",
                   help="the lookup takes a clip whose hand holds an object exactly when the clip's does (beyond "
                        "the paper; as retrieval_match_holding)")
    p.add_argument("--reconstruction", action="store_true",
                   help="also sample every planner from the true change noised to a low time (a diagnostic)")
    a = p.parse_args(argv)
    if a.clips < 1 or a.batch < 1:
        p.error("--clips and --batch must be >= 1")
    from clover_jax.models.planner import check_change_threshold

    from clover_jax.control.retrieval_planner import Observed, check_lookup_options

    try:
        check_change_threshold(a.change_threshold)
    except ValueError as e:
        p.error(f"--change_threshold: {e}")
    try:
        lookup = check_lookup_options({"tail_clips": a.tail_clips, "object_weight": a.object_weight,
                                       "block_shift": a.block_shift, "match_holding": a.match_holding})
    except ValueError as e:
        p.error(f"the lookup's options: {e}")
    if not (a.retrieval or a.init_strength < 1) and lookup != check_lookup_options({}):
        p.error("--tail_clips / --object_weight / --block_shift / --match_holding shape the lookup, which only "
                "--retrieval, --init_strength < 1 or a hinted planner uses")

    from clover_jax.data.loaders import FrameTable, PlannerClipLoader, denormalize_planner_frames
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir

    planners = {"flow": a.ckpt}
    if a.ckpt_noflow:
        planners["no_flow"] = a.ckpt_noflow
    loaded = {}
    for name, path in planners.items():
        d = resolve_checkpoint_dir(path, f"--ckpt ({name})")
        loaded[name] = (d,) + load_model_from_checkpoint(d, a.ckpt_step)
    sizes = {n: v[1].image_size for n, v in loaded.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"planners have different image sizes {sizes}")
    size = next(iter(sizes.values()))
    policy = None
    if a.policy:
        pol, pol_params, pol_meta = load_model_from_checkpoint(resolve_checkpoint_dir(a.policy, "--policy"))
        if pol.image_size != size:
            raise ValueError(f"the policy takes {pol.image_size} px frames, the planners generate {size} px")
        policy = (pol, pol_params, pol_meta["dataset_stats"])

    table = FrameTable.load(a.data, a.split, height=size, width=size)
    for d, _, _, meta in loaded.values():
        scene_lib.check_frames_match(table.scene_signature, meta.get("dataset_stats"), f"planner {d!r}", a.data)
    if policy:
        scene_lib.check_frames_match(table.scene_signature, policy[2], f"--policy {a.policy!r}", a.data)
    report = {"data": os.path.abspath(a.data), "split": a.split, "num_clips": a.clips, "seed": a.seed,
              "policy": os.path.abspath(a.policy) if a.policy else None, "methods": {}, "planners": {}}
    truth = None
    retrievals: dict = {}  # (stride, K) -> RetrievalPlanner over the train split (--retrieval, hinted planners)

    def retrieval_for(stride: int, stats: dict, k: int):
        """The closed loop's lookup (evaluate's retrieval planner, a refining planner's table) over the
        train split, normalised with `stats` (a planner checkpoint's dataset_stats)."""
        from clover_jax.control.retrieval_planner import retrieval_planner_from_dataset

        if (stride, k) not in retrievals:
            retrievals[stride, k] = retrieval_planner_from_dataset(a.data, size, num_frames=k, stride=stride,
                                                                   for_model=stats, lookup=lookup)
        return retrievals[stride, k]

    def clip_task_ids(loader):
        from clover_jax.envs import tasks as tasks_lib

        rows, _ = loader.sample_ids(0)
        return jnp.asarray([tasks_lib.task_index(table.seg_task[s]) for s in table.frame_seg[loader.anchors[rows]]],
                           jnp.int32)

    def clip_robot_obs(loader):
        """robot_obs [B, 15] of each clip's conditioning frame (the lookup's match_holding reads it)."""
        rows, _ = loader.sample_ids(0)
        return jnp.asarray(table.robot_obs[loader.anchors[rows]], jnp.float32)

    for name, (d, planner, params, meta) in loaded.items():
        stats = meta["dataset_stats"]
        loader = PlannerClipLoader(table, a.clips, seed=a.seed, num_frames=planner.num_frames,
                                   stride=int(meta["config"]["data"]["stride"]), stats=stats["dataset"])
        clips = loader.batch_at(0)
        norm = loader.norm
        t_rgb, t_d = denormalize_planner_frames(clips["frames_rgbd"], norm)
        c_rgb, c_d = denormalize_planner_frames(clips["cond_rgbd"], norm)
        if truth is None:
            truth = (t_rgb, t_d)
            k = planner.num_frames
            report["methods"]["copy_frame"] = score(np.repeat(c_rgb[:, None], k, 1), np.repeat(c_d[:, None], k, 1),
                                                    t_rgb, t_d, policy, cond_rgb=c_rgb, cond_depth=c_d)
            if k > 1:  # the truth one sub-goal early: how much a plan that runs ahead costs the policy
                ahead = lambda x: np.concatenate([x[:, 1:], x[:, -1:]], axis=1)
                report["methods"]["true_one_ahead"] = score(ahead(t_rgb), ahead(t_d), t_rgb, t_d, policy,
                                                            cond_rgb=c_rgb, cond_depth=c_d)
            if a.retrieval:
                ret = retrieval_for(loader.stride, stats, planner.num_frames)
                now = Observed(obs={"rgb": jnp.asarray(c_rgb), "depth": jnp.asarray(c_d),
                                    "robot_obs": clip_robot_obs(loader)})
                r = jax.jit(ret.plan)(ret.params, clip_task_ids(loader), now)
                report["methods"]["retrieval"] = score(np.asarray(r["rgb"]), np.asarray(r["depth"]), t_rgb, t_d, policy,
                                                       cond_rgb=c_rgb, cond_depth=c_d)
                report["retrieval"] = {"train_clips": ret.num_clips, "feature_pool": ret.pool, "lookup": lookup,
                                       "tail_clips": a.tail_clips, "tasks_without_clips": ret.tasks_without_clips}
        change = None
        if planner.uses_hint or a.init_strength < 1:  # the nearest training clip's change, as in the closed loop
            ret = retrieval_for(loader.stride, stats, planner.num_frames)
            holding = ret.holding_of(Observed(obs={"robot_obs": clip_robot_obs(loader)}))
            change = np.asarray(jax.jit(ret.change)(ret.params, clip_task_ids(loader), jnp.asarray(clips["cond_rgbd"]),
                                                    holding=holding))
        hints = change if planner.uses_hint else None
        inits = change if a.init_strength < 1 else None
        steps = a.steps or int(meta["config"]["sample"]["num_steps"])
        guidance = float(meta["config"]["sample"]["guidance"] if a.guidance is None else a.guidance)

        def sample_clips(init, strength, n, change_threshold=0.0):
            """The planner's frames for every clip, in batches of --batch, from `init` (None: noise)."""
            out = []
            for lo in range(0, a.clips, a.batch):
                sl = slice(lo, lo + a.batch)
                keys = jax.random.split(jax.random.PRNGKey(a.seed + lo), len(clips["cond_rgbd"][sl]))
                out.append(np.asarray(planner.sample(
                    params, keys, jnp.asarray(clips["cond_rgbd"][sl]), jnp.asarray(clips["lang_tokens"][sl]),
                    jnp.asarray(clips["lang_mask"][sl]), num_steps=n, guidance=guidance, loop="python",
                    hint=None if hints is None else jnp.asarray(hints[sl]),
                    init=None if init is None else jnp.asarray(init[sl]), init_strength=strength,
                    change_threshold=change_threshold)))
            return np.concatenate(out)

        t0 = time.time()
        g_rgb, g_d = denormalize_planner_frames(sample_clips(inits, a.init_strength, steps, a.change_threshold), norm)
        sampling_s = round(time.time() - t0, 1)
        if a.reconstruction:
            report.setdefault("reconstruction", {})[name] = reconstruction_errors(
                sample_clips, np.asarray(clips["cond_rgbd"]), np.asarray(clips["frames_rgbd"]))
        report["methods"][name] = score(g_rgb, g_d, t_rgb, t_d, policy, cond_rgb=c_rgb, cond_depth=c_d)
        report["planners"][name] = {"checkpoint": os.path.abspath(d), "step": meta["step"], "ddim_steps": steps,
                                    "guidance": guidance, "init_strength": a.init_strength,
                                    "retrieval_tail_clips": a.tail_clips if (planner.uses_hint or a.init_strength < 1) else None,
                                    "lookup": lookup if (planner.uses_hint or a.init_strength < 1) else None,
                                    "change_threshold": a.change_threshold,
                                    "skip_sigma_data": float(meta["config"]["diffusion"].get("skip_sigma_data", 0.0)),
                                    "flow_weight": meta["config"]["flow"]["weight"],
                                    "sampling_s": sampling_s}
        if a.samples:
            from clover_jax import visualize

            rng_d = (norm["depth_lo"], norm["depth_hi"])
            visualize.save_png(os.path.join(a.samples, f"{name}.png"),
                               visualize.plan_grid(c_rgb[:4], c_d[:4], g_rgb[:4], g_d[:4], t_rgb[:4], t_d[:4],
                                                   depth_range=rng_d))
            visualize.save_gif(os.path.join(a.samples, f"{name}.gif"),
                               visualize.plan_animation(c_rgb[0], c_d[0], g_rgb[0], g_d[0], t_rgb[0], t_d[0],
                                                        depth_range=rng_d))
    # does each planner beat copy-frame at every k >= 2 (higher SSIM/PSNR, lower RMSE/distance)?
    base = report["methods"]["copy_frame"]
    for name in loaded:
        m = report["methods"][name]
        better = {}
        for key, sign in (("ssim", 1), ("psnr", 1), ("depth_rmse_m", -1), ("goal_embedding_distance", -1),
                          ("change_iou", 1)):
            if key in m:
                better[key] = bool(all(sign * (x - y) > 0 for x, y in zip(m[key][1:], base[key][1:])))
        report["planners"][name]["beats_copy_frame_at_k_ge_2"] = better
    emit_report(report, a.out)
    print(f"scored {list(report['methods'])} on {a.clips} clips", file=sys.stderr)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
