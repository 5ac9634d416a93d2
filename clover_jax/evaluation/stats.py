"""CALVIN chain metrics with their spread: percentile-bootstrap intervals over chains, per-task
success, paired method comparisons on the same chains, and a Markdown table.

Pure numpy, deterministic for a seed. The unit of resampling is the chain: a closed-loop run on
N chains gives N i.i.d. draws of "number of consecutive successful subtasks" (0..chain_len), so
resampling N chains with replacement (indices [R, N], drawn in fixed-size blocks of resamples so
memory stays bounded) and recomputing SR_1..SR_L and the average length on every resample gives
their bootstrap distributions; the interval is the central `confidence` share of it (percentile
bootstrap). Chain-level intervals only: they do not include the spread over env seeds / object
placements of the *same* chain, nor over training runs.

    m = bootstrap_chain_metrics(res["num_successes"])          # res: rollout.evaluate_chains
    m["sr"], m["sr_ci"], m["avg_len"], m["avg_len_ci"]
    d = paired_difference(closed["num_successes"], open_["num_successes"])   # same chains
    print(format_metrics_table({"closed loop": m_closed, "open loop": m_open}))

Point estimates are computed exactly as `clover_jax.envs.chains.chain_metrics` does
(SR_i = share of chains with >= i successes, avg_len = sum_i SR_i), and each resample's figures
with the same arithmetic, so an input with no spread gives an interval of width exactly 0.
"""
from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence

import numpy as np

DEFAULT_CHAIN_LEN = 5
DEFAULT_NUM_RESAMPLES = 10000
DEFAULT_CONFIDENCE = 0.95
# resample indices drawn per block: about this many int64 entries (8 MiB), whatever N is
_BLOCK_ENTRIES = 1 << 20


# ---------------------------------------------------------------------------------------------
# Argument checks
# ---------------------------------------------------------------------------------------------
def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _check_chain_len(chain_len) -> int:
    if not _is_int(chain_len) or chain_len < 1:
        raise ValueError(f"chain_len must be a positive int, got {chain_len!r}")
    return int(chain_len)


def _check_bootstrap_args(num_resamples, confidence, seed) -> tuple[int, float, int]:
    if not _is_int(num_resamples) or num_resamples < 1:
        raise ValueError(f"num_resamples must be a positive int, got {num_resamples!r}")
    if isinstance(confidence, (bool, np.bool_)) or not isinstance(confidence, (int, float, np.floating, np.integer)):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    if not 0.0 < float(confidence) < 1.0:  # also rejects NaN
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    if not _is_int(seed) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    return int(num_resamples), float(confidence), int(seed)


def _as_counts(num_successes, chain_len: int, name: str = "num_successes") -> np.ndarray:
    """int64 [N] per-chain success counts, each in [0, chain_len]; ValueError otherwise."""
    n = np.asarray(num_successes)
    if n.ndim != 1 or n.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array of per-chain counts, got shape {n.shape}")
    if n.dtype == bool:
        raise ValueError(f"{name} must hold integer counts, got booleans")
    if np.issubdtype(n.dtype, np.integer):
        n = n.astype(np.int64)
    elif np.issubdtype(n.dtype, np.floating):
        if not np.all(np.isfinite(n)) or np.any(n != np.round(n)):
            raise ValueError(f"{name} must hold integers, got {n[~(np.isfinite(n) & (n == np.round(n)))][:5]}")
        n = n.astype(np.int64)
    else:
        raise ValueError(f"{name} must hold integers, got dtype {n.dtype}")
    if n.min() < 0 or n.max() > chain_len:
        raise ValueError(f"{name} must lie in [0, {chain_len}], got range [{n.min()}, {n.max()}]")
    return n


