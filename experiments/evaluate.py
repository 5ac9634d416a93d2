"""CALVIN-style evaluation of CLOVER, its ablations, open loop and BC on the same chains.

    python -m experiments.evaluate                                   # cpu preset, scene D, 32 chains
    python -m experiments.evaluate --config.methods=clover,clover_oracle,open_loop,bc \
        --config.chains=100 --config.control.open_loop_dt="(3, 5, 10)" --out outputs/eval
    python -m experiments.evaluate --preset paper                    # 1000 chains, on an accelerator

Protocol: chains of 5 subtasks from `generate_chains(N, chain_seed)` (the first N of the seed's
fixed 1000), 360 steps per subtask, nothing reset between subtasks, a chain stops at its first
failure. Methods (clover_jax.control.methods): every method that shares a planner runs as ONE
batch of (chain, method) pairs through one compiled rollout, with the method's D_S / D_R /
timeout as per-episode arrays; `bc` runs on its own. Writes `<out>/evaluation.json` (resolved
config, checkpoint identities, per method: SR_1..SR_5 and average length with 95% bootstrap
intervals, per-task success, env failure counters, plans / transitions / D_R rejections per
subtask, the steps-per-sub-goal histogram, failure modes of failed subtasks; paired differences
against the reference method), `<out>/evaluation.md` (the tables) and
`<out>/steps_per_subgoal.png` (paper Fig. 5b), and GIFs of the first `videos` chains per method
(observation beside the current sub-goal) in `<out>/videos/`.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time

import jax
import numpy as np

from clover_jax.configs import evaluation as eval_configs
from clover_jax.configs.overrides import apply_overrides
from clover_jax.control import methods as methods_lib
from clover_jax.control.expert_assist import EXPERT_CHANNELS, check_source, loop_state
from clover_jax.host import host_description
from experiments.reporting import ENV_FAILURE_COUNTERS, closed_loop_summary, emit_report


def _finite_json(x):
    """inf / nan floats -> strings, so the report is strict JSON."""
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return x


def checkpoint_identity(path: str) -> dict:
    """{path, step, meta_sha256} of a checkpoint folder (what a report needs to name a model)."""
    from clover_jax.training.checkpoint import read_meta, resolve_checkpoint_dir

    d = resolve_checkpoint_dir(path, "checkpoint")
    meta = read_meta(d)
    blob = json.dumps(meta, sort_keys=True, default=str).encode()
    return {"path": os.path.abspath(d), "step": meta.get("step"), "meta_sha256": hashlib.sha256(blob).hexdigest()}


def evaluate_rows(env, controller, rows: list, chains: list, *, seed: int, budget: int, batch: int,
                  track: bool = True, progress: bool = True) -> dict:
    """Run `rows` (MethodRows sharing `controller`) on `chains` as one batch of (chain, row)
    episodes. Returns {label: {num_successes [N], steps [N, L], failures [...], env_failures {...},
    env_failure_chains {chain: {counter: count}} (the chains with a non-zero counter), plans, unreachable, transitions, stalled (totals over attempted subtasks), subtasks, subgoal_steps
    [bins] (histogram)}}."""
    from clover_jax.envs.rollout import evaluate_chains

    n, r = len(chains), len(rows)
    feedback = rows[0].planner is not None
    if any((row.planner is not None) != feedback for row in rows):
        raise ValueError("evaluate_rows: rows must all be feedback methods or all bc")
    total = n * r
    per_ep = {k: np.zeros(total, np.int64) for k in ("plans", "unreachable", "transitions", "stalled", "subtasks")}
    env_fail = {k: np.zeros(total, np.int64) for k in ENV_FAILURE_COUNTERS}
    hist = None

    def on_subtask(res, alive, idx):
        nonlocal hist
        first = np.r_[True, idx[1:] != idx[:-1]]  # padding repeats the last real episode
        ep, live = idx[first], alive[first]
        metrics = jax.device_get(res.final.metrics)
        for k in ENV_FAILURE_COUNTERS:  # cumulative over the chain, so the latest value is the total
            env_fail[k][ep] = np.asarray(metrics[k])[first]
        per_ep["subtasks"][ep[live]] += 1
        if feedback:
            cs = loop_state(jax.device_get(res.controller))
            for key, field in (("plans", "num_plans"), ("unreachable", "num_unreachable"),
                               ("transitions", "num_transitions"), ("stalled", "num_stalled")):
                per_ep[key][ep[live]] += np.asarray(getattr(cs, field))[first][live]
            h = np.asarray(cs.subgoal_steps)[first][live]
            hist = np.zeros((total, h.shape[-1]), np.int64) if hist is None else hist
            np.add.at(hist, ep[live], h)

    res = evaluate_chains(env, controller, list(chains) * r, jax.random.PRNGKey(seed), budget=budget,
                          batch_size=batch, progress=progress, on_subtask=on_subtask, track=track,
                          row_params=methods_lib.row_settings(rows, n) if feedback else None,
                          chain_ids=np.tile(np.arange(n), r))
    out = {}
    for i, row in enumerate(rows):
        sl = slice(i * n, (i + 1) * n)
        fails = [dict(f, chain=f["chain"] - i * n) for f in res.get("failures", []) if sl.start <= f["chain"] < sl.stop]
        out[row.label] = {
            "num_successes": res["num_successes"][sl], "steps": res["steps"][sl], "failures": fails,
            "env_failures": {k: int(v[sl].sum()) for k, v in env_fail.items()},
            # which chains the counts come from, to replay them ({chain: {counter: count}}, nonzero only)
            "env_failure_chains": {int(c): {k: int(v[sl][c]) for k, v in env_fail.items() if v[sl][c]}
                                   for c in range(n) if any(v[sl][c] for v in env_fail.values())},
            **{k: int(v[sl].sum()) for k, v in per_ep.items()},
            "subgoal_steps": None if hist is None else hist[sl].sum(axis=0),
        }
    return out


def row_report(row, result: dict, chains: list, *, chain_seed: int | None, checkpoint: str) -> dict:
    """closed_loop_summary of one method row plus its controller figures and failure modes;
    chain_seed: the seed `chains` were generated with, None for a chain file's."""
    from clover_jax.evaluation.failures import failure_table

    sub = max(result["subtasks"], 1)
    extra = {"method": row.method, "d_s": row.d_s, "d_r": row.d_r if np.isfinite(row.d_r) else "off",
             "subgoal_timeout": row.timeout, "reach_query": row.reach_query, "d_s_relative": row.d_s_relative,
             "advance_on_pass": row.advance_on_pass, "min_dwell": row.min_dwell,
             "gripper_settle": row.gripper_settle, "timeout_replans": row.timeout_replans,
             "stall_window": row.stall_window, "stall_eps": row.stall_eps,
             "subtasks_run": result["subtasks"],
             "chain_successes": [int(x) for x in result["num_successes"]]}
    if row.planner is not None:
        hist = result["subgoal_steps"]
        extra.update(plans_per_subtask=result["plans"] / sub, transitions_per_subtask=result["transitions"] / sub,
                     stalls_per_subtask=result["stalled"] / sub,
                     unreachable_plan_share=result["unreachable"] / max(result["plans"], 1),
                     steps_per_subgoal_hist=[int(x) for x in hist])
    extra["failure_analysis"] = failure_table([(f["task"], f["mode"], f["wrong_object"]) for f in result["failures"]])
    extra["failure_records"] = result["failures"]
    extra["env_failure_chains"] = {str(c): v for c, v in result.get("env_failure_chains", {}).items()}
    return closed_loop_summary(result["num_successes"], chains, seed=chain_seed, planner=row.planner or "none",
                               checkpoint=checkpoint, failure_counters=result["env_failures"],
                               steps=result["steps"], extra=extra)


