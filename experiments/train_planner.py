"""Train the visual planner (text-conditioned RGB-D video diffusion) on the demonstration data.

  python -m experiments.train_planner --preset cpu --workdir runs/planner --data_path data/clover_rlds/1.0.0 \
      [--stop_at_step N] [--config.flow.weight=0 --config.train.num_steps=2000 ...]

Re-running with the same --workdir resumes from its latest checkpoint (same state, same data).
Writes <workdir>/config.json, metrics.jsonl, tb/ (TensorBoard), checkpoints/ (self-describing:
config, params, EMA, dataset statistics incl. the planner's depth range) and, every
train.sample_every steps and at the end, samples/step_<n>.png (conditioning frame, generated
RGB and depth beside the ground truth, validation clips with held-out sentences) and
samples/step_<n>.gif (one plan, animated).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.configs.overrides import apply_overrides
from clover_jax.configs.planner import PRESETS, get_config
from clover_jax.models.planner import build_planner, goal_embedder_from_checkpoint, make_planner_loss
from clover_jax.training.checkpoint import Checkpointer, config_to_dict, warm_start_from_config
from clover_jax.training.loop import MetricLogger, fit
from clover_jax.training.step import make_eval_fn, make_mesh, make_train_fn, replicate, shard_batch
from clover_jax.training.train_state import create_train_state, make_optimizer

BUILDER = "clover_jax.models.planner:build_planner"
EVAL_SEED_OFFSET = 1_000_003


def load_clip_table(config, split: str):
    """The FrameTable of split `split` of config.data.path at the planner's image size."""
    from clover_jax.data.loaders import FrameTable

    if not config.data.path:
        raise ValueError("config.data.path is empty: pass --data_path (the RLDS demonstration dataset)")
    size = int(config.model.image_size)
    return FrameTable.load(config.data.path, split, height=size, width=size)


def make_retrieval_hints(config, train_table):
    """The RetrievalPlanner over the train split that gives a model.hint planner its hints."""
    from clover_jax.control.retrieval_planner import RetrievalPlanner

    return RetrievalPlanner(train_table, num_frames=int(config.model.num_frames), stride=int(config.data.stride),
                            require_all_tasks=False, tail_clips=bool(config.data.get("tail_clips", False)))


def make_clip_loader(config, split: str, encoder=None, table=None, retrieval=None):
    """PlannerClipLoader over split "train" or "validation" of config.data.path (train-split
    statistics); with `retrieval` (make_retrieval_hints) its batches carry the retrieval hint,
    the clip's own segment excluded on the train split."""
    from clover_jax.data.loaders import PlannerClipLoader

    if table is None:
        table = load_clip_table(config, split)
    if bool(config.model.get("hint", False)) and retrieval is None:
        raise ValueError("model.hint needs the retrieval hints (make_retrieval_hints over the train split)")
    hints = retrieval.hint_fn(exclude_own_segment=split == "train") if retrieval is not None else None
    seed = int(config.train.seed) + (EVAL_SEED_OFFSET if split != "train" else 0)
    return PlannerClipLoader(table, int(config.train.batch_size), seed=seed, num_frames=int(config.model.num_frames),
                             stride=int(config.data.stride), encoder=encoder, hints=hints,
                             tail_clips=bool(config.data.get("tail_clips", False)))


def write_samples(planner, params, batch: dict, norm: dict, config, path_stem: str, rng) -> None:
    """Sample plans for the clips in `batch` and save <stem>.png (grid) and <stem>.gif (first clip)."""
    from clover_jax.data.loaders import denormalize_planner_frames
    from clover_jax import visualize

    hint = jnp.asarray(batch["hint_rgbd"]) if "hint_rgbd" in batch else None
    gen = planner.sample(params, rng, jnp.asarray(batch["cond_rgbd"]), jnp.asarray(batch["lang_tokens"]),
                         jnp.asarray(batch["lang_mask"]), num_steps=int(config.sample.num_steps),
                         guidance=float(config.sample.guidance), loop="python", hint=hint)
    g_rgb, g_d = denormalize_planner_frames(np.asarray(gen), norm)
    t_rgb, t_d = denormalize_planner_frames(batch["frames_rgbd"], norm)
    c_rgb, c_d = denormalize_planner_frames(batch["cond_rgbd"], norm)
    rng_d = (norm["depth_lo"], norm["depth_hi"])
    visualize.save_png(path_stem + ".png", visualize.plan_grid(c_rgb, c_d, g_rgb, g_d, t_rgb, t_d, depth_range=rng_d))
    visualize.save_gif(path_stem + ".gif", visualize.plan_animation(c_rgb[0], c_d[0], g_rgb[0], g_d[0], t_rgb[0],
                                                                    t_d[0], depth_range=rng_d))


