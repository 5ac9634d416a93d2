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
"""
from __future__ import annotations

import argparse
import json
import sys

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


def compare(a: dict, b: dict, methods: list[str] | None = None, pairs: list[tuple[str, str]] | None = None) -> dict:
    """Paired differences A - B per method label present in both (or in `methods`), or per
    (method of A, method of B) in `pairs`."""
    from clover_jax.evaluation import stats

    for key in ("scene", "chain_seed", "budget"):
        if a["config"].get(key) != b["config"].get(key):
            raise ValueError(f"the reports differ in {key} ({a['config'].get(key)!r} vs {b['config'].get(key)!r}): "
                             "their chains are not the same")
    if pairs:
        for ma, mb in pairs:
            for m, rep, name in ((ma, a, "A"), (mb, b, "B")):
                if m not in rep["methods"]:
                    raise ValueError(f"method {m!r} not in report {name} (it has {list(rep['methods'])})")
        rows = [(f"{ma}:{mb}", ma, mb) for ma, mb in pairs]
    else:
        common = [m for m in a["methods"] if m in b["methods"]]
        if methods:
            missing = [m for m in methods if m not in common]
            if missing:
                raise ValueError(f"method(s) {missing} not in both reports (common: {common})")
            common = methods
        if not common:
            raise ValueError(f"no method in both reports (A: {list(a['methods'])}, B: {list(b['methods'])})")
        rows = [(m, m, m) for m in common]
    out = {"scene": a["config"]["scene"], "chain_seed": a["config"]["chain_seed"], "methods": {}}
    for label, ma, mb in rows:
        sa, sb = a["methods"][ma]["chain_successes"], b["methods"][mb]["chain_successes"]
        n = min(len(sa), len(sb))
        out["methods"][label] = stats.paired_difference(sa[:n], sb[:n])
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
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--methods", default="", help="comma-separated method labels (default: all in both)")
    p.add_argument("--pair", action="append", default=[], metavar="MA:MB",
                   help="pair method MA of A with method MB of B (repeatable; instead of --methods)")
    p.add_argument("--out", default="")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    pairs = parse_pairs(args.pair, p)
    if pairs and args.methods:
        p.error("--pair and --methods do not combine")
    res = compare(load_report(args.a), load_report(args.b), [m for m in args.methods.split(",") if m] or None, pairs)
    res.update(a=args.a, b=args.b)
    for m, d in res["methods"].items():
        print(format_paired(m, d), file=sys.stderr)
    emit_report(res, args.out)


if __name__ == "__main__":
    main()