def lookup_options(cfg) -> dict:
    """The retrieval lookup's options (RetrievalPlanner keyword arguments) from an evaluation
    config or a report's config: its `retrieval_<option>` fields, defaults where absent."""
    from clover_jax.control.retrieval_planner import LOOKUP_DEFAULTS

    return {k: cfg.get(f"retrieval_{k}", v) for k, v in LOOKUP_DEFAULTS.items()}


def markdown(report: dict) -> str:
    from clover_jax.evaluation import stats

    rows = report["methods"]
    lines = [f"# Evaluation on scene {report['config']['scene']}: {report['num_chains']} chains, "
             f"{chain_set_title(report)}\n", stats.format_metrics_table(rows), ""]
    reach = methods_lib.describe_reach(report["config"]["control"])
    if reach:
        lines += [reach + "\n"]
    cfg = report["config"]
    # reports before "uses_lookup" was recorded: a hinted planner's lookup is not seen from the config
    uses_lookup = report.get("uses_lookup", cfg["control"].get("ablation_planner") == "retrieval" or (
        cfg["control"].get("ablation_planner") == "diffusion" and float(cfg.get("planner", {}).get("init_strength", 1)) < 1))
    if uses_lookup:
        from clover_jax.control.retrieval_planner import describe_lookup

        extras = describe_lookup(lookup_options(cfg))
        if extras:
            lines += ["Retrieval table (beyond the paper): " + "; ".join(extras) + ".\n"]
    space, data_space = report.get("action_space"), report.get("data_action_space")
    if space and space != data_space:
        lines += [f"Diagnostic: the env's action space is **{space}**, the policy's demonstrations (and the oracle "
                  f"planner's expert) used {data_space}.\n"]
    elif space:
        lines += [f"Actions in the demonstrations' action space: {space}.\n"]
    assist = report["config"]["control"].get("expert_assist")
    if assist:
        lines += [f"Diagnostic (`control.expert_assist={assist}`): every row's "
                  f"{EXPERT_CHANNELS[assist][1] if assist in EXPERT_CHANNELS else assist} comes from the scripted expert.\n"]
    gain = report["config"]["control"].get("arm_gain")
    if gain:
        lines += [f"Diagnostic (`control.arm_gain={tuple(gain)}`): every row's arm action (x, y, z, roll, pitch, "
                  f"yaw) is scaled per channel by these gains, clipped to [-1, 1].\n"]
    ref = report.get("reference")
    if ref and len(rows) > 1:
        lines += [f"Paired difference in average length against `{ref}` (same chains, 95% paired bootstrap):\n",
                  "| method | diff | 95% CI | chains longer / shorter / tied |", "|---|---:|---|---|"]
        for name, d in report["paired_vs_reference"].items():
            ci = d["avg_len_diff_ci"]
            lines.append(f"| {name} | {d['avg_len_diff']:+.2f} | [{ci[0]:+.2f}, {ci[1]:+.2f}] | "
                         f"{d['chains_a_longer']} / {d['chains_b_longer']} / {d['chains_tied']} |")
        lines.append("")
    lines += ["| method | plans / subtask | transitions / subtask | D_R rejections | failed subtasks: top modes |",
              "|---|---:|---:|---:|---|"]
    for name, r in rows.items():
        fa = r["failure_analysis"]
        top = ", ".join(f"{m} {c}" for m, c in sorted(fa["by_mode"].items(), key=lambda kv: -kv[1]) if c)[:120]
        if "plans_per_subtask" in r:
            lines.append(f"| {name} | {r['plans_per_subtask']:.1f} | {r['transitions_per_subtask']:.1f} | "
                         f"{100 * r['unreachable_plan_share']:.0f}% | {top or '-'} |")
        else:
            lines.append(f"| {name} | - | - | - | {top or '-'} |")
    return "\n".join(lines) + "\n"


