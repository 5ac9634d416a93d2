"""Bootstrap chain metrics, per-task success, paired differences, the Markdown table (no env)."""
import json

import numpy as np
import pytest

from clover_jax.envs import chains as C
from clover_jax.evaluation import stats

R = 2000  # resamples in the tests: enough for the properties checked, fast on 2 cores


def test_hand_computed_point_estimates():
    m = stats.bootstrap_chain_metrics([0, 1, 5, 2], num_resamples=R)
    assert m["sr"] == [0.75, 0.5, 0.25, 0.25, 0.25]
    assert m["avg_len"] == 2.0
    assert m["num_chains"] == 4 and m["num_resamples"] == R and m["confidence"] == 0.95
    assert m["bootstrap_seed"] == 0
    assert len(m["sr_ci"]) == 5 and all(len(c) == 2 for c in m["sr_ci"])
    json.dumps(m)  # JSON-ready


def test_point_estimates_equal_chain_metrics():
    rng = np.random.default_rng(1)
    for n in (1, 7, 333):
        x = rng.integers(0, 6, n)
        m, ref = stats.bootstrap_chain_metrics(x, num_resamples=50), C.chain_metrics(x)
        assert m["sr"] == ref["sr"] and m["avg_len"] == ref["avg_len"]


def test_interval_contains_the_estimate_and_shrinks_with_n():
    p = np.array([0.2, 0.2, 0.2, 0.15, 0.15, 0.1])  # P(count = 0..5)
    rng = np.random.default_rng(0)
    widths = []
    for n in (50, 200, 1000):
        x = rng.choice(6, size=n, p=p)
        m = stats.bootstrap_chain_metrics(x, num_resamples=R, seed=3)
        lo, hi = m["avg_len_ci"]
        assert lo <= m["avg_len"] <= hi and lo < hi
        for s, (lo_i, hi_i) in zip(m["sr"], m["sr_ci"]):
            assert 0.0 <= lo_i <= s <= hi_i <= 1.0
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2]
    # about the normal-approximation width 2 * 1.96 * sd / sqrt(n)
    sd = np.sqrt(np.sum(p * np.arange(6) ** 2) - np.sum(p * np.arange(6)) ** 2)
    assert widths[2] == pytest.approx(2 * 1.96 * sd / np.sqrt(1000), rel=0.15)


def test_constant_input_has_zero_width():
    for value in (0, 3, 5):
        m = stats.bootstrap_chain_metrics([value] * 37, num_resamples=300)
        assert m["avg_len_ci"] == [m["avg_len"]] * 2 == [float(value)] * 2
        assert m["sr_ci"] == [[s, s] for s in m["sr"]]


def test_deterministic_for_a_seed():
    x = np.random.default_rng(4).integers(0, 6, 120)
    a = stats.bootstrap_chain_metrics(x, num_resamples=R, seed=11)
    assert a == stats.bootstrap_chain_metrics(list(x), num_resamples=R, seed=11)
    assert a != stats.bootstrap_chain_metrics(x, num_resamples=R, seed=12)
    # integral floats are accepted, as by chain_metrics
    assert a == stats.bootstrap_chain_metrics(x.astype(float), num_resamples=R, seed=11)


def test_confidence_level_widens_the_interval():
    x = np.random.default_rng(5).integers(0, 6, 100)
    w = lambda c: np.diff(stats.bootstrap_chain_metrics(x, num_resamples=R, confidence=c)["avg_len_ci"])[0]
    assert w(0.5) < w(0.9) < w(0.99)


def test_bootstrap_errors():
    for bad in ([], [[1, 2]], [1.5], [-1], [6], [np.nan], [True, False], ["a"], 3):
        with pytest.raises(ValueError, match="num_successes"):
            stats.bootstrap_chain_metrics(bad, num_resamples=10)
    with pytest.raises(ValueError, match=r"\[0, 3\]"):
        stats.bootstrap_chain_metrics([4], chain_len=3, num_resamples=10)
    for bad in (0.0, 1.0, 95, -0.1, float("nan"), "0.95", None):
        with pytest.raises(ValueError, match="confidence"):
            stats.bootstrap_chain_metrics([1, 2], confidence=bad, num_resamples=10)
    for bad in (0, -5, 2.5, None):
        with pytest.raises(ValueError, match="num_resamples"):
            stats.bootstrap_chain_metrics([1, 2], num_resamples=bad)
    for bad in (-1, 0.5, None):
        with pytest.raises(ValueError, match="seed"):
            stats.bootstrap_chain_metrics([1, 2], num_resamples=10, seed=bad)
    with pytest.raises(ValueError, match="chain_len"):
        stats.bootstrap_chain_metrics([1, 2], chain_len=0, num_resamples=10)