def run(config, workdir: str, *, stop_at_step: int | None = None, progress: bool = True, tensorboard: bool = True,
        encoder=None):
    """Train (or resume) a planner run in `workdir`; returns (final TrainState, last eval metrics)."""
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "config.json"), "w") as f:
        json.dump(config_to_dict(config), f, indent=1)
    planner = build_planner(config)
    mesh = make_mesh()
    tx, schedule = make_optimizer(config.optim, config.train.num_steps)
    init_rng, state_rng = jax.random.split(jax.random.PRNGKey(config.train.seed))
    params = planner.init(init_rng)
    train_table = load_clip_table(config, "train")
    retrieval = make_retrieval_hints(config, train_table) if bool(config.model.get("hint", False)) else None
    train_data = make_clip_loader(config, "train", encoder, table=train_table, retrieval=retrieval)
    eval_data = make_clip_loader(config, "validation", encoder, retrieval=retrieval)
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), config, builder=BUILDER,
                        dataset_stats=train_data.statistics(), max_to_keep=config.train.max_to_keep)
    resuming = ckpt.latest_step() is not None
    if not resuming:
        params = warm_start_from_config(config, BUILDER, params)
    state = replicate(create_train_state(params, tx, state_rng), mesh)
    if resuming:
        state = ckpt.restore(state)
        print(f"resumed from step {int(state.step)} in {ckpt.directory}", file=sys.stderr)

    embedder = None
    if float(config.embed_loss.weight) > 0:
        if not config.embed_loss.policy_ckpt:
            raise ValueError("embed_loss.weight > 0 needs embed_loss.policy_ckpt (an IDM checkpoint folder)")
        embedder = goal_embedder_from_checkpoint(config.embed_loss.policy_ckpt, train_data.norm,
                                                 int(config.model.image_size))
    loss_fn = make_planner_loss(planner, config, config.get("augment"), goal_embedder=embedder)
    train_fn = make_train_fn(loss_fn, tx, ema_decay=config.ema.decay, ema_every=config.ema.every,
                             ema_warmup=config.ema.warmup, schedule=schedule, mesh=mesh)
    eval_fn = make_eval_fn(make_planner_loss(planner, config, goal_embedder=embedder), mesh)  # no augmentation
    eval_batches = [eval_data.batch_at(i) for i in range(config.train.eval_batches)]
    sample_batch = {k: v[:4] for k, v in eval_batches[0].items()}
    sample_dir = os.path.join(workdir, "samples")
    last_eval: dict = {}
    end = config.train.num_steps if stop_at_step is None else min(stop_at_step, config.train.num_steps)

    def eval_hook(st):
        out = {}
        for prefix, params in (("", st.params), ("ema_", st.ema_params)):
            ms = [jax.device_get(eval_fn(params, shard_batch(b, mesh, stacked=False), jax.random.PRNGKey(i)))
                  for i, b in enumerate(eval_batches)]
            out.update({prefix + k: float(np.mean([m[k] for m in ms])) for k in ms[0]})
        step = int(jax.device_get(st.step))
        every = int(config.train.sample_every)
        if (every and step % every == 0) or step == end:
            write_samples(planner, st.ema_params, sample_batch, train_data.norm, config,
                          os.path.join(sample_dir, f"step_{step:06d}"), jax.random.PRNGKey(step))
        last_eval.clear()
        last_eval.update(out)
        return out

    logger = MetricLogger(workdir, tensorboard=tensorboard)
    eval_every = int(np.gcd(int(config.train.eval_every), int(config.train.sample_every or config.train.eval_every)))
    try:
        state = fit(state, train_fn, train_data.batches_from, num_steps=end,
                    steps_per_call=config.train.steps_per_call, mesh=mesh, logger=logger,
                    log_every=config.train.log_every, checkpointer=ckpt, ckpt_every=config.train.ckpt_every,
                    eval_hook=eval_hook, eval_every=eval_every, progress=progress)
    finally:
        logger.close()
        ckpt.close()
    return state, last_eval


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu", choices=PRESETS)
    p.add_argument("--workdir", default="runs/planner")
    p.add_argument("--data_path", default=None, help="demonstration dataset (RLDS, data_pipelines.generate)")
    p.add_argument("--stop_at_step", type=int, default=None)
    p.add_argument("--no_progress", action="store_true")
    args, rest = p.parse_known_args(argv)
    bad = [r for r in rest if not r.startswith("--config.")]
    if bad:
        p.error(f"unrecognised arguments: {' '.join(bad)} (config overrides look like --config.key=value)")
    config = get_config(args.preset)
    if args.data_path:
        config.data.path = args.data_path
    apply_overrides(config, rest)
    return args, config


def main(argv=None):
    args, config = parse_args(sys.argv[1:] if argv is None else argv)
    state, ev = run(config, args.workdir, stop_at_step=args.stop_at_step, progress=not args.no_progress)
    print(json.dumps({"step": int(state.step), **{k: round(v, 6) for k, v in ev.items()}}))


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
