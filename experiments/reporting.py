"""Shared output of the experiment scripts.

    emit_report(report, out)                      print the JSON, and write it to `out` if set
    with_config_defaults(report)                  an evaluation / sweep report with the config keys
                                                  it predates filled in, so reports of one setting compare equal
    closed_loop_summary(num_successes, chains, seed=..., planner=..., checkpoint=...,
                        failure_counters=..., extra=...)
                                                  the common JSON of a closed-loop chain run
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence

import numpy as np

# the env's per-episode failure counters (clover_jax.envs.env.PlayTableEnv: State.metrics)
ENV_FAILURE_COUNTERS = ("nonfinite_actions", "clipped_actions", "diverged_steps")


def with_config_defaults(report: dict) -> dict:
    """The report with config keys it predates filled in: from its preset's current defaults (new
    settings are added switched off, i.e. at the behaviour of the runs before them), except the
    control keys whose default changed later, which read as the behaviour before they existed
    (`CONTROL_BEFORE_KEY_EXISTED`)."""
    from clover_jax.configs.evaluation import CONTROL_BEFORE_KEY_EXISTED, get_config

    # through JSON, as a report stores them (tuples become lists), so that filled-in keys compare equal
    defaults = json.loads(json.dumps(get_config(report["config"].get("preset", "cpu")).to_dict()))
    cfg = {**{k: v for k, v in defaults.items() if k != "control"}, **report["config"]}
    for k, v in defaults.items():  # sections (e.g. planner) gain their new keys one by one
        if isinstance(v, dict) and k != "control" and isinstance(cfg.get(k), dict):
            cfg[k] = {**v, **cfg[k]}
    cfg["control"] = {**defaults["control"], **CONTROL_BEFORE_KEY_EXISTED, **report["config"].get("control", {})}
    return dict(report, config=cfg)


def emit_report(report: dict, out: str = "") -> None:
    """Print `report` as indented JSON and, when `out` is set, also write it there (folders made)."""
    text = json.dumps(report, indent=1)
    if out:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            f.write(text + "\n")
    print(text)


def _count(name: str, value) -> int:
    v = np.asarray(value)
    if v.dtype == bool or not (np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)):
        raise ValueError(f"failure counter {name!r} must be a count (int or int array), got {value!r}")
    total = v.sum()
    if not np.isfinite(total) or total != np.round(total) or total < 0:
        raise ValueError(f"failure counter {name!r} must be a non-negative integer count, got {value!r}")
    return int(total)


def closed_loop_summary(
    num_successes,
    chains: Sequence,
    *,
    seed: int | None,
    planner: str,
    checkpoint: str | None,
    failure_counters: Mapping[str, object],
    extra: Mapping[str, object] | None = None,
    steps=None,
    allow_final_lift: bool = True,
    num_resamples: int = 10000,
    confidence: float = 0.95,
    bootstrap_seed: int = 0,
) -> dict:
    """The JSON report of a closed-loop run on CALVIN chains, the same for every script.

    num_successes: int [N] per chain (evaluate_chains' "num_successes"); chains: the N Chains
    evaluated, in the same order; seed: the chain seed: the chains must be exactly
    `generate_chains(N, seed)` (the first N of that seed's 1000; ValueError otherwise), or None
    for a hand-made chain list; planner / checkpoint: what produced the actions (a name; the
    checkpoint path, None if there is none, e.g. the scripted expert); failure_counters: the env's
    failure counters totalled over the run ({"nonfinite_actions", "clipped_actions",
    "diverged_steps"}: ints or per-chain int arrays, summed; more keys are kept; see
    experiments.evaluate.evaluate_rows); steps: optional int [N, L] steps per subtask (evaluate_chains' "steps");
    extra: more top-level entries (scene, budget, controller figures, wall time...; may not
    overwrite the ones below).

    Returns {planner, checkpoint, num_chains, chain_seed, chain_len, chain_set, chain_set_sha256,
    sr, sr_ci, avg_len, avg_len_ci, confidence, num_resamples, bootstrap_seed, success_by_task,
    env_failures, [env_steps, steps_per_attempted_subtask,] **extra}: the intervals are
    percentile-bootstrap intervals over chains (clover_jax.evaluation.stats), success_by_task
    {task: {attempts, successes, rate}} (a subtask is attempted iff every earlier one of its chain
    succeeded), chain_set_sha256 a fingerprint of the chains (equal for runs on the same chains).
    """
    from clover_jax.envs import chains as chains_lib
    from clover_jax.evaluation import stats

    chains = list(chains)
    if not chains:
        raise ValueError("closed_loop_summary needs at least one chain")
    lens = {len(c.tasks) for c in chains}
    if len(lens) != 1:
        raise ValueError(f"chains must share one length, got {sorted(lens)}")
    (chain_len,) = lens
    counts = np.asarray(num_successes)
    if counts.shape != (len(chains),):
        raise ValueError(f"num_successes must have shape ({len(chains)},) (one per chain), got {counts.shape}")
    if seed is not None:
        expect = chains_lib.generate_chains(len(chains), seed, chain_len=chain_len, allow_final_lift=allow_final_lift)
        if tuple(chains) != expect:
            raise ValueError(
                f"chains are not generate_chains({len(chains)}, seed={seed!r}, chain_len={chain_len}, "
                f"allow_final_lift={allow_final_lift}); pass the seed they were generated with, or seed=None"
            )
    missing = [k for k in ENV_FAILURE_COUNTERS if k not in failure_counters]
    if missing:
        raise ValueError(f"failure_counters lacks {missing} (needs {list(ENV_FAILURE_COUNTERS)})")

    m = stats.bootstrap_chain_metrics(counts, chain_len=chain_len, num_resamples=num_resamples,
                                      confidence=confidence, seed=bootstrap_seed)
    report = {
        "planner": planner,
        "checkpoint": checkpoint,
        "num_chains": m["num_chains"],
        "chain_seed": seed,
        "chain_len": chain_len,
        "chain_set": (f"generate_chains({len(chains)}, seed={seed}): the first {len(chains)} of the seed's "
                      f"{chains_lib.DEFAULT_NUM_CHAINS}") if seed is not None else "custom",
        "chain_set_sha256": hashlib.sha256(repr(tuple(chains)).encode()).hexdigest(),
        **{k: m[k] for k in ("sr", "sr_ci", "avg_len", "avg_len_ci", "confidence", "num_resamples", "bootstrap_seed")},
        "success_by_task": stats.per_task_success(chains, counts),
        "env_failures": {k: _count(k, v) for k, v in failure_counters.items()},
    }
    if steps is not None:
        s = np.asarray(steps)
        if s.shape != (len(chains), chain_len):
            raise ValueError(f"steps must have shape ({len(chains)}, {chain_len}), got {s.shape}")
        attempted = int(np.minimum(counts.astype(np.int64) + 1, chain_len).sum())
        report["env_steps"] = int(s.sum())
        report["steps_per_attempted_subtask"] = float(s.sum() / attempted)
    clash = sorted(set(extra or {}) & set(report))
    if clash:
        raise ValueError(f"extra may not overwrite {clash}")
    report.update(extra or {})
    return report
