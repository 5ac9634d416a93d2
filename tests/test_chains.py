"""Chain protocol: start states, rules, deterministic generation, numeric states, metrics."""
import collections
import hashlib
import itertools

import numpy as np
import pytest

from clover_jax.envs import chains as C
from clover_jax.envs import layout
from clover_jax.envs.tasks import LIFT_TASKS, TASK_CATEGORY, TASK_NAMES


def S(blocks=("table", "table", "slider_left"), led=0, bulb=0, slider="right", drawer="closed", grasped=None):
    if grasped is None:
        grasped = int("grasped" in blocks)
    return C.SymbolicState(led, bulb, slider, drawer, tuple(blocks), grasped)


@pytest.fixture(scope="module")
def chains_1000():
    return C.generate_chains(1000, seed=0)


def test_192_initial_states():
    states = C.initial_states()
    assert len(states) == 192 == len(set(states))
    for s in states:
        assert s.grasped == 0 and s.blocks.count("table") in (1, 2)
        assert s.blocks.count("slider_left") <= 1 and s.blocks.count("slider_right") <= 1
        assert set(s.blocks) <= {"table", "slider_left", "slider_right"}
    assert all(C.num_valid_chains(s) > 0 for s in states)
    assert collections.Counter((s.led, s.lightbulb, s.slider, s.drawer) for s in states) == {
        k: 12 for k in itertools.product((0, 1), (0, 1), ("right", "left"), ("closed", "open"))
    }


def test_every_task_has_rules():
    assert set(C.RULES) == set(TASK_NAMES)
    assert all(len(C.RULES[t]) >= 1 for t in TASK_NAMES)


@pytest.mark.parametrize(
    "task, state, expect",
    [
        ("turn_on_led", S(led=0), S(led=1)),
        ("turn_on_led", S(led=1), None),
        ("turn_off_lightbulb", S(bulb=1), S(bulb=0)),
        ("move_slider_left", S(slider="right"), S(slider="left")),
        ("move_slider_left", S(slider="left"), None),
        ("open_drawer", S(drawer="closed"), S(drawer="open")),
        ("close_drawer", S(drawer="closed"), None),
        ("rotate_red_block_left", S(), S()),
        ("push_pink_block_right", S(), None),  # pink is in the slider
        # door right: the left compartment is reachable
        ("lift_pink_block_slider", S(slider="right"), S(("table", "table", "grasped"), slider="right")),
        ("lift_pink_block_slider", S(slider="left"), None),
        ("lift_red_block_table", S(), S(("grasped", "table", "slider_left"))),
        ("lift_red_block_drawer", S(("drawer", "table", "slider_left"), drawer="open"), S(("grasped", "table", "slider_left"), drawer="open")),
        ("lift_red_block_drawer", S(("drawer", "table", "slider_left"), drawer="closed"), None),
        # place needs the uncovered compartment free: door left -> slider_right
        ("place_in_slider", S(("grasped", "table", "slider_left"), slider="left"), S(("slider_right", "table", "slider_left"), slider="left")),
        ("place_in_slider", S(("grasped", "table", "slider_left"), slider="right"), None),
        ("place_in_slider", S(("table", "table", "slider_left")), None),  # nothing grasped
        ("place_in_drawer", S(("grasped", "table", "slider_left"), drawer="open"), S(("drawer", "table", "slider_left"), drawer="open")),
        ("place_in_drawer", S(("grasped", "table", "slider_left"), drawer="closed"), None),
        ("stack_block", S(("grasped", "table", "slider_left")), S(("stacked_top", "stacked_bottom", "slider_left"))),
        ("stack_block", S(("grasped", "table", "table")), None),  # two candidates: ambiguous
        ("stack_block", S(("grasped", "slider_right", "slider_left")), None),
        ("unstack_block", S(("stacked_top", "stacked_bottom", "slider_left")), S(("table", "table", "slider_left"))),
        ("unstack_block", S(), None),
        ("push_into_drawer", S(("table", "slider_right", "slider_left"), drawer="open"), S(("drawer", "slider_right", "slider_left"), drawer="open")),
        ("push_into_drawer", S(("table", "table", "slider_left"), drawer="open"), None),  # ambiguous
        ("push_into_drawer", S(("table", "slider_right", "slider_left"), drawer="closed"), None),
        ("move_slider_right", S(("grasped", "table", "slider_left"), slider="left"), None),  # hand full
        ("turn_on_led", S(("grasped", "table", "slider_left")), None),
    ],
)
def test_rules(task, state, expect):
    if expect is None:
        assert not C.can_apply(state, task)
        with pytest.raises(ValueError, match="not executable"):
            C.apply_task(state, task)
    else:
        assert C.can_apply(state, task)
        assert C.apply_task(state, task) == expect