def plot_subgoal_steps(report: dict, path: str) -> None:
    """Paper Fig. 5b: how many steps each sub-goal took before the controller moved on."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, r in report["methods"].items():
        h = np.asarray(r.get("steps_per_subgoal_hist") or [], float)
        if h.sum() > 0:
            ax.plot(np.arange(1, len(h)), h[1:] / h.sum(), marker=".", label=name)
    ax.set_xlabel(f"steps on a sub-goal (last bin: >= {len(h) - 1 if h.size else '?'})")
    ax.set_ylabel("share of sub-goals")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def record_videos(env, controller, rows: list, chains: list, *, seed: int, budget: int, out_dir: str) -> list[str]:
    """GIFs of `chains` (a few) under each feedback row: the observation beside the current
    sub-goal, every subtask of the chain until its first failure. Runs the chain protocol once
    more with recording on (same per-chain keys and settings as evaluate_rows). Returns paths."""
    import jax.numpy as jnp

    from clover_jax.envs.rollout import evaluate_chains
    from clover_jax.visualize import save_gif

    n, r = len(chains), len(rows)

    def frames(before, action, after, run, cs):
        cs = loop_state(cs)
        b = cs.index.shape[0]
        goal = cs.plan_rgb[jnp.arange(b), jnp.minimum(cs.index, cs.plan_rgb.shape[1] - 1)]
        return after.obs["rgb"], goal, run

    res = evaluate_chains(env, controller, list(chains) * r, jax.random.PRNGKey(seed), budget=budget,
                          batch_size=n * r, progress=False, row_params=methods_lib.row_settings(rows, n),
                          chain_ids=np.tile(np.arange(n), r), record=frames)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for e, subtasks in enumerate(res["recordings"]):
        clip = [np.concatenate([obs[t], np.full((obs.shape[1], 2, 3), 255, np.uint8), goal[t]], 1)
                for obs, goal, run in subtasks for t in np.nonzero(run)[0][::2]]  # every second step
        if clip:
            row, c = rows[e // n], e % n
            path = os.path.join(out_dir, f"{row.label}_chain{c}.gif")
            save_gif(path, [np.repeat(np.repeat(f, 2, 0), 2, 1) for f in clip], fps=15)
            paths.append(path)
    return paths


def lookup_data_identity(planner, path: str) -> dict | None:
    """{"path", "fingerprint", "num_steps", "num_segments"} of the clip table that `planner` looks
    plans up in (a RetrievalPlanner, or a DiffusionPlanner refining or hinted by one); None when it
    uses none. The lookup's frames are this machine's regeneration of the data, which differs
    between hosts of another vector extension (`clover_jax.host`), so the report names it."""
    from clover_jax.control.retrieval_planner import RetrievalPlanner

    table = planner if isinstance(planner, RetrievalPlanner) else getattr(planner, "retrieval", None)
    if table is None:
        return None
    return {"path": path, **table.table_identity}


def build_controller(planner_kind: str, cfg, env, *, size: int):
    """The FeedbackController of `planner_kind` ("oracle" | "diffusion" | "retrieval"), or the BCController (None),
    wrapped in `ExpertAssist` when control.expert_assist names a source and in `ArmGain` when
    control.arm_gain is set (diagnostics, off by default)."""
    ctrl = _build_controller(planner_kind, cfg, env, size=size)
    if cfg.control.expert_assist:
        from clover_jax.control.expert_assist import ExpertAssist
        from clover_jax.envs.experts import ScriptedExpert

        ctrl = ExpertAssist(ctrl, ScriptedExpert(env), str(cfg.control.expert_assist))
    if tuple(cfg.control.arm_gain):
        from clover_jax.control.arm_gain import ArmGain

        ctrl = ArmGain(ctrl, tuple(cfg.control.arm_gain))
    return ctrl


def _build_controller(planner_kind: str, cfg, env, *, size: int):
    c = cfg.control
    grip = {} if c.gripper_close_threshold < 0 else {"gripper_close_threshold": float(c.gripper_close_threshold)}
    if planner_kind is not None and c.gripper_open_threshold >= 0:
        grip["gripper_open_threshold"] = float(c.gripper_open_threshold)
    if planner_kind is not None and c.gripper_hold_width > 0:
        grip["gripper_hold_width"] = float(c.gripper_hold_width)
    if planner_kind is None:
        from clover_jax.control.bc_controller import bc_controller_from_checkpoint

        return bc_controller_from_checkpoint(cfg.bc_ckpt, env.config.appearance(), **grip)
    from clover_jax.control.closed_loop import controller_from_checkpoint

    if planner_kind == "oracle":
        from clover_jax.control.closed_loop import env_config_from_checkpoint
        from clover_jax.control.oracle_planner import OraclePlanner
        from clover_jax.envs.env import PlayTableEnv

        # the expert's future as the demonstrations recorded it: in their action space
        data_cfg = env_config_from_checkpoint(cfg.idm_ckpt, "idm_ckpt")
        expert_env = env if env.config == data_cfg else PlayTableEnv(cfg.scene, data_cfg)
        from clover_jax.envs.experts import ScriptedExpert

        planner = OraclePlanner(expert_env, num_frames=c.num_subgoals, stride=c.stride, memory=bool(c.oracle_memory),
                                expert=ScriptedExpert(expert_env, regrasp_on_miss=bool(c.oracle_regrasp)),
                                replan_on_retry=bool(c.oracle_replan_on_retry))
    elif planner_kind == "retrieval":
        from clover_jax.control.retrieval_planner import retrieval_planner_from_dataset
        from clover_jax.envs import scene

        planner = retrieval_planner_from_dataset(str(cfg.retrieval_data), size, num_frames=c.num_subgoals,
                                                 stride=c.stride, lookup=lookup_options(cfg))
        scene.check_appearance(planner.dataset_stats, f"the retrieval planner's data {cfg.retrieval_data!r}",
                               env.config.appearance())
    else:
        from clover_jax.control.diffusion_planner import (check_planner_matches_policy, planner_from_checkpoint,
                                                          task_sentences)

        planner = planner_from_checkpoint(cfg.planner_ckpt, loop="scan", num_steps=int(cfg.planner.ddim_steps),
                                          guidance=float(cfg.planner.guidance), chunk=int(cfg.planner.chunk),
                                          init_strength=float(cfg.planner.init_strength),
                                          change_threshold=float(cfg.planner.change_threshold),
                                          sentences=task_sentences(str(cfg.planner.sentences)),
                                          retrieval_data=str(cfg.retrieval_data), lookup=lookup_options(cfg))
        check_planner_matches_policy(planner, size, env.config.appearance())
        if planner.num_frames < c.num_subgoals:
            raise ValueError(f"control.num_subgoals = {c.num_subgoals} but the planner generates "
                             f"{planner.num_frames} frames")
        if planner.num_frames != c.num_subgoals:
            raise ValueError(f"control.num_subgoals must equal the planner's K = {planner.num_frames}")
    return controller_from_checkpoint(cfg.idm_ckpt, planner, c.num_subgoals, env.config.appearance(),
                                      release_ckpt=str(c.get("gripper_release_ckpt", "")), d_s=float(c.d_s),
                                      d_r=float(c.d_r), max_plans_per_step=int(c.max_plans_per_step),
                                      plan_horizon=int(c.get("plan_horizon", 0)), **grip)


def check_run_settings(cfg) -> None:
    """chains / batch / budget >= 1 (shared by the evaluation and the sweep)."""
    for name in ("chains", "batch", "budget"):
        if int(cfg[name]) < 1:
            raise ValueError(f"{name} must be >= 1, got {cfg[name]}")


def parse_cli(description: str, default_out: str, argv=None):
    """(args, config) of an evaluation script: --preset, --out, --no_progress and --config.x=y
    overrides of clover_jax.configs.evaluation (shared by evaluate and sweep_thresholds)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--preset", default="cpu", choices=eval_configs.PRESETS)
    p.add_argument("--out", default=default_out, help="output folder")
    p.add_argument("--no_progress", action="store_true")
    a, rest = p.parse_known_args(sys.argv[1:] if argv is None else argv)
    bad = [x for x in rest if not x.startswith("--config.")]
    if bad:
        p.error(f"unrecognised arguments: {' '.join(bad)} (config overrides look like --config.key=value)")
    return a, apply_overrides(eval_configs.get_config(a.preset), rest)