# ---------------------------------------------------------------------------------------------
# Bootstrap machinery
# ---------------------------------------------------------------------------------------------
def _python_sum(terms: np.ndarray) -> np.ndarray:
    """Elementwise what Python's built-in `sum` returns for float rows: terms [R, L] -> [R].

    chain_metrics' avg_len is `sum(sr)` of Python floats; from Python 3.12 that is Neumaier's
    compensated sum (CPython's builtin_sum_impl), before that plain left-to-right addition. Doing
    the same here makes every resample's avg_len bit-identical to chain_metrics on that resample.
    """
    total = np.zeros(terms.shape[0])
    if sys.version_info < (3, 12):
        for x in terms.T:
            total = total + x
        return total
    comp = np.zeros_like(total)
    for x in terms.T:
        t = total + x
        comp += np.where(np.abs(total) >= np.abs(x), (total - t) + x, (x - t) + total)
        total = t
    return np.where((comp != 0) & np.isfinite(comp), total + comp, total)


def _figures(vals: np.ndarray, chain_len: int) -> tuple[np.ndarray, np.ndarray]:
    """SR [R, L] and avg_len [R] of R samples vals int [R, N], with chain_metrics' arithmetic:
    SR_i = (count of >= i) / N, avg_len = sum(SR_1, ..., SR_L) as Python sums floats."""
    n = vals.shape[1]
    sr = np.stack([np.count_nonzero(vals >= i, axis=1) / n for i in range(1, chain_len + 1)], axis=1)
    return sr, _python_sum(sr)


