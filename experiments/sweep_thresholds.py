"""Sweep Algorithm 1's thresholds (paper Fig. 5c): D_S x D_R as ONE batched rollout.

    python -m experiments.sweep_thresholds                                  # cpu preset
    python -m experiments.sweep_thresholds --config.sweep.d_s="(0.01, 0.02, 0.04)" \
        --config.sweep.d_r="(1.0, inf)" --config.chains=100 --out outputs/sweep

Every (chain, D_S, D_R) triple is one episode of a single batch through one compiled closed loop
(D_S and D_R are per-episode arrays of the controller's loop state), so a sweep costs one compile
and the grid's episodes share their chains and reset states. `sweep.method` names the planner:
clover_oracle (oracle sub-goals, the default) or clover (the diffusion planner); D_R = inf is
"no replanning". The reach test (control.reach_query, control.d_s_relative, control.advance_on_pass,
control.min_dwell, control.gripper_settle) is the same for the whole grid. Writes
`<out>/sweep.json` (every grid point's report: SR_i, average length with 95% bootstrap interval,
per-task success, failure modes, controller figures), `<out>/sweep.md` and `<out>/sweep.png` (average length against D_S, one line per D_R, 95% intervals).

    python -m experiments.sweep_thresholds --merge A/sweep.json B/evaluation.json --out outputs/sweep

combines grid points measured in separate runs into one report, table and plot: sweep reports, and
evaluation reports' rows of the sweep's method (their D_S / D_R). Each episode's result does not
depend on its batch-mates (tests/test_evaluation.py), so points of separate runs are comparable
when they share the chains, scene, budget, IDM checkpoint and every other control setting; the
merge checks that and refuses otherwise.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np

from clover_jax.control.methods import MethodRow, check_threshold, describe_reach, reach_settings
from experiments.reporting import with_config_defaults


def sweep_rows(cfg) -> list[MethodRow]:
    """The grid as MethodRows; bad values are a ValueError before anything compiles."""
    method = str(cfg.sweep.method)
    planner = {"clover_oracle": "oracle", "clover": "diffusion"}.get(method)
    if planner is None:
        raise ValueError(f"sweep.method must be 'clover_oracle' or 'clover', got {method!r}")
    d_s = [float(x) for x in np.atleast_1d(cfg.sweep.d_s)]
    d_r = [float(x) for x in np.atleast_1d(cfg.sweep.d_r)]
    if not d_s or not d_r:
        raise ValueError("sweep.d_s and sweep.d_r need at least one value each")
    for name, vals in (("sweep.d_s", d_s), ("sweep.d_r", d_r)):
        for v in vals:
            check_threshold(f"{name} values", v)
    reach = reach_settings(cfg.control)
    return [MethodRow(f"d_s={s:g},d_r={r:g}", method, planner, s, r, 0, **reach) for r in d_r for s in d_s]


def run_sweep(cfg, progress: bool = True) -> dict:
    from clover_jax.envs.env import action_space
    from experiments.evaluate import (_finite_json, build_controller, check_run_settings, checkpoint_identity,
                                      evaluation_chains, evaluation_env, evaluate_rows, row_report)

    import json

    rows = sweep_rows(cfg)
    check_run_settings(cfg)
    chains, set_seed = evaluation_chains(cfg)
    env, data_cfg = evaluation_env(cfg, "idm_ckpt")
    size = env.config.image_size
    t0 = time.time()
    ctrl = build_controller(rows[0].planner, cfg, env, size=size)
    res = evaluate_rows(env, ctrl, rows, chains, seed=int(cfg.chain_seed), budget=int(cfg.budget),
                        batch=int(cfg.batch), track=bool(cfg.failures), progress=progress)
    ckpt = checkpoint_identity(cfg.idm_ckpt)
    points = {r.label: row_report(r, res[r.label], chains, chain_seed=set_seed, checkpoint=ckpt["path"])
              for r in rows}
    idents = {"idm_ckpt": ckpt}
    if rows[0].planner == "diffusion":
        idents["planner_ckpt"] = checkpoint_identity(cfg.planner_ckpt)
    return {"config": _finite_json(json.loads(cfg.to_json_best_effort())), "checkpoints": idents,
            "num_chains": len(chains), "grid": [{"label": r.label, "d_s": r.d_s,
                                                 "d_r": r.d_r if math.isfinite(r.d_r) else "off"} for r in rows],
            "points": points, "action_space": action_space(env.config),
            "data_action_space": action_space(data_cfg), "wall_s": round(time.time() - t0, 1)}


def markdown(report: dict) -> str:
    from clover_jax.evaluation import stats

    reach = describe_reach(report["config"]["control"])
    from experiments.evaluate import chain_set_title

    return (f"# Threshold sweep on scene {report['config']['scene']}: {report['num_chains']} chains, "
            f"{chain_set_title(report)}, {report['config']['sweep']['method']}\n\n"
            + (reach + "\n\n" if reach else "")
            + stats.format_metrics_table(report["points"]))


def plot(report: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    by_dr = {}
    for g in report["grid"]:
        by_dr.setdefault(str(g["d_r"]), []).append(g)
    for dr, gs in by_dr.items():
        xs = [g["d_s"] for g in gs]
        pts = [report["points"][g["label"]] for g in gs]
        ys = np.array([p["avg_len"] for p in pts])
        ci = np.array([p["avg_len_ci"] for p in pts])
        ax.errorbar(xs, ys, yerr=[ys - ci[:, 0], ci[:, 1] - ys], marker="o", capsize=3, label=f"D_R = {dr}")
    ax.set_xlabel("D_S (sub-goal reached below this cosine distance)")
    ax.set_ylabel("average length (95% CI)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


_RUN_KEYS = ("scene", "chain_seed", "chain_file", "budget")
_FREE_CONTROL = ("d_s", "d_r")  # what may differ between merged points


def merge_reports(reports: list[dict], paths: list[str], method: str = "clover_oracle") -> dict:
    """One sweep report from sweep reports and evaluation reports (their rows of `method`); see the
    module docstring. ValueError when the runs are not comparable or a grid point repeats with
    different results."""
    if not reports:
        raise ValueError("merge needs at least one report")
    reports = [with_config_defaults(r) for r in reports]
    base = reports[0]
    ckpt = base["checkpoints"]["idm_ckpt"]["meta_sha256"]
    points, grid = {}, {}
    for rep, path in zip(reports, paths):
        for k in _RUN_KEYS:
            if rep["config"].get(k) != base["config"].get(k):
                raise ValueError(f"{path}: {k} = {rep['config'].get(k)!r}, but {paths[0]} has {base['config'].get(k)!r}")
        if rep["checkpoints"]["idm_ckpt"]["meta_sha256"] != ckpt:
            raise ValueError(f"{path}: another IDM checkpoint ({rep['checkpoints']['idm_ckpt']['path']})")
        a, b = rep["config"]["control"], base["config"]["control"]
        diff = sorted(k for k in set(a) | set(b) if k not in _FREE_CONTROL and a.get(k) != b.get(k))
        if diff:
            raise ValueError(f"{path}: control settings differ from {paths[0]}'s: {diff}")
        if "points" in rep:
            if rep["config"]["sweep"]["method"] != method:
                raise ValueError(f"{path}: a sweep of {rep['config']['sweep']['method']!r}, not {method!r}")
            rows = rep["points"]
        else:
            rows = {f"d_s={m['d_s']:g},d_r={'inf' if m['d_r'] == 'off' else format(m['d_r'], 'g')}": m
                    for m in rep["methods"].values() if m.get("method") == method}
        for label, pt in rows.items():
            if label in points and points[label]["chain_successes"] != pt["chain_successes"]:
                raise ValueError(f"{path}: grid point {label} was measured before with other results")
            if points and pt["chain_set_sha256"] != next(iter(points.values()))["chain_set_sha256"]:
                raise ValueError(f"{path}: point {label} ran on other chains")
            points[label] = dict(pt, merged_from=path)
            grid[label] = {"label": label, "d_s": float(pt["d_s"]), "d_r": pt["d_r"]}
    if not points:
        raise ValueError(f"no grid point of method {method!r} in {paths}")
    order = sorted(grid.values(), key=lambda g: (str(g["d_r"]), g["d_s"]))
    cfg = dict(base["config"], sweep=dict(base["config"].get("sweep", {}), method=method))
    return {"config": cfg, "checkpoints": base["checkpoints"], "num_chains": base["num_chains"], "grid": order,
            "points": {g["label"]: points[g["label"]] for g in order}, "merged_from": list(paths)}


def main(argv=None):
    import argparse
    import json

    from experiments.evaluate import parse_cli
    from experiments.reporting import emit_report

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--merge", nargs="+", default=None)
    pre.add_argument("--method", default="clover_oracle")
    m, rest = pre.parse_known_args(sys.argv[1:] if argv is None else argv)
    if m.merge:
        a, _ = parse_cli(__doc__.split("\n")[0], "outputs/sweep", rest)
        reports = []
        for path in m.merge:
            try:
                with open(path) as f:
                    reports.append(json.load(f))
            except (OSError, json.JSONDecodeError) as e:
                raise SystemExit(f"--merge: cannot read report {path!r}: {e}") from None
            keys = set(reports[-1]) if isinstance(reports[-1], dict) else set()
            if not ({"config", "checkpoints"} <= keys and {"points", "methods"} & keys):
                raise SystemExit(f"--merge: {path!r} is not a sweep or evaluation report")
        report = merge_reports(reports, m.merge, m.method)
    else:
        a, cfg = parse_cli(__doc__.split("\n")[0], "outputs/sweep", rest)
        report = run_sweep(cfg, progress=not a.no_progress)

    os.makedirs(a.out, exist_ok=True)
    emit_report(report, os.path.join(a.out, "sweep.json"))
    with open(os.path.join(a.out, "sweep.md"), "w") as f:
        f.write(markdown(report))
    plot(report, os.path.join(a.out, "sweep.png"))
    print(markdown(report), file=sys.stderr)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