def check_config(cfg) -> list:
    """Everything that can be refused before a compile: methods, thresholds, chains, checkpoints."""
    from clover_jax.training.checkpoint import read_meta, resolve_checkpoint_dir

    rows = methods_lib.expand_methods(methods_lib.parse_methods(cfg.methods), cfg.control)
    check_run_settings(cfg)
    if cfg.control.num_subgoals < 1 or cfg.control.stride < 1:
        raise ValueError("control.num_subgoals and control.stride must be >= 1")
    if cfg.control.max_plans_per_step < 0:
        raise ValueError("control.max_plans_per_step must be >= 0")
    from clover_jax.control.closed_loop import check_plan_horizon

    try:
        check_plan_horizon(cfg.control.plan_horizon, int(cfg.control.num_subgoals))
    except ValueError as e:
        raise ValueError(f"control.{e}") from None
    from clover_jax.control.retrieval_planner import check_lookup_options

    try:
        check_lookup_options(lookup_options(cfg))
    except ValueError as e:
        raise ValueError(f"retrieval_{e}") from None
    if str(cfg.planner.sentences) not in ("validation", "train"):
        raise ValueError(f"planner.sentences must be 'validation' or 'train', got {cfg.planner.sentences!r}")
    if not 0.0 < float(cfg.planner.init_strength) <= 1.0:
        raise ValueError(f"planner.init_strength must be in (0, 1], got {cfg.planner.init_strength}")
    from clover_jax.models.planner import check_change_threshold

    try:
        check_change_threshold(cfg.planner.change_threshold)
    except ValueError as e:
        raise ValueError(f"planner.change_threshold: {e}") from None
    refines_lookup = any(r.planner == "diffusion" for r in rows) and float(cfg.planner.init_strength) < 1.0
    if any(r.planner == "retrieval" for r in rows) or refines_lookup:
        from clover_jax.control.retrieval_planner import dataset_paths
        from clover_jax.data.rlds_format import open_split

        if not cfg.retrieval_data:
            user = "retrieval" if not refines_lookup else "diffusion with planner.init_strength < 1"
            raise ValueError(f"control.ablation_planner = {user!r} needs retrieval_data (a dataset path)")
        for path in dataset_paths(str(cfg.retrieval_data)):
            open_split(path, "train")  # a missing or incomplete dataset is refused here
    if cfg.control.expert_assist:
        check_source(str(cfg.control.expert_assist))
    if tuple(cfg.control.arm_gain):
        from clover_jax.control.arm_gain import check_gains

        check_gains(tuple(cfg.control.arm_gain))
    from clover_jax.envs.env import check_action_frame, recorded_action_space

    if cfg.action_frame:
        check_action_frame(str(cfg.action_frame))
    evaluation_chains(cfg)  # bad N / seed / chain file raise here
    sizes, spaces = {}, {}
    needs = {"idm_ckpt": any(r.planner for r in rows), "bc_ckpt": any(r.planner is None for r in rows),
             "planner_ckpt": any(r.planner == "diffusion" for r in rows)}
    for key, needed in needs.items():
        if needed:
            meta = read_meta(resolve_checkpoint_dir(cfg[key], key))
            model = meta["config"]["model"]
            sizes[key] = int(model.get("image_size", 0))
            kind = model.get("kind")
            want = {"idm_ckpt": "idm", "bc_ckpt": "bc"}.get(key)
            if want and kind != want:
                raise ValueError(f"{key} {cfg[key]!r} holds a {kind!r} policy, expected {want!r}")
            if want:
                spaces[key] = recorded_action_space(meta.get("dataset_stats"))
    if len(set(sizes.values())) > 1:
        raise ValueError(f"checkpoints disagree on the image size: {sizes}")
    if len(spaces) > 1 and spaces["idm_ckpt"] != spaces["bc_ckpt"]:
        raise ValueError(f"the IDM and BC checkpoints learned different action spaces ({spaces}): the rows would run "
                         "in different envs; train both on the same demonstrations")
    return rows