def test_bad_states_and_tasks():
    with pytest.raises(ValueError, match="slider"):
        S(slider="middle")
    with pytest.raises(ValueError, match="grasped"):
        C.SymbolicState(0, 0, "right", "open", ("grasped", "table", "table"), 0)
    with pytest.raises(ValueError, match="blocks"):
        S(("table", "floor", "table"))
    with pytest.raises(ValueError, match="unknown task"):
        C.apply_task(S(), "open_door")


def test_generation_is_deterministic_and_seeded(chains_1000):
    assert len(chains_1000) == 1000
    assert C.generate_chains(1000, seed=0) == chains_1000
    other = C.generate_chains(1000, seed=1)
    assert other != chains_1000
    assert sum(a == b for a, b in zip(other, chains_1000)) < 50
    assert C.generate_chains(7, seed=3) == C.generate_chains(7, seed=3)
    assert C.generate_chains(16, seed=2) != C.generate_chains(16, seed=3)


@pytest.mark.parametrize("seed", [0, 7])
def test_generation_is_prefix_stable(seed, chains_1000):
    full = chains_1000 if seed == 0 else C.generate_chains(1000, seed=seed)
    c16, c32 = C.generate_chains(16, seed=seed), C.generate_chains(32, seed=seed)
    assert c16 == c32[:16] == full[:16]
    assert C.generate_chains(1, seed=seed) == full[:1]
    assert C.generate_chains(500, seed=seed) == full[:500]
    # chain i does not depend on the other options' defaults being passed explicitly
    assert C.generate_chains(16, seed, C.DEFAULT_CHAIN_LEN, True) == c16


