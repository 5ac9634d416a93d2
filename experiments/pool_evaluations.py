"""Pool evaluation reports of the same settings on different chain sets into one figure.

    python -m experiments.pool_evaluations seed1/evaluation.json seed2/evaluation.json \
        [--pair timeout:open_loop_dt5] [--out pooled.json]

Each report of `experiments.evaluate` holds one chain seed's first N chains. Runs of the same
settings on other chain seeds are further independent samples of the protocol, so their chains
can be pooled: per method label present in every report, SR_1..SR_5 and the average length
with a bootstrap interval over all pooled chains (`clover_jax.evaluation.stats`), and for each
`--pair MA:MB` the paired difference MA - MB, pairing the two methods chain by chain within
each report. The reports must agree in scene, budget, controller and planner settings and
checkpoints (keys an older report predates count at the behaviour before they existed, as
`experiments.reporting.with_config_defaults` fills them); a chain set that appears twice (the same seed and chains) is refused, since it
would count the same chains twice. JSON on stdout and in --out.
"""
from __future__ import annotations

import argparse
import sys

from experiments.compare_evaluations import format_paired, load_report, parse_pairs
from experiments.reporting import emit_report, with_config_defaults

# config keys that must agree for the chains of the reports to be samples of one setting
_SAME_CONFIG = ("scene", "budget", "control", "planner", "action_frame")


def _checkpoint_ids(rep: dict) -> dict:
    return {k: v.get("meta_sha256", v.get("path")) for k, v in rep.get("checkpoints", {}).items()}


def pool(reports: list[dict], names: list[str], pairs: list[tuple[str, str]] | None = None) -> dict:
    """Pooled figures of `reports` (evaluation reports; `names` label them in errors and the output)."""
    from clover_jax.evaluation import stats

    if len(reports) < 2:
        raise ValueError(f"pooling needs at least two reports, got {len(reports)}")
    reports = [with_config_defaults(r) for r in reports]  # keys a report predates compare as their behaviour then
    first = reports[0]
    for rep, name in zip(reports[1:], names[1:]):
        for key in _SAME_CONFIG:
            if rep["config"].get(key) != first["config"].get(key):
                raise ValueError(f"{name} differs from {names[0]} in {key} ({rep['config'].get(key)!r} vs "
                                 f"{first['config'].get(key)!r}): not the same setting")
        if _checkpoint_ids(rep) != _checkpoint_ids(first):
            raise ValueError(f"{name} was run with other checkpoints than {names[0]} "
                             f"({_checkpoint_ids(rep)} vs {_checkpoint_ids(first)})")
    common = [m for m in first["methods"] if all(m in r["methods"] for r in reports[1:])]
    if not common:
        raise ValueError(f"no method label in every report ({[list(r['methods']) for r in reports]})")
    for m in common:
        seen = {}
        for rep, name in zip(reports, names):
            sha = rep["methods"][m].get("chain_set_sha256")
            if sha is None:
                raise ValueError(f"{name}: method {m!r} has no chain_set_sha256 (a report written before chain "
                                 "sets were recorded cannot be checked for overlap)")
            if sha in seen:
                raise ValueError(f"{name} and {seen[sha]} hold the same chains for {m!r} (chain seed "
                                 f"{rep['config'].get('chain_seed')}): pooling would count them twice")
            seen[sha] = name
    out = {"scene": first["config"]["scene"],
           "reports": [{"path": n, "chain_seed": r["config"].get("chain_seed"),
                        "num_chains": len(r["methods"][common[0]]["chain_successes"])} for r, n in zip(reports, names)],
           "methods": {}, "pairs": {}}
    for m in common:
        succ = [s for r in reports for s in r["methods"][m]["chain_successes"]]
        out["methods"][m] = stats.bootstrap_chain_metrics(succ)
    for ma, mb in pairs or []:
        for rep, name in zip(reports, names):
            for meth in (ma, mb):
                if meth not in rep["methods"]:
                    raise ValueError(f"method {meth!r} not in {name} (it has {list(rep['methods'])})")
        sa, sb = [], []
        for rep in reports:
            a, b = rep["methods"][ma]["chain_successes"], rep["methods"][mb]["chain_successes"]
            n = min(len(a), len(b))
            sa += a[:n]
            sb += b[:n]
        out["pairs"][f"{ma}:{mb}"] = stats.paired_difference(sa, sb)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("reports", nargs="+", help="evaluation.json files of the same settings, other chain seeds")
    p.add_argument("--pair", action="append", default=[], metavar="MA:MB",
                   help="paired difference of method MA minus MB within each report, pooled (repeatable)")
    p.add_argument("--out", default="")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    pairs = parse_pairs(args.pair, p)
    res = pool([load_report(f) for f in args.reports], list(args.reports), pairs)
    for m, d in res["methods"].items():
        lo, hi = d["avg_len_ci"]
        print(f"{m}: {d['avg_len']:.2f} [{lo:.2f}, {hi:.2f}] on {d['num_chains']} chains", file=sys.stderr)
    for m, d in res["pairs"].items():
        print(format_paired(m, d), file=sys.stderr)
    emit_report(res, args.out)


if __name__ == "__main__":
    main()