def main(argv=None):
    a, cfg = parse_cli(__doc__.split("\n")[0], "outputs/eval", argv)
    report = run_evaluation(cfg, progress=not a.no_progress, video_dir=os.path.join(a.out, "videos"))
    os.makedirs(a.out, exist_ok=True)
    emit_report(report, os.path.join(a.out, "evaluation.json"))
    with open(os.path.join(a.out, "evaluation.md"), "w") as f:
        f.write(markdown(report))
    if any(r.get("steps_per_subgoal_hist") for r in report["methods"].values()):
        plot_subgoal_steps(report, os.path.join(a.out, "steps_per_subgoal.png"))
    print(markdown(report), file=sys.stderr)


def evaluation_chains(cfg) -> tuple[list, int | None]:
    """(chains, chain_seed of the set or None): generate_chains(cfg.chains, cfg.chain_seed), or the
    first cfg.chains chains of cfg.chain_file (checked: every start buildable, every task executable
    in turn; ValueError naming the chain otherwise). cfg.chain_seed still seeds the rollouts."""
    from clover_jax.envs import chains as chains_lib

    if not cfg.get("chain_file"):
        return list(chains_lib.generate_chains(int(cfg.chains), seed=int(cfg.chain_seed))), int(cfg.chain_seed)
    if int(cfg.chains) < 1:
        raise ValueError(f"chains must be >= 1, got {cfg.chains}")
    chains = chains_lib.load_chains(str(cfg.chain_file))
    if int(cfg.chains) > len(chains):
        raise ValueError(f"chains = {cfg.chains} but chain file {cfg.chain_file!r} holds {len(chains)}")
    return list(chains[: int(cfg.chains)]), None