def test_per_task_success_hand_example():
    chains = [("a", "b", "c"), ("b", "a", "d"), ("c", "d", "a"), ("a", "c", "b")]
    counts = [0, 3, 1, 2]
    # chain 0: a tried, failed. chain 1: b, a, d all succeeded. chain 2: c ok, d tried, failed.
    # chain 3: a ok, c ok, b tried, failed.
    expect = {
        "a": {"attempts": 3, "successes": 2, "rate": 2 / 3},
        "b": {"attempts": 2, "successes": 1, "rate": 0.5},
        "c": {"attempts": 2, "successes": 2, "rate": 1.0},
        "d": {"attempts": 2, "successes": 1, "rate": 0.5},
    }
    assert stats.per_task_success(chains, counts) == expect
    assert list(stats.per_task_success(chains, counts)) == ["a", "b", "c", "d"]
    # the same from int ids with explicit names; a task that occurs but is never tried: rate None
    names = ("a", "b", "c", "d", "e")
    ids = np.array([[names.index(t) for t in ch] for ch in chains])
    assert stats.per_task_success(ids, counts, task_names=names) == expect
    assert stats.per_task_success([("a", "e")], [0]) == {
        "a": {"attempts": 1, "successes": 0, "rate": 0.0}, "e": {"attempts": 0, "successes": 0, "rate": None}}


def test_per_task_success_on_real_chains():
    chains = C.generate_chains(40, seed=0)
    counts = np.random.default_rng(0).integers(0, 6, 40)
    by_name = stats.per_task_success(chains, counts)
    assert by_name == stats.per_task_success(C.chain_task_ids(chains), counts)  # TASK_NAMES default
    assert sum(v["attempts"] for v in by_name.values()) == int(np.minimum(counts + 1, 5).sum())
    assert sum(v["successes"] for v in by_name.values()) == int(counts.sum())


def test_per_task_success_errors():
    with pytest.raises(ValueError, match="at least one"):
        stats.per_task_success([], [])
    with pytest.raises(ValueError, match="3 success counts"):
        stats.per_task_success([("a", "b")] * 2, [0, 1, 2])
    with pytest.raises(ValueError, match="one non-zero length"):
        stats.per_task_success([("a", "b"), ("a",)], [0, 1])
    with pytest.raises(ValueError, match=r"\[0, 2\]"):
        stats.per_task_success([("a", "b")], [3])
    with pytest.raises(ValueError, match="task ids"):
        stats.per_task_success(np.array([[0, 9]]), [1], task_names=("a", "b"))
    with pytest.raises(ValueError, match="chain_tasks"):
        stats.per_task_success(np.array([[0.5, 1.0]]), [1], task_names=("a", "b"))


def test_paired_difference():
    rng = np.random.default_rng(2)
    b = rng.integers(0, 6, 300)
    same = stats.paired_difference(b, b.copy(), num_resamples=R)
    assert same["avg_len_diff"] == 0.0 and same["avg_len_diff_ci"] == [0.0, 0.0]
    assert same["sr_diff_ci"] == [[0.0, 0.0]] * 5 and same["chains_tied"] == 300
    a = np.minimum(b + (rng.random(300) < 0.3), 5)  # A goes one subtask further on ~30% of chains
    d = stats.paired_difference(a, b, num_resamples=R, seed=1)
    ma, mb = C.chain_metrics(a), C.chain_metrics(b)
    assert d["avg_len_a"] == ma["avg_len"] and d["avg_len_b"] == mb["avg_len"]
    assert d["avg_len_diff"] == pytest.approx(ma["avg_len"] - mb["avg_len"])
    lo, hi = d["avg_len_diff_ci"]
    assert 0.0 < lo <= d["avg_len_diff"] <= hi
    assert d["chains_b_longer"] == 0 and d["chains_a_longer"] + d["chains_tied"] == 300
    assert d["share_resamples_diff_le_0"] == 0.0
    # pairing removes the shared chain spread: tighter than the unpaired intervals
    ua = stats.bootstrap_chain_metrics(a, num_resamples=R)["avg_len_ci"]
    assert hi - lo < 0.5 * (ua[1] - ua[0])
    assert d == stats.paired_difference(a, b, num_resamples=R, seed=1)
    json.dumps(d)
    with pytest.raises(ValueError, match="same chains"):
        stats.paired_difference([1, 2], [1, 2, 3], num_resamples=10)
    with pytest.raises(ValueError, match="num_successes_b"):
        stats.paired_difference([1, 2], [1, 7], num_resamples=10)
    with pytest.raises(ValueError, match="confidence"):
        stats.paired_difference([1, 2], [1, 2], confidence=1.0)