def _resample_index_blocks(n: int, num_resamples: int, seed: int):
    """Yields (lo, hi, idx int64 [hi - lo, n]): the resamples' chain indices, in blocks."""
    rng = np.random.default_rng(seed)
    block = max(1, _BLOCK_ENTRIES // n)
    for lo in range(0, num_resamples, block):
        hi = min(num_resamples, lo + block)
        yield lo, hi, rng.integers(0, n, size=(hi - lo, n))


def _interval(samples: np.ndarray, confidence: float) -> np.ndarray:
    """Percentile interval along axis 0: [..., 2] (lo, hi)."""
    a = (1.0 - confidence) / 2.0
    q = np.quantile(samples, [a, 1.0 - a], axis=0)
    return np.moveaxis(q, 0, -1)


def _pair(x) -> list[float]:
    return [float(x[0]), float(x[1])]


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------
def bootstrap_chain_metrics(
    num_successes,
    chain_len: int = DEFAULT_CHAIN_LEN,
    num_resamples: int = DEFAULT_NUM_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> dict:
    """SR_1..SR_L and the average length with percentile-bootstrap intervals over chains.

    num_successes: int [N], consecutive successful subtasks per chain, each in [0, chain_len].
    Returns (JSON-ready, plain floats/ints):
        num_chains      N
        sr              [SR_1, ..., SR_L]           (as chain_metrics)
        sr_ci           [[lo, hi], ...] per SR_i
        avg_len         float                       (as chain_metrics)
        avg_len_ci      [lo, hi]
        confidence, num_resamples, bootstrap_seed
    All figures share the same R resamples. Deterministic for (input, num_resamples, seed).
    ValueError for empty / non-1-D input, non-integers, counts outside [0, chain_len],
    confidence not in (0, 1), num_resamples < 1, a negative or non-int seed.
    """
    chain_len = _check_chain_len(chain_len)
    num_resamples, confidence, seed = _check_bootstrap_args(num_resamples, confidence, seed)
    n = _as_counts(num_successes, chain_len)
    sr, avg = _figures(n[None, :], chain_len)
    sr_b = np.empty((num_resamples, chain_len))
    avg_b = np.empty(num_resamples)
    for lo, hi, idx in _resample_index_blocks(n.size, num_resamples, seed):
        sr_b[lo:hi], avg_b[lo:hi] = _figures(n[idx], chain_len)
    return {
        "num_chains": int(n.size),
        "sr": [float(x) for x in sr[0]],
        "sr_ci": [_pair(c) for c in _interval(sr_b, confidence)],
        "avg_len": float(avg[0]),
        "avg_len_ci": _pair(_interval(avg_b, confidence)),
        "confidence": confidence,
        "num_resamples": num_resamples,
        "bootstrap_seed": seed,
    }


def paired_difference(
    num_successes_a,
    num_successes_b,
    chain_len: int = DEFAULT_CHAIN_LEN,
    num_resamples: int = DEFAULT_NUM_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> dict:
    """Method A minus method B, evaluated on the SAME chains (entry j of both is chain j):
    paired bootstrap (one set of resampled chain indices for both), which removes the
    chain-difficulty spread the two share and so is much tighter than comparing two unpaired
    intervals.

    Returns:
        num_chains
        avg_len_a, avg_len_b, avg_len_diff (a - b), avg_len_diff_ci [lo, hi]
        sr_diff [L] (SR_i of a - SR_i of b), sr_diff_ci [[lo, hi], ...]
        chains_a_longer, chains_b_longer, chains_tied   counts of chains by which went further
        share_resamples_diff_le_0   share of resamples with avg_len_diff <= 0 (a one-sided
                                    bootstrap figure for "A is not better than B")
        confidence, num_resamples, bootstrap_seed
    Identical inputs give a difference and interval of exactly 0. ValueError as in
    bootstrap_chain_metrics, and for inputs of different lengths.
    """
    chain_len = _check_chain_len(chain_len)
    num_resamples, confidence, seed = _check_bootstrap_args(num_resamples, confidence, seed)
    a = _as_counts(num_successes_a, chain_len, "num_successes_a")
    b = _as_counts(num_successes_b, chain_len, "num_successes_b")
    if a.shape != b.shape:
        raise ValueError(
            f"paired_difference needs both methods on the same chains: got {a.size} and {b.size} chains"
        )
    sr_a, avg_a = _figures(a[None, :], chain_len)
    sr_b, avg_b = _figures(b[None, :], chain_len)
    d_sr = np.empty((num_resamples, chain_len))
    d_avg = np.empty(num_resamples)
    for lo, hi, idx in _resample_index_blocks(a.size, num_resamples, seed):
        ra, aa = _figures(a[idx], chain_len)
        rb, ab = _figures(b[idx], chain_len)
        d_sr[lo:hi], d_avg[lo:hi] = ra - rb, aa - ab
    return {
        "num_chains": int(a.size),
        "avg_len_a": float(avg_a[0]),
        "avg_len_b": float(avg_b[0]),
        "avg_len_diff": float(avg_a[0] - avg_b[0]),
        "avg_len_diff_ci": _pair(_interval(d_avg, confidence)),
        "sr_diff": [float(x) for x in (sr_a[0] - sr_b[0])],
        "sr_diff_ci": [_pair(c) for c in _interval(d_sr, confidence)],
        "chains_a_longer": int(np.count_nonzero(a > b)),
        "chains_b_longer": int(np.count_nonzero(b > a)),
        "chains_tied": int(np.count_nonzero(a == b)),
        "share_resamples_diff_le_0": float(np.mean(d_avg <= 0.0)),
        "confidence": confidence,
        "num_resamples": num_resamples,
        "bootstrap_seed": seed,
    }


def _names_of(c):
    """A chain's task names if `c` is a `Chain` or a sequence of task names, else None."""
    tasks = getattr(c, "tasks", c)
    if isinstance(tasks, (str, np.ndarray)) or not isinstance(tasks, Sequence):
        return None
    return tuple(tasks) if all(isinstance(t, str) for t in tasks) else None


def _task_name_rows(chain_tasks, task_names) -> list[tuple[str, ...]]:
    """Per chain the task names, from int ids [N, L], name sequences, or `Chain`s."""
    if not hasattr(chain_tasks, "__array__"):
        items = list(chain_tasks)
        names = [_names_of(c) for c in items]
        if all(r is not None for r in names):
            return names
        chain_tasks = items
    ids = np.asarray(chain_tasks)
    if ids.dtype == bool or not np.issubdtype(ids.dtype, np.integer) or ids.ndim != 2:
        raise ValueError(
            "chain_tasks must be int task ids [N, L], N sequences of task names or N Chains, "
            f"got an array of dtype {ids.dtype} and shape {ids.shape}"
        )
    if task_names is None:
        from clover_jax.envs.tasks import TASK_NAMES as task_names  # noqa: N811 (jax import: lazy)
    if ids.size and (ids.min() < 0 or ids.max() >= len(task_names)):
        raise ValueError(f"task ids must lie in [0, {len(task_names)}), got range [{ids.min()}, {ids.max()}]")
    return [tuple(task_names[int(t)] for t in row) for row in ids]


def per_task_success(chain_tasks, num_successes, task_names: Sequence[str] | None = None) -> dict:
    """Success per task under CALVIN's protocol.

    chain_tasks: the chains' tasks: int task ids [N, L] (names from `task_names`, default
        clover_jax.envs.tasks.TASK_NAMES), or N sequences of task names, or N `Chain`s.
    num_successes: int [N], each in [0, L].
    A chain's subtask k is attempted iff all its earlier subtasks succeeded (k <= count; a chain
    stops at its first failure) and succeeded iff k < count. Returns
    {task: {"attempts", "successes", "rate"}} for every task that occurs in the chains, sorted by
    name; rate = successes / attempts, None for a task never attempted.
    """
    rows = _task_name_rows(chain_tasks, task_names)
    if not rows:
        raise ValueError("per_task_success needs at least one chain")
    lens = {len(r) for r in rows}
    if len(lens) != 1 or 0 in lens:
        raise ValueError(f"chains must share one non-zero length, got lengths {sorted(lens)}")
    (chain_len,) = lens
    n = _as_counts(num_successes, chain_len)
    if n.size != len(rows):
        raise ValueError(f"{len(rows)} chains but {n.size} success counts")
    att: dict[str, int] = {t: 0 for r in rows for t in r}
    ok: dict[str, int] = dict.fromkeys(att, 0)
    for tasks, count in zip(rows, n):
        for k in range(min(int(count) + 1, chain_len)):
            att[tasks[k]] += 1
            ok[tasks[k]] += int(k < count)
    return {
        t: {"attempts": att[t], "successes": ok[t], "rate": (ok[t] / att[t]) if att[t] else None}
        for t in sorted(att)
    }


def _fmt_ci(ci) -> str:
    return f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def format_metrics_table(rows: Mapping[str, Mapping]) -> str:
    """A Markdown table: method | SR_1 .. SR_L (percent) | avg len [CI] | chains.

    rows: method name -> a dict with "sr" and "avg_len" (bootstrap_chain_metrics' output, or
    chain_metrics' plus "num_chains"); "avg_len_ci" and "confidence" are shown when present,
    "num_chains" defaults to "?". All rows must have the same number of SR_i.
    """
    if not rows:
        raise ValueError("format_metrics_table needs at least one row")
    lens = {len(r["sr"]) for r in rows.values()}
    if len(lens) != 1:
        raise ValueError(f"rows must share one chain length, got {sorted(lens)} SR entries")
    (chain_len,) = lens
    confs = {r.get("confidence") for r in rows.values() if r.get("avg_len_ci") is not None}
    if len(confs) == 1:
        (c,) = confs
        len_head = f"avg len [{100 * c:g}% CI]"
    elif confs:
        len_head = "avg len [CI, level per row]"
    else:
        len_head = "avg len"
    head = ["method"] + [f"SR_{i}" for i in range(1, chain_len + 1)] + [len_head, "chains"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for name, r in rows.items():
        avg = f"{float(r['avg_len']):.2f}"
        if r.get("avg_len_ci") is not None:
            avg += " " + _fmt_ci(r["avg_len_ci"])
            if len(confs) > 1:
                avg += f" ({100 * r['confidence']:g}%)"
        cells = [str(name).replace("|", "\\|")] + [f"{100 * float(s):.1f}%" for s in r["sr"]]
        cells += [avg, str(r.get("num_chains", "?"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
