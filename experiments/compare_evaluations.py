"""Paired comparison of two evaluation reports on the same chains.

    python -m experiments.compare_evaluations A/evaluation.json B/evaluation.json \
        [--methods clover_oracle,open_loop_dt5 | --pair clover_oracle:open_loop_dt5] [--out diff.json]

For settings that cannot share one batch (a different checkpoint or gripper rule), run
`experiments.evaluate` twice with the same scene and chain seed and compare here: chains are the
first N of the seed's fixed set (prefix-stable), so the common prefix of the two runs holds the
same chains, and the paired bootstrap of `clover_jax.evaluation.stats.paired_difference` removes
the chain-difficulty spread both share. Prints, per method present in both, A minus B in average
length with its 95% interval and the chains each got further on; JSON on stdout and in --out.
`--pair MA:MB` pairs method MA of A with method MB of B instead (e.g. Algorithm 1 of one run
against open loop of another; A may equal B), labelled "MA:MB".

A and B may each be a comma-separated list of reports, one per chain seed (A1,A2 B1,B2): report i
of A is paired with report i of B (same scene, chain seed, budget), and the paired chains of all
seeds are joined into one bootstrap; a chain seed listed twice is refused (it would count the
same chains twice). `same_host` says whether every report records the same machine, vector
extension and library versions (`clover_jax.host.hosts_match`; None when a report predates the
record or one of its fields): across machines the per-chain results carry extra noise from
contact dynamics. `same_lookup_data` says the same of the clip table a lookup-using planner read
(the reports' `lookup_data` fingerprints; None when a report predates it or uses no lookup): the
data regenerated on another host holds other demonstrations.
"""
from __future__ import annotations

import argparse
import json
import sys

from clover_jax.host import hosts_match
from experiments.reporting import emit_report


def load_report(path: str) -> dict:
    try:
        with open(path) as f:
            rep = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"no evaluation report at {path!r} (experiments.evaluate writes <out>/evaluation.json)")
    except json.JSONDecodeError as e:
        raise ValueError(f"{path!r} is not a JSON evaluation report: {e}") from None
    if "methods" not in rep or "config" not in rep:
        raise ValueError(f"{path!r} is not an evaluation report (no 'methods' / 'config')")
    return rep


def compare(a, b, methods: list[str] | None = None, pairs: list[tuple[str, str]] | None = None) -> dict:
    """Paired differences A - B per method label present in both (or in `methods`), or per
    (method of A, method of B) in `pairs`. `a` and `b` are reports or equally long lists of
    reports, one per chain seed; list entry i of A pairs with entry i of B, and the seeds' chains
    are joined."""
    from clover_jax.evaluation import stats

    a_reps, b_reps = (list(x) if isinstance(x, (list, tuple)) else [x] for x in (a, b))
    if len(a_reps) != len(b_reps) or not a_reps:
        raise ValueError(f"A and B need as many reports each (one per chain seed), got {len(a_reps)} and {len(b_reps)}")
    for ra, rb in zip(a_reps, b_reps):
        for key in ("scene", "chain_seed", "budget"):
            if ra["config"].get(key) != rb["config"].get(key):
                raise ValueError(f"the reports differ in {key} ({ra['config'].get(key)!r} vs {rb['config'].get(key)!r}): "
                                 "their chains are not the same")
    seeds = [(r["config"].get("chain_seed"), r["config"].get("chain_file", "")) for r in a_reps]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"a chain seed is listed twice ({[s for s, _ in seeds]}): its chains would count twice")
    if pairs:
        for ma, mb in pairs:
            for m, reps, name in ((ma, a_reps, "A"), (mb, b_reps, "B")):
                for rep in reps:
                    if m not in rep["methods"]:
                        raise ValueError(f"method {m!r} not in report {name} (it has {list(rep['methods'])})")
        rows = [(f"{ma}:{mb}", ma, mb) for ma, mb in pairs]
    else:
        common = [m for m in a_reps[0]["methods"] if all(m in r["methods"] for r in a_reps + b_reps)]
        if methods:
            missing = [m for m in methods if m not in common]
            if missing:
                raise ValueError(f"method(s) {missing} not in both reports (common: {common})")
            common = methods
        if not common:
            raise ValueError(f"no method in both reports (A: {list(a_reps[0]['methods'])}, B: {list(b_reps[0]['methods'])})")
        rows = [(m, m, m) for m in common]
    chain_seed = a_reps[0]["config"]["chain_seed"] if len(a_reps) == 1 else [s for s, _ in seeds]
    same_host = hosts_match([r.get("host") for r in a_reps + b_reps])
    lookups = [(r.get("lookup_data") or {}).get("fingerprint") for r in a_reps + b_reps]
    same_lookup = None if any(f is None for f in lookups) else all(f == lookups[0] for f in lookups)
    out = {"scene": a_reps[0]["config"]["scene"], "chain_seed": chain_seed, "same_host": same_host,
           "same_lookup_data": same_lookup, "methods": {}}
    for label, ma, mb in rows:
        sa, sb = [], []
        for ra, rb in zip(a_reps, b_reps):
            xa, xb = ra["methods"][ma]["chain_successes"], rb["methods"][mb]["chain_successes"]
            n = min(len(xa), len(xb))
            sa += list(xa[:n])
            sb += list(xb[:n])
        out["methods"][label] = stats.paired_difference(sa, sb)
    return out


def parse_pairs(specs: list[str], parser: argparse.ArgumentParser) -> list[tuple[str, str]]:
    """--pair values "MA:MB" -> [(MA, MB)]; a malformed one is a parser error naming it."""
    pairs = []
    for spec in specs:
        ma, sep, mb = spec.partition(":")
        if not (sep and ma and mb):
            parser.error(f"--pair takes METHOD_A:METHOD_B, got {spec!r}")
        pairs.append((ma, mb))
    return pairs


def format_paired(label: str, d: dict) -> str:
    """One line for a `stats.paired_difference` result: A, B, A - B with its interval, chain counts."""
    lo, hi = d["avg_len_diff_ci"]
    return (f"{label}: A {d['avg_len_a']:.2f} - B {d['avg_len_b']:.2f} = {d['avg_len_diff']:+.2f} [{lo:+.2f}, {hi:+.2f}] "
            f"on {d['num_chains']} chains (A further {d['chains_a_longer']}, B further {d['chains_b_longer']})")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("a", help="evaluation.json, or a comma-separated list of them (one per chain seed)")
    p.add_argument("b", help="as A: the same chain seeds in the same order")
    p.add_argument("--methods", default="", help="comma-separated method labels (default: all in both)")
    p.add_argument("--pair", action="append", default=[], metavar="MA:MB",
                   help="pair method MA of A with method MB of B (repeatable; instead of --methods)")
    p.add_argument("--out", default="")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    pairs = parse_pairs(args.pair, p)
    if pairs and args.methods:
        p.error("--pair and --methods do not combine")
    a, b = ([load_report(f) for f in arg.split(",") if f] for arg in (args.a, args.b))
    res = compare(a, b, [m for m in args.methods.split(",") if m] or None, pairs)
    res.update(a=args.a, b=args.b)
    for m, d in res["methods"].items():
        print(format_paired(m, d), file=sys.stderr)
    if res["same_host"] is False:
        print("note: the reports come from different machines or library versions (see their 'host')", file=sys.stderr)
    if res["same_lookup_data"] is False:
        print("note: the reports' planners looked plans up in different data (see their 'lookup_data')", file=sys.stderr)
    emit_report(res, args.out)


if __name__ == "__main__":
    main()