def chain_set_title(report: dict) -> str:
    """'chain seed S' or 'chains of FILE' for a report's heading."""
    c = report["config"]
    return f"chains of {c['chain_file']}" if c.get("chain_file") else f"chain seed {c['chain_seed']}"


def evaluation_env(cfg, ckpt_key: str):
    """The scene-`cfg.scene` env a policy checkpoint is rolled out in: the demonstrations' camera
    and action space, the frame overridden by `cfg.action_frame` when that is set."""
    from clover_jax.control.closed_loop import env_config_from_checkpoint
    from clover_jax.envs.env import PlayTableEnv

    data_cfg = env_config_from_checkpoint(cfg[ckpt_key], ckpt_key)
    env_cfg = dataclasses.replace(data_cfg, action_frame=str(cfg.action_frame)) if cfg.action_frame else data_cfg
    return PlayTableEnv(cfg.scene, env_cfg), data_cfg


def run_evaluation(cfg, progress: bool = True, video_dir: str = "") -> dict:
    """The whole evaluation of `cfg` (clover_jax.configs.evaluation) -> the report dict."""
    from clover_jax.envs.env import action_space
    from clover_jax.evaluation import stats

    rows = check_config(cfg)
    chains, set_seed = evaluation_chains(cfg)
    ckpt_key = "idm_ckpt" if any(r.planner for r in rows) else "bc_ckpt"
    env, data_cfg = evaluation_env(cfg, ckpt_key)
    size = env.config.image_size
    t0 = time.time()
    reports, walls, videos, lookup_data = {}, {}, [], None
    groups = {}
    for row in rows:
        groups.setdefault(row.planner, []).append(row)
    for planner_kind, group in groups.items():
        t = time.time()
        ctrl = build_controller(planner_kind, cfg, env, size=size)
        # the retrieval planner, or a diffusion planner with its table (wrappers pass the planner on)
        lookup_data = lookup_data or lookup_data_identity(getattr(ctrl, "planner", None), str(cfg.retrieval_data))
        res = evaluate_rows(env, ctrl, group, chains, seed=int(cfg.chain_seed), budget=int(cfg.budget),
                            batch=int(cfg.batch), track=bool(cfg.failures), progress=progress)
        if planner_kind is not None and int(cfg.videos) > 0 and video_dir:
            videos += record_videos(env, ctrl, group, chains[: int(cfg.videos)], seed=int(cfg.chain_seed),
                                    budget=int(cfg.budget), out_dir=video_dir)
        ckpt = checkpoint_identity(cfg.bc_ckpt if planner_kind is None else cfg.idm_ckpt)["path"]
        for row in group:
            reports[row.label] = row_report(row, res[row.label], chains, chain_seed=set_seed, checkpoint=ckpt)
        walls[str(planner_kind or "bc")] = round(time.time() - t, 1)
    order = [r.label for r in rows]
    reports = {k: reports[k] for k in order}
    ref = "clover" if "clover" in reports else order[0]
    paired = {k: stats.paired_difference(reports[k]["chain_successes"], reports[ref]["chain_successes"])
              for k in order if k != ref}
    idents = {k: checkpoint_identity(cfg[k]) for k, used in (
        ("idm_ckpt", any(r.planner for r in rows)), ("bc_ckpt", any(r.planner is None for r in rows)),
        ("planner_ckpt", any(r.planner == "diffusion" for r in rows))) if used}
    return {"config": _finite_json(json.loads(cfg.to_json_best_effort())), "checkpoints": idents, "num_chains": len(chains),
            "methods": reports, "reference": ref, "paired_vs_reference": paired, "uses_lookup": lookup_data is not None,
            "lookup_data": lookup_data,
            "action_space": action_space(env.config), "data_action_space": action_space(data_cfg),
            "wall_s": round(time.time() - t0, 1), "wall_s_by_planner": walls, "videos": videos,
            "device": str(jax.devices()[0].platform), "host": host_description()}


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
