"""Train the feedback-driven policy (IDM) or its behaviour-cloning baseline.

  python -m experiments.train_policy --preset cpu --workdir runs/policy [--model bc] \
      [--data_path DIR] [--stop_at_step N] [--config.train.num_steps=2000 --config.optim.lr=1e-3 ...]

With --data_path DIR it reads the RLDS demonstration dataset there (clover_jax.data.loaders);
without, the synthetic moving-squares source (clover_jax.data.synthetic) is used.
Re-running with the same --workdir resumes from its latest checkpoint (same state, same data).
--config.train.init_from=DIR starts a new run from the EMA parameters of another run of the same
architecture (fresh optimizer and schedule), e.g. to fine-tune on added data; with
--config.train.init_partial=True the architectures may differ in a few parameters (those are
initialised fresh; a dense kernel with inputs appended keeps its rows, zeros for the new ones), and --config.train.trainable=PREFIX[,PREFIX] trains only the parameters under
those paths (e.g. params/heads/gripper: a new gripper head on a frozen IDM).
--stop_at_step N ends this process after step N without changing the schedule (as if killed
right after a checkpoint); it is how the resume tests interrupt a run.
Writes <workdir>/config.json, metrics.jsonl, tb/ (TensorBoard) and checkpoints/.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import numpy as np

from clover_jax.configs.overrides import apply_overrides
from clover_jax.configs.policy import PRESETS, get_config
from clover_jax.data.synthetic import SyntheticMovingSquares
from clover_jax.models.policy import BUILDER, build_policy, make_policy_loss
from clover_jax.training.checkpoint import Checkpointer, config_to_dict, warm_start_from_config
from clover_jax.training.loop import MetricLogger, fit
from clover_jax.training.step import make_eval_fn, make_mesh, make_train_fn, replicate, shard_batch, trainable_mask
from clover_jax.training.train_state import create_train_state, make_optimizer

EVAL_SEED_OFFSET = 1_000_003


def make_data_source(config, split: str):
    """A policy data source (interface in clover_jax.data.synthetic) for split "train" or "eval".

    data.path set: the RLDS demonstration dataset there (clover_jax.data.loaders.policy_data_source,
    splits "train" / "validation"); empty: synthetic moving squares.
    """
    if config.data.path:
        from clover_jax.data.loaders import policy_data_source  # TFDS readers only when needed
        return policy_data_source(config, split, seed_offset=EVAL_SEED_OFFSET)
    seed = config.train.seed + (EVAL_SEED_OFFSET if split == "eval" else 0)
    return SyntheticMovingSquares(config.model.image_size, config.train.batch_size, seed=seed,
                                  num_distractors=config.data.num_distractors, lang_dim=config.model.lang_dim)


def run(config, workdir: str, *, stop_at_step: int | None = None, progress: bool = True, tensorboard: bool = True):
    """Train (or resume) a run in `workdir`; returns (final TrainState, last eval metrics dict)."""
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "config.json"), "w") as f:
        json.dump(config_to_dict(config), f, indent=1)
    policy = build_policy(config)
    mesh = make_mesh()
    tx, schedule = make_optimizer(config.optim, config.train.num_steps)
    init_rng, state_rng = jax.random.split(jax.random.PRNGKey(config.train.seed))
    params = policy.init(init_rng)
    train_data, eval_data = make_data_source(config, "train"), make_data_source(config, "eval")
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), config, builder=BUILDER,
                        dataset_stats=train_data.statistics(), max_to_keep=config.train.max_to_keep)
    resuming = ckpt.latest_step() is not None
    if not resuming:
        params = warm_start_from_config(config, BUILDER, params)
    prefixes = [p.strip() for p in str(config.train.get("trainable", "")).split(",") if p.strip()]
    trainable = trainable_mask(params, prefixes) if prefixes else None
    state = replicate(create_train_state(params, tx, state_rng), mesh)
    if resuming:
        state = ckpt.restore(state)
        print(f"resumed from step {int(state.step)} in {ckpt.directory}", file=sys.stderr)

    loss_fn = make_policy_loss(policy, config.loss, config.get("augment"))
    train_fn = make_train_fn(loss_fn, tx, ema_decay=config.ema.decay, ema_every=config.ema.every,
                             ema_warmup=config.ema.warmup, schedule=schedule, mesh=mesh, trainable=trainable)
    eval_fn = make_eval_fn(make_policy_loss(policy, config.loss), mesh)  # no augmentation
    eval_batches = [eval_data.batch_at(i) for i in range(config.train.eval_batches)]
    last_eval: dict = {}

    def eval_hook(st):
        out = {}
        for prefix, params in (("", st.params), ("ema_", st.ema_params)):
            ms = [jax.device_get(eval_fn(params, shard_batch(b, mesh, stacked=False), jax.random.PRNGKey(0)))
                  for b in eval_batches]
            out.update({prefix + k: float(np.mean([m[k] for m in ms])) for k in ms[0]})
        last_eval.clear()
        last_eval.update(out)
        return out

    logger = MetricLogger(workdir, tensorboard=tensorboard)
    end = config.train.num_steps if stop_at_step is None else min(stop_at_step, config.train.num_steps)
    try:
        state = fit(state, train_fn, train_data.batches_from, num_steps=end,
                    steps_per_call=config.train.steps_per_call, mesh=mesh, logger=logger,
                    log_every=config.train.log_every, checkpointer=ckpt, ckpt_every=config.train.ckpt_every,
                    eval_hook=eval_hook, eval_every=config.train.eval_every, progress=progress)
    finally:
        logger.close()
        ckpt.close()
    return state, last_eval


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu", choices=PRESETS)
    p.add_argument("--workdir", default="runs/policy")
    p.add_argument("--model", default=None, choices=("idm", "bc"), help="policy kind (default: the preset's, idm)")
    p.add_argument("--data_path", default=None, help="demonstration dataset (default: synthetic data)")
    p.add_argument("--stop_at_step", type=int, default=None)
    p.add_argument("--no_progress", action="store_true")
    args, rest = p.parse_known_args(argv)
    bad = [r for r in rest if not r.startswith("--config.")]
    if bad:
        p.error(f"unrecognised arguments: {' '.join(bad)} (config overrides look like --config.key=value)")
    config = get_config(args.preset)
    if args.model:
        config.model.kind = args.model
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