def test_every_prefix_is_balanced(chains_1000):
    states = C.admissible_initial_states()
    s = len(states)
    assert s == 192 and set(states) == set(C.initial_states())
    counts = collections.Counter()
    for m, ch in enumerate(chains_1000, start=1):
        counts[ch.initial_state] += 1
        if m >= s:  # every prefix of length >= S covers every admissible state ...
            assert len(counts) == s
        # ... and any two states' counts differ by at most 1 in any prefix (exactly k each
        # after the first k*S chains)
        lo = min(counts.get(st, 0) for st in states)
        assert max(counts.values()) - lo <= 1
        if m % s == 0:
            assert set(counts.values()) == {m // s}


def test_generated_chains_are_valid():
    for seed in (0, 5):
        assert all(C.is_valid_chain(ch) for ch in C.generate_chains(200, seed=seed))
    short = C.generate_chains(50, seed=1, chain_len=3)
    assert all(len(ch.tasks) == 3 and C.is_valid_chain(ch) for ch in short)


def test_generation_errors():
    with pytest.raises(ValueError, match="1000"):
        C.generate_chains(1001, seed=0)
    with pytest.raises(ValueError, match="DEFAULT_NUM_CHAINS=1000"):
        C.generate_chains(10**9, seed=-1)  # the limit is checked first
    for bad in (0, -3, 2.5, 16.0, True, None, "16"):
        with pytest.raises(ValueError, match="num_chains"):
            C.generate_chains(bad, seed=0)
    for bad in (-1, 1.5, 2.0, None, "0", True, np.array([1, 2])):
        with pytest.raises(ValueError, match="seed"):
            C.generate_chains(4, seed=bad)
    for bad in (0, 12, 2.5):
        with pytest.raises(ValueError, match="chain_len"):
            C.generate_chains(4, seed=0, chain_len=bad)
    assert C.generate_chains(3, seed=np.int64(4)) == C.generate_chains(3, seed=4)


# sha256 of repr(generate_chains(40, seed=3)) computed with the stratified generator before the
# prefix-stable set replaced it; sample_stratified_chains must keep producing exactly that, since
# the demonstration dataset was generated with it (data_pipelines.generate.episode_plan).
_STRATIFIED_40_SEED_3_SHA256 = "9202e90019b483e5cd16b6ae23639f008a21f61e3f511745cc58132936b8588e"
_STRATIFIED_7_SEED_12345_SHA256 = "56abdbea80a8dd710bcccd420a421ac7711a95400a384b34f68ca3d132387c1f"


def test_stratified_sampler_reproduces_the_old_generator():
    sha = lambda chains: hashlib.sha256(repr(chains).encode()).hexdigest()
    assert sha(C.sample_stratified_chains(40, seed=3)) == _STRATIFIED_40_SEED_3_SHA256
    assert sha(C.sample_stratified_chains(7, seed=12345)) == _STRATIFIED_7_SEED_12345_SHA256
    # stratified, but not prefix-stable, and not limited to 1000
    big = C.sample_stratified_chains(1500, seed=0)
    assert set(collections.Counter(ch.initial_state for ch in big).values()) == {7, 8}
    assert all(C.is_valid_chain(ch) for ch in big[:100])
    assert C.sample_stratified_chains(16, seed=0) != C.sample_stratified_chains(32, seed=0)[:16]


def test_data_generator_uses_the_stratified_sampler():
    generate = pytest.importorskip("data_pipelines.generate")
    cfg = generate.get_config("tiny")  # seed 0: scene 0's train plan draws with seed 0
    specs = generate.episode_plan(cfg, 0, "train", 24)
    chains = C.sample_stratified_chains(24, seed=cfg.seed * 1000)
    assert [sp["tasks"] for sp in specs] == [list(ch.tasks[: len(sp["tasks"])]) for sp, ch in zip(specs, chains)]
    for sp, ch in zip(specs, chains):
        np.testing.assert_array_equal(sp["condition"]["block_location"], C.numeric_state(ch.initial_state)["block_location"])
    assert [sp["tasks"] for sp in specs] != [list(ch.tasks[: len(sp["tasks"])]) for sp, ch in zip(specs, C.generate_chains(24, seed=0))]


def test_chains_respect_the_protocol(chains_1000):
    for ch in chains_1000:
        assert isinstance(ch, C.Chain) and len(ch.tasks) == 5
        assert ch.initial_state in C.initial_states()
        cats = [TASK_CATEGORY[t] for t in ch.tasks]
        assert len(set(cats)) == 5
        states = C.simulate_chain(ch)  # raises unless every step has exactly one rule
        for t, before, after in zip(ch.tasks, states, states[1:]):
            assert len(C.applicable_rules(before, t)) == 1
            if t in LIFT_TASKS:
                assert after.grasped == 1
            if before.grasped:  # a lift is followed by a place or a stack
                assert t in ("place_in_slider", "place_in_drawer", "stack_block")
        assert C.is_valid_chain(ch)


def test_initial_states_balanced_and_all_tasks_used(chains_1000):
    per_state = collections.Counter(ch.initial_state for ch in chains_1000)
    assert len(per_state) == 192 and set(per_state.values()) == {5, 6}
    used = collections.Counter(t for ch in chains_1000 for t in ch.tasks)
    assert set(used) == set(TASK_NAMES)


def test_final_lift_option():
    chains = C.generate_chains(300, seed=0, allow_final_lift=False)
    assert all(ch.tasks[-1] not in LIFT_TASKS for ch in chains)
    assert all(C.is_valid_chain(ch, allow_final_lift=False) for ch in chains)
    assert any(ch.tasks[-1] in LIFT_TASKS for ch in C.generate_chains(300, seed=0))


def test_counts_match_brute_force():
    """The completion counts (which make sampling uniform) equal an exhaustive enumeration of
    distinct-task sequences checked with simulate_chain (CALVIN's check_sequence)."""
    for s in (C.initial_states()[0], C.initial_states()[137]):
        brute = sum(C.is_valid_chain(C.Chain(s, seq)) for seq in itertools.permutations(TASK_NAMES, 2))
        assert brute == C.num_valid_chains(s, chain_len=2)


def test_sampling_is_uniform_over_valid_sequences():
    s = C.initial_states()[5]
    n_valid = C.num_valid_chains(s, chain_len=2)
    rng = np.random.default_rng(0)
    draws = collections.Counter(C._sample_tasks(s, 2, True, rng) for _ in range(40 * n_valid))
    assert len(draws) == n_valid
    freq = np.array(list(draws.values())) / 40.0
    assert 0.4 < freq.min() and freq.max() < 1.8


def test_numeric_state():
    s = C.SymbolicState(1, 0, "left", "open", ("slider_right", "table", "slider_left"), 0)
    n = C.numeric_state(s)
    assert n["led"] == 1 and n["lightbulb"] == 0 and n["slider"] == 1 and n["drawer"] == 1
    assert n["slider_q"] == pytest.approx(layout.SLIDER_RANGE) and n["drawer_q"] == pytest.approx(layout.DRAWER_RANGE)
    np.testing.assert_array_equal(n["block_location"], [2, 0, 1])
    n = C.numeric_state(S(slider="right", drawer="closed"))
    assert n["slider_q"] == 0.0 and n["drawer_q"] == 0.0 and n["slider"] == 0 and n["drawer"] == 0
    with pytest.raises(ValueError, match="no physical start"):
        C.numeric_state(S(("grasped", "table", "slider_left")))
    batch = C.numeric_states(C.initial_states())
    assert batch["block_location"].shape == (192, 3) and batch["slider_q"].shape == (192,)
    assert set(np.unique(batch["block_location"])) == {0, 1, 2}


def test_chain_task_ids(chains_1000):
    ids = C.chain_task_ids(chains_1000[:10])
    assert ids.shape == (10, 5) and ids.dtype == np.int32
    assert [TASK_NAMES[i] for i in ids[3]] == list(chains_1000[3].tasks)


def test_chain_metrics():
    m = C.chain_metrics(np.array([0, 1, 2, 5, 5, 3, 0, 4]))
    np.testing.assert_allclose(m["sr"], [6 / 8, 5 / 8, 4 / 8, 3 / 8, 2 / 8])
    assert m["avg_len"] == pytest.approx(20 / 8)
    assert C.chain_metrics([5] * 4) == {"sr": [1.0] * 5, "avg_len": 5.0}
    assert C.chain_metrics([0, 0])["avg_len"] == 0.0
    for bad in ([], [6], [-1], [[1, 2]], [1.5]):
        with pytest.raises(ValueError):
            C.chain_metrics(bad)


# ------------------------------------------------------------------------------------ chain files
def test_chain_file_round_trip_and_cli(tmp_path):
    path = str(tmp_path / "chains.json")
    C.main(["--out", path, "--num_chains", "20", "--seed", "3"])
    assert C.load_chains(path) == C.generate_chains(20, seed=3)


def _doc(tmp_path, chains, edit=None):
    import json

    doc = C.chains_to_json(chains)
    if edit:
        edit(doc)
    path = tmp_path / "chains.json"
    path.write_text(json.dumps(doc))
    return str(path)


def test_chain_files_that_break_the_protocol_are_refused_with_the_chain_named(tmp_path):
    good = C.generate_chains(3, seed=0)
    first = good[0].tasks[0]

    def repeat_first_task(doc):  # a task twice: its category repeats (or it is not executable again)
        doc["chains"][1]["tasks"][1] = doc["chains"][1]["tasks"][0]

    def open_an_open_drawer(doc):
        doc["chains"][2]["initial_state"]["drawer"] = "open"
        rest = [t for t in doc["chains"][2]["tasks"] if TASK_CATEGORY[t] != TASK_CATEGORY["open_drawer"]]
        doc["chains"][2]["tasks"] = ["open_drawer"] + rest[:4]

    def unknown_task(doc):
        doc["chains"][0]["tasks"][0] = "juggle_blocks"

    def grasped_start(doc):
        doc["chains"][0]["initial_state"]["blocks"][0] = "grasped"

    for edit, match in ((repeat_first_task, "chain 1: "), (open_an_open_drawer, "chain 2: open_drawer is not executable"),
                        (unknown_task, "chain 0: unknown task 'juggle_blocks'"), (grasped_start, "chain 0: no physical start"),
                        (lambda d: d["chains"][1]["tasks"].pop(), "share one length"),
                        (lambda d: d.update(format="something else"), "not a chain file"),
                        (lambda d: d["chains"][0]["initial_state"].pop("slider"), r"chain 0: initial_state lacks \['slider'\]")):
        with pytest.raises(ValueError, match=match):
            C.load_chains(_doc(tmp_path, good, edit))
    assert C.load_chains(_doc(tmp_path, good)) == good and first
    (tmp_path / "broken.json").write_text('{"format": ')
    with pytest.raises(ValueError, match="not valid JSON"):
        C.load_chains(str(tmp_path / "broken.json"))
    with pytest.raises(ValueError, match="does not exist"):
        C.load_chains(str(tmp_path / "absent.json"))
    with pytest.raises(ValueError, match="no physical start"):
        C.save_chains(str(tmp_path / "x.json"), [C.Chain(S(blocks=("grasped", "table", "slider_left")), good[0].tasks)])