def test_format_metrics_table():
    m = stats.bootstrap_chain_metrics([0, 1, 5, 2], num_resamples=200)
    table = stats.format_metrics_table({"closed loop": m, "open | loop": {**C.chain_metrics([1, 1]), "num_chains": 2}})
    lines = table.strip().split("\n")
    assert lines[0] == "| method | SR_1 | SR_2 | SR_3 | SR_4 | SR_5 | avg len [95% CI] | chains |"
    assert lines[1] == "|---|---:|---:|---:|---:|---:|---:|---:|"
    lo, hi = m["avg_len_ci"]
    assert lines[2] == f"| closed loop | 75.0% | 50.0% | 25.0% | 25.0% | 25.0% | 2.00 [{lo:.2f}, {hi:.2f}] | 4 |"
    assert lines[3] == "| open \\| loop | 100.0% | 0.0% | 0.0% | 0.0% | 0.0% | 1.00 | 2 |"
    with pytest.raises(ValueError):
        stats.format_metrics_table({})
    with pytest.raises(ValueError, match="chain length"):
        stats.format_metrics_table({"a": m, "b": C.chain_metrics([1], chain_len=3)})


def test_every_resample_figure_equals_chain_metrics_on_it():
    """The vectorised arithmetic (incl. Python's compensated float sum) is chain_metrics' exactly."""
    rng = np.random.default_rng(9)
    for n in (3, 300, 1001):
        vals = rng.integers(0, 6, (64, n))
        sr, avg = stats._figures(vals, 5)
        for r in range(64):
            ref = C.chain_metrics(vals[r])
            assert list(sr[r]) == ref["sr"] and avg[r] == ref["avg_len"]


def test_closed_loop_summary():
    from experiments import reporting

    chains = C.generate_chains(24, seed=2)
    counts = np.random.default_rng(3).integers(0, 6, 24)
    steps = np.where(np.arange(5)[None] <= counts[:, None], 100, 0)
    fails = {"nonfinite_actions": 0, "clipped_actions": np.arange(24), "diverged_steps": np.int32(2)}
    rep = reporting.closed_loop_summary(counts, chains, seed=2, planner="oracle", checkpoint="/ckpt/x",
                                        failure_counters=fails, extra={"scene": "D", "budget": 360},
                                        steps=steps, num_resamples=200)
    json.dumps(rep)
    assert rep["num_chains"] == 24 and rep["chain_seed"] == 2 and rep["chain_len"] == 5
    assert rep["planner"] == "oracle" and rep["checkpoint"] == "/ckpt/x" and rep["scene"] == "D"
    m = stats.bootstrap_chain_metrics(counts, num_resamples=200)
    assert rep["sr"] == m["sr"] and rep["avg_len_ci"] == m["avg_len_ci"] and rep["sr_ci"] == m["sr_ci"]
    assert rep["success_by_task"] == stats.per_task_success(chains, counts)
    assert rep["env_failures"] == {"nonfinite_actions": 0, "clipped_actions": 276, "diverged_steps": 2}
    attempted = int(np.minimum(counts + 1, 5).sum())
    assert rep["env_steps"] == int(steps.sum()) and rep["steps_per_attempted_subtask"] == 100.0 * steps.astype(bool).sum() / attempted
    # the first 24 of seed 2's set: the same fingerprint for the same chains, from any run size
    again = reporting.closed_loop_summary(counts, C.generate_chains(40, seed=2)[:24], seed=2, planner="p",
                                          checkpoint=None, failure_counters=fails, num_resamples=10)
    assert again["chain_set_sha256"] == rep["chain_set_sha256"] and "env_steps" not in again
    custom = reporting.closed_loop_summary(counts[:3], chains[5:8], seed=None, planner="p", checkpoint=None,
                                           failure_counters=fails, num_resamples=10)
    assert custom["chain_seed"] is None and custom["chain_set"] == "custom"
    with pytest.raises(ValueError, match="not generate_chains"):
        reporting.closed_loop_summary(counts, chains, seed=3, planner="p", checkpoint=None,
                                      failure_counters=fails, num_resamples=10)
    with pytest.raises(ValueError, match="lacks"):
        reporting.closed_loop_summary(counts, chains, seed=2, planner="p", checkpoint=None,
                                      failure_counters={"clipped_actions": 1}, num_resamples=10)
    with pytest.raises(ValueError, match="overwrite"):
        reporting.closed_loop_summary(counts, chains, seed=2, planner="p", checkpoint=None,
                                      failure_counters=fails, extra={"sr": 1}, num_resamples=10)
    with pytest.raises(ValueError, match="one per chain"):
        reporting.closed_loop_summary(counts[:5], chains, seed=2, planner="p", checkpoint=None,
                                      failure_counters=fails, num_resamples=10)
    with pytest.raises(ValueError, match="non-negative integer"):
        reporting.closed_loop_summary(counts, chains, seed=2, planner="p", checkpoint=None,
                                      failure_counters={**fails, "diverged_steps": -1}, num_resamples=10)
