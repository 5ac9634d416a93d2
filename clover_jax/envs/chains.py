"""CALVIN's long-horizon evaluation protocol, symbolically: start states, task rules, 5-task chains.

Pure Python/numpy, deterministic, no physics. The env turns a chain's `initial_state` into a
physical start via `numeric_state`, runs the chain's tasks one after another (360 control steps
each, the oracle in `tasks.py` ending a subtask on success, nothing reset in between) and reports
per chain how many tasks succeeded in a row; `chain_metrics` turns those counts into SR_1..SR_5
and the average length.

Symbolic state (`SymbolicState`):
    led, lightbulb  0/1
    slider          "right" / "left": where the sliding *door* is. scene_obs[0] near 0 = door at
                    the RIGHT, covering the right compartment (the left one is reachable);
                    near SLIDER_RANGE = door at the LEFT (the right compartment is reachable).
                    move_slider_left takes "right" -> "left" (joint increases, CALVIN's sign).
    drawer          "closed" / "open"
    blocks          (red, blue, pink) locations, each one of BLOCK_LOCATIONS:
                    table, slider_left, slider_right, drawer, grasped, stacked_top, stacked_bottom
    grasped         0/1 (1 iff some block is "grasped")

Rules (`RULES[task]`, each a precondition -> effect; every rule also needs grasped == 0 unless it
says otherwise). A task may be executed in a state iff *exactly one* of its rules applies
(CALVIN's `check_sequence`), which keeps the outcome of every step unambiguous:
    rotate_/push_{c}_block_*    c on table                        -> unchanged
    move_slider_left / right    slider right / left               -> slider left / right
    open_drawer / close_drawer  drawer closed / open              -> drawer open / closed
    lift_{c}_block_table        c on table                        -> c grasped, grasped 1
    lift_{c}_block_slider       c in the uncovered compartment    -> c grasped, grasped 1
                                (slider_left with slider right, slider_right with slider left)
    lift_{c}_block_drawer       c in drawer, drawer open          -> c grasped, grasped 1
    place_in_slider             c grasped (grasped 1), the uncovered compartment holds no
                                block                             -> c in it, grasped 0
    place_in_drawer             c grasped (grasped 1), drawer open -> c in drawer, grasped 0
    stack_block                 c grasped (grasped 1), d on table -> c stacked_top,
                                                                     d stacked_bottom, grasped 0
                                (two blocks on the table = two rules = not executable)
    unstack_block               c stacked_top on d stacked_bottom -> c, d on table
    turn_on/off_lightbulb       lightbulb 0 / 1                   -> lightbulb 1 / 0
    turn_on/off_led             led 0 / 1                         -> led 1 / 0
    push_into_drawer            c on table, the two others in the slider compartments,
                                drawer open                       -> c in drawer
Only a lift sets grasped = 1 and only place/stack need it, so a lift is always followed by a
place or a stack.

Deviation from CALVIN's rule table: CALVIN's place_in_slider maps door "right" -> block
"slider_right" (the compartment behind the door), contradicting its own lift_*_slider rules
(door "right" -> block reachable in "slider_left"). Here place_in_slider puts the block in the
uncovered compartment, consistently with lift, and requires that compartment to be empty.

Chains (`generate_chains`): chains of `chain_len` (5) tasks; every step executable (exactly one
rule), the tasks' categories pairwise distinct (hence the tasks too). Like CALVIN's fixed file of
1000 evaluation sequences, each seed defines ONE ordered set of DEFAULT_NUM_CHAINS (1000) chains
and `generate_chains(N, seed)` returns its first N (N <= 1000, else ValueError), so a 16-chain
run evaluates the first 16 chains of the 1000-chain run and runs of different sizes are
comparable chain by chain. Initial states: the 192 CALVIN start states that admit at least one
valid chain (all 192 do, S = 192), dealt round-robin in a fresh random permutation per round
(chain i starts from perm_r[i mod S], r = i // S, perm_r drawn from (seed, r)), so every prefix
is balanced: the first k*S chains use each state exactly k times and any prefix uses any two
states a number of times differing by at most 1 (the 1000 chains: 5 or 6 per state, CALVIN's
balanced split). Given its initial state, chain i's task sequence is drawn, from an rng seeded
by (seed, i) alone, *uniformly* among all valid task sequences from that state -- the same
distribution as CALVIN's rejection sampler (random 5 distinct tasks until `check_sequence`
passes), computed exactly by counting completions, so it is fast.

`sample_stratified_chains(N, seed)` is the earlier generator, kept byte-for-byte for the
demonstration data generator (its datasets must stay reproducible): N chains stratified over
the initial states (N // K or N // K + 1 each), drawn together and shuffled, hence NOT
prefix-stable (N = 16 and N = 32 share no chain in general), and with no limit on N.

A lift in the last position: CALVIN allows it (its sampler only constrains a task by the tasks
before it; a final lift is judged by the lift oracle when it happens and leaves the block in the
gripper, which nothing afterwards depends on). Kept by default for comparability with published
CALVIN numbers; `allow_final_lift=False` forbids it.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Iterable, Mapping, Sequence

import numpy as np

from clover_jax.envs import layout
from clover_jax.envs.tasks import LIFT_TASKS, TASK_CATEGORY, TASK_NAMES, task_index

BLOCK_LOCATIONS: tuple[str, ...] = (
    "table",
    "slider_left",
    "slider_right",
    "drawer",
    "grasped",
    "stacked_top",
    "stacked_bottom",
)
SLIDER_STATES = ("right", "left")
DRAWER_STATES = ("closed", "open")
INITIAL_BLOCK_LOCATIONS = ("table", "slider_right", "slider_left")
# block_location codes of numeric_state (3 = drawer never occurs in an initial state)
BLOCK_LOCATION_CODES: dict[str, int] = {"table": 0, "slider_left": 1, "slider_right": 2, "drawer": 3}
_COMPARTMENTS = ("slider_left", "slider_right")
_STATE_KEYS = ("led", "lightbulb", "slider", "drawer", "grasped") + tuple(layout.BLOCKS)

DEFAULT_NUM_CHAINS = 1000
DEFAULT_CHAIN_LEN = 5


# ---------------------------------------------------------------------------------------------
# State
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SymbolicState:
    """The symbolic scene state (see the module docstring). Immutable and hashable."""

    led: int
    lightbulb: int
    slider: str
    drawer: str
    blocks: tuple[str, str, str]  # locations of (red, blue, pink)
    grasped: int = 0

    def __post_init__(self):
        if self.led not in (0, 1) or self.lightbulb not in (0, 1) or self.grasped not in (0, 1):
            raise ValueError(f"led, lightbulb, grasped must be 0/1: {self}")
        if self.slider not in SLIDER_STATES:
            raise ValueError(f"slider must be one of {SLIDER_STATES}, got {self.slider!r}")
        if self.drawer not in DRAWER_STATES:
            raise ValueError(f"drawer must be one of {DRAWER_STATES}, got {self.drawer!r}")
        blocks = tuple(self.blocks)
        object.__setattr__(self, "blocks", blocks)
        if len(blocks) != len(layout.BLOCKS) or any(b not in BLOCK_LOCATIONS for b in blocks):
            raise ValueError(f"blocks must be 3 of {BLOCK_LOCATIONS}, got {blocks!r}")
        if self.grasped != (blocks.count("grasped") > 0) or blocks.count("grasped") > 1:
            raise ValueError(f"grasped={self.grasped} inconsistent with blocks {blocks}")

    def get(self, key: str):
        """Value of `key`: led, lightbulb, slider, drawer, grasped, or a block colour."""
        if key in layout.BLOCKS:
            return self.blocks[layout.BLOCKS.index(key)]
        if key in _STATE_KEYS:
            return getattr(self, key)
        raise KeyError(f"unknown state key {key!r}; valid: {_STATE_KEYS}")

    def updated(self, changes: Mapping[str, object]) -> "SymbolicState":
        """A copy with `changes` (keys as in `get`) applied."""
        blocks = list(self.blocks)
        fields = {}
        for k, v in changes.items():
            if k in layout.BLOCKS:
                blocks[layout.BLOCKS.index(k)] = v
            elif k in _STATE_KEYS:
                fields[k] = v
            else:
                raise KeyError(f"unknown state key {k!r}; valid: {_STATE_KEYS}")
        return dataclasses.replace(self, blocks=tuple(blocks), **fields)


@dataclasses.dataclass(frozen=True)
class Rule:
    """condition: ((key, allowed values), ...); effect: ((key, new value), ...)."""

    condition: tuple[tuple[str, frozenset], ...]
    effect: tuple[tuple[str, object], ...]

    def applies(self, state: SymbolicState) -> bool:
        return all(state.get(k) in allowed for k, allowed in self.condition)

    def apply(self, state: SymbolicState) -> SymbolicState:
        return state.updated(dict(self.effect))


@dataclasses.dataclass(frozen=True)
class Chain:
    """One evaluation chain: a symbolic start state and the task names, in order."""

    initial_state: SymbolicState
    tasks: tuple[str, ...]


def _rule(condition: Mapping[str, object], effect: Mapping[str, object]) -> Rule:
    cond = {"grasped": 0, **condition}
    c = tuple(
        (k, frozenset(v) if isinstance(v, (set, frozenset, list, tuple)) else frozenset([v]))
        for k, v in cond.items()
    )
    return Rule(condition=c, effect=tuple(effect.items()))


def _uncovered(slider: str) -> str:
    """The compartment reachable with the door at `slider`."""
    return "slider_left" if slider == "right" else "slider_right"


def _build_rules() -> dict[str, tuple[Rule, ...]]:
    r: dict[str, list[Rule]] = {n: [] for n in TASK_NAMES}
    blocks = layout.BLOCKS
    for c in blocks:
        others = [d for d in blocks if d != c]
        for kind, side in itertools.product(("rotate", "push"), ("right", "left")):
            r[f"{kind}_{c}_block_{side}"].append(_rule({c: "table"}, {}))
        r[f"lift_{c}_block_table"].append(_rule({c: "table"}, {c: "grasped", "grasped": 1}))
        for door in SLIDER_STATES:
            r[f"lift_{c}_block_slider"].append(
                _rule({c: _uncovered(door), "slider": door}, {c: "grasped", "grasped": 1})
            )
        r[f"lift_{c}_block_drawer"].append(_rule({c: "drawer", "drawer": "open"}, {c: "grasped", "grasped": 1}))
        for door in SLIDER_STATES:
            comp = _uncovered(door)
            not_there = set(BLOCK_LOCATIONS) - {comp}
            r["place_in_slider"].append(
                _rule(
                    {c: "grasped", "grasped": 1, "slider": door, **{d: not_there for d in others}},
                    {c: comp, "grasped": 0},
                )
            )
        r["place_in_drawer"].append(_rule({c: "grasped", "grasped": 1, "drawer": "open"}, {c: "drawer", "grasped": 0}))
        for d in others:
            r["stack_block"].append(
                _rule({c: "grasped", "grasped": 1, d: "table"}, {c: "stacked_top", d: "stacked_bottom", "grasped": 0})
            )
            r["unstack_block"].append(_rule({c: "stacked_top", d: "stacked_bottom"}, {c: "table", d: "table"}))
        r["push_into_drawer"].append(
            _rule({c: "table", "drawer": "open", **{d: _COMPARTMENTS for d in others}}, {c: "drawer"})
        )
    for light in ("lightbulb", "led"):
        r[f"turn_on_{light}"].append(_rule({light: 0}, {light: 1}))
        r[f"turn_off_{light}"].append(_rule({light: 1}, {light: 0}))
    r["move_slider_left"].append(_rule({"slider": "right"}, {"slider": "left"}))
    r["move_slider_right"].append(_rule({"slider": "left"}, {"slider": "right"}))
    r["open_drawer"].append(_rule({"drawer": "closed"}, {"drawer": "open"}))
    r["close_drawer"].append(_rule({"drawer": "open"}, {"drawer": "closed"}))
    assert all(r.values()), [n for n, v in r.items() if not v]
    return {n: tuple(v) for n, v in r.items()}


RULES: dict[str, tuple[Rule, ...]] = _build_rules()


# ---------------------------------------------------------------------------------------------
# Executing tasks symbolically
# ---------------------------------------------------------------------------------------------
def applicable_rules(state: SymbolicState, task: str) -> tuple[Rule, ...]:
    """The rules of `task` whose precondition holds in `state` (ValueError for unknown tasks)."""
    task_index(task)
    return tuple(rule for rule in RULES[task] if rule.applies(state))


def can_apply(state: SymbolicState, task: str) -> bool:
    """True iff exactly one rule of `task` applies in `state`."""
    return len(applicable_rules(state, task)) == 1


def apply_task(state: SymbolicState, task: str) -> SymbolicState:
    """The state after executing `task`; ValueError unless exactly one of its rules applies."""
    rules = applicable_rules(state, task)
    if len(rules) != 1:
        raise ValueError(f"{task} is not executable in {state}: {len(rules)} rules apply (need exactly 1)")
    return rules[0].apply(state)


def simulate_chain(chain: Chain) -> tuple[SymbolicState, ...]:
    """The symbolic states before/after each task, len(tasks) + 1 of them; ValueError if a task
    is not executable or two tasks share a category."""
    cats = [TASK_CATEGORY[TASK_NAMES[task_index(t)]] for t in chain.tasks]
    if len(set(cats)) != len(cats):
        raise ValueError(f"chain {chain.tasks} repeats a task category")
    states = [chain.initial_state]
    for t in chain.tasks:
        states.append(apply_task(states[-1], t))
    return tuple(states)


def is_valid_chain(chain: Chain, allow_final_lift: bool = True) -> bool:
    """True iff `simulate_chain` succeeds (and, if not allow_final_lift, it does not end on a lift)."""
    try:
        simulate_chain(chain)
    except ValueError:
        return False
    return allow_final_lift or not (chain.tasks and chain.tasks[-1] in LIFT_TASKS)


# ---------------------------------------------------------------------------------------------
# Initial states and chain generation
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def initial_states() -> tuple[SymbolicState, ...]:
    """CALVIN's 192 start states, in CALVIN's enumeration order (led, lightbulb, slider
    (right, left), drawer (closed, open), red, blue, pink in (table, slider_right, slider_left)):
    1-2 blocks on the table, at most one block per slider compartment, nothing grasped."""
    out = []
    for led, bulb, slider, drawer, *blocks in itertools.product(
        (0, 1), (0, 1), SLIDER_STATES, DRAWER_STATES, *[INITIAL_BLOCK_LOCATIONS] * 3
    ):
        if blocks.count("table") in (1, 2) and all(blocks.count(c) < 2 for c in _COMPARTMENTS):
            out.append(SymbolicState(led, bulb, slider, drawer, tuple(blocks), 0))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _successors(state: SymbolicState) -> tuple[tuple[str, int, SymbolicState], ...]:
    """(task, category, next state) for every task executable in `state`."""
    out = []
    for t in TASK_NAMES:
        rules = applicable_rules(state, t)
        if len(rules) == 1:
            out.append((t, TASK_CATEGORY[t], rules[0].apply(state)))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _num_completions(state: SymbolicState, used: frozenset, remaining: int, allow_final_lift: bool) -> int:
    """Number of valid task sequences of length `remaining` from `state` avoiding categories `used`."""
    if remaining == 0:
        return 1
    total = 0
    for t, cat, nxt in _successors(state):
        if cat in used or (remaining == 1 and not allow_final_lift and nxt.grasped):
            continue
        total += _num_completions(nxt, used | {cat}, remaining - 1, allow_final_lift)
    return total


def num_valid_chains(
    state: SymbolicState, chain_len: int = DEFAULT_CHAIN_LEN, allow_final_lift: bool = True
) -> int:
    """Number of distinct valid task sequences of length `chain_len` from `state`."""
    return _num_completions(state, frozenset(), int(chain_len), bool(allow_final_lift))


def _sample_tasks(
    state: SymbolicState, chain_len: int, allow_final_lift: bool, rng: np.random.Generator
) -> tuple[str, ...]:
    """One task sequence drawn uniformly among the valid ones from `state`."""
    used: frozenset = frozenset()
    tasks = []
    for step in range(chain_len):
        remaining = chain_len - step - 1
        options, weights = [], []
        for t, cat, nxt in _successors(state):
            if cat in used or (remaining == 0 and not allow_final_lift and nxt.grasped):
                continue
            w = _num_completions(nxt, used | {cat}, remaining, allow_final_lift)
            if w:
                options.append((t, cat, nxt))
                weights.append(w)
        if not options:
            raise ValueError(f"no valid chain of length {chain_len} from {state}")
        r = int(rng.integers(sum(weights)))
        k = int(np.searchsorted(np.cumsum(weights), r, side="right"))
        t, cat, state = options[k]
        used = used | {cat}
        tasks.append(t)
    return tuple(tasks)


def _check_chain_len(chain_len) -> int:
    max_len = len(set(TASK_CATEGORY.values()))
    if isinstance(chain_len, (bool, np.bool_)) or not isinstance(chain_len, (int, np.integer)) or not 1 <= chain_len <= max_len:
        raise ValueError(f"chain_len must be in [1, {max_len}], got {chain_len}")
    return int(chain_len)


def admissible_initial_states(
    chain_len: int = DEFAULT_CHAIN_LEN, allow_final_lift: bool = True
) -> tuple[SymbolicState, ...]:
    """The states of `initial_states()` (in that order) from which at least one valid chain of
    `chain_len` tasks exists: all 192 for the default length."""
    return tuple(s for s in initial_states() if num_valid_chains(s, chain_len, allow_final_lift) > 0)


# Stream tags of the prefix-stable chain set (see generate_chains): the entropy of the per-round
# permutation is (seed, _PERMUTATION_STREAM, round), of chain i's task sequence (seed, _TASK_STREAM, i).
_PERMUTATION_STREAM = 0
_TASK_STREAM = 1


def generate_chains(
    num_chains: int = DEFAULT_NUM_CHAINS,
    seed: int = 0,
    chain_len: int = DEFAULT_CHAIN_LEN,
    allow_final_lift: bool = True,
) -> tuple[Chain, ...]:
    """The first `num_chains` chains of the fixed evaluation set of DEFAULT_NUM_CHAINS (1000)
    chains of `seed` (see the module docstring): prefix-stable, so
    generate_chains(16, s) == generate_chains(1000, s)[:16].

    Chain i starts from perm_r[i mod S], S the number of admissible initial states
    (`admissible_initial_states`, 192 by default), r = i // S, perm_r a random permutation of
    them drawn for (seed, r) alone; so every prefix is balanced (the first k*S chains use each
    state exactly k times, any prefix uses any two states a number of times differing by at most
    1). Chain i's tasks are drawn uniformly among the valid sequences from its initial state with
    an rng seeded by (seed, i) alone. The set depends on (seed, chain_len, allow_final_lift).

    ValueError, before anything is computed, for num_chains not an int in [1, 1000] (CALVIN's
    fixed 1000 sequences; for more, or for the data generator's stratified draw, see
    `sample_stratified_chains`) or a seed that is not a non-negative int.
    """
    if isinstance(num_chains, (bool, np.bool_)) or not isinstance(num_chains, (int, np.integer)) or num_chains < 1:
        raise ValueError(f"num_chains must be a positive int, got {num_chains!r}")
    if num_chains > DEFAULT_NUM_CHAINS:
        raise ValueError(
            f"num_chains={num_chains} exceeds the fixed chain set of DEFAULT_NUM_CHAINS="
            f"{DEFAULT_NUM_CHAINS} chains per seed; evaluate at most {DEFAULT_NUM_CHAINS} chains "
            f"(sample_stratified_chains has no limit)"
        )
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    chain_len = _check_chain_len(chain_len)
    num_chains, seed, allow_final_lift = int(num_chains), int(seed), bool(allow_final_lift)
    states = admissible_initial_states(chain_len, allow_final_lift)
    if not states:
        raise ValueError(f"no initial state admits a chain of length {chain_len}")
    s = len(states)
    perms = [
        np.random.default_rng([seed, _PERMUTATION_STREAM, r]).permutation(s)
        for r in range(-(-num_chains // s))
    ]
    chains = []
    for i in range(num_chains):
        state = states[int(perms[i // s][i % s])]
        rng = np.random.default_rng([seed, _TASK_STREAM, i])
        chains.append(Chain(state, _sample_tasks(state, chain_len, allow_final_lift, rng)))
    return tuple(chains)


def sample_stratified_chains(
    num_chains: int,
    seed: int = 0,
    chain_len: int = DEFAULT_CHAIN_LEN,
    allow_final_lift: bool = True,
) -> tuple[Chain, ...]:
    """`num_chains` chains stratified over the admissible initial states, deterministic in `seed`:
    the chain generator before the prefix-stable set, kept unchanged (byte-for-byte the same
    output) for the demonstration data generator (`data_pipelines.generate.episode_plan`), whose
    datasets must stay reproducible. NOT prefix-stable (a different `num_chains` gives different
    chains); use `generate_chains` for evaluation.

    Each admissible state gets num_chains // K or num_chains // K + 1 chains (which states get
    the extra chain is drawn from the seed), the task sequences are drawn from the same rng, then
    the chain order is shuffled. No upper limit on `num_chains`.
    """
    if int(num_chains) != num_chains or num_chains < 1:
        raise ValueError(f"num_chains must be a positive int, got {num_chains!r}")
    if not 1 <= chain_len <= len(set(TASK_CATEGORY.values())):
        raise ValueError(f"chain_len must be in [1, {len(set(TASK_CATEGORY.values()))}], got {chain_len}")
    num_chains, chain_len = int(num_chains), int(chain_len)
    rng = np.random.default_rng(seed)
    states = [s for s in initial_states() if num_valid_chains(s, chain_len, allow_final_lift) > 0]
    if not states:
        raise ValueError(f"no initial state admits a chain of length {chain_len}")
    base, extra = divmod(num_chains, len(states))
    counts = np.full(len(states), base, dtype=np.int64)
    counts[rng.choice(len(states), size=extra, replace=False)] += 1
    chains = [
        Chain(s, _sample_tasks(s, chain_len, allow_final_lift, rng))
        for s, n in zip(states, counts)
        for _ in range(n)
    ]
    return tuple(chains[i] for i in rng.permutation(len(chains)))


# ---------------------------------------------------------------------------------------------
# Interfaces to the env and the metrics
# ---------------------------------------------------------------------------------------------
def numeric_state(state: SymbolicState) -> dict:
    """What the env needs to build a physical start from `state`:

        led, lightbulb  int 0/1
        slider          int: 0 door right, 1 door left
        drawer          int: 0 closed, 1 open
        slider_q        float: 0.0 (door right) or SLIDER_RANGE (door left), the joint target
        drawer_q        float: 0.0 (closed) or DRAWER_RANGE (open), the joint target
        block_location  int32 [3] (red, blue, pink): 0 table, 1 slider_left, 2 slider_right,
                        3 drawer (never in an initial state)

    The keys are a superset of what `env.InitialCondition.from_numeric` reads (led, lightbulb,
    slider, drawer, block_location; its LOC_* codes equal these). ValueError for states the env
    cannot start from (a block grasped or stacked).
    """
    bad = [b for b in state.blocks if b not in BLOCK_LOCATION_CODES]
    if bad or state.grasped:
        raise ValueError(f"no physical start for {state}: blocks must be in {tuple(BLOCK_LOCATION_CODES)}")
    return {
        "led": int(state.led),
        "lightbulb": int(state.lightbulb),
        "slider": int(state.slider == "left"),
        "drawer": int(state.drawer == "open"),
        "slider_q": float(layout.SLIDER_RANGE if state.slider == "left" else 0.0),
        "drawer_q": float(layout.DRAWER_RANGE if state.drawer == "open" else 0.0),
        "block_location": np.array([BLOCK_LOCATION_CODES[b] for b in state.blocks], dtype=np.int32),
    }


def numeric_states(states: Iterable[SymbolicState]) -> dict:
    """`numeric_state` of many states, stacked: led/lightbulb/slider/drawer int32 [N],
    slider_q/drawer_q float32 [N], block_location int32 [N, 3] (e.g. for a vmapped env reset)."""
    rows = [numeric_state(s) for s in states]
    if not rows:
        raise ValueError("numeric_states needs at least one state")
    dtypes = {"led": np.int32, "lightbulb": np.int32, "slider": np.int32, "drawer": np.int32,
              "slider_q": np.float32, "drawer_q": np.float32, "block_location": np.int32}
    return {k: np.stack([np.asarray(r[k]) for r in rows]).astype(dt) for k, dt in dtypes.items()}


def chain_task_ids(chains: Sequence[Chain]) -> np.ndarray:
    """int32 [N, chain_len]: the chains' tasks as indices into TASK_NAMES."""
    lens = {len(c.tasks) for c in chains}
    if len(lens) != 1:
        raise ValueError(f"chains must share one length, got lengths {sorted(lens)}")
    return np.array([[task_index(t) for t in c.tasks] for c in chains], dtype=np.int32)


def chain_metrics(num_successes, chain_len: int = DEFAULT_CHAIN_LEN) -> dict:
    """CALVIN's metrics from per-chain success counts.

    `num_successes`: int [N], the number of consecutive successful subtasks from a chain's start
    (a chain stops at its first failure), each in [0, chain_len].
    Returns {"sr": [SR_1, ..., SR_chain_len] (floats), "avg_len": float} where SR_i is the
    fraction of chains with at least i successes and avg_len = sum_i SR_i (the mean count).
    """
    n = np.asarray(num_successes)
    if n.ndim != 1 or n.size == 0:
        raise ValueError(f"num_successes must be a non-empty 1-D array, got shape {n.shape}")
    if not np.issubdtype(n.dtype, np.integer):
        if not np.all(np.isfinite(n)) or np.any(n != np.round(n)):
            raise ValueError("num_successes must hold integers")
        n = n.astype(np.int64)
    if n.min() < 0 or n.max() > chain_len:
        raise ValueError(f"num_successes must lie in [0, {chain_len}], got range [{n.min()}, {n.max()}]")
    sr = [float(np.mean(n >= i)) for i in range(1, chain_len + 1)]
    return {"sr": sr, "avg_len": float(sum(sr))}


# ---------------------------------------------------------------------------------------------
# Chain files (a fixed evaluation set on disk, as CALVIN's file of 1000 sequences)
# ---------------------------------------------------------------------------------------------
CHAIN_FILE_FORMAT = "clover-jax chains v1"
_STATE_FIELDS = ("led", "lightbulb", "slider", "drawer", "blocks")


def chains_to_json(chains: Sequence[Chain], source: str = "") -> dict:
    """The JSON document of a chain file: {"format", "source", "chain_len", "chains": [{"initial_state":
    {led, lightbulb, slider, drawer, blocks: [red, blue, pink]}, "tasks": [...]}, ...]}."""
    chains = list(chains)
    if not chains:
        raise ValueError("a chain file needs at least one chain")
    chain_task_ids(chains)  # one length, known tasks
    rows = [{"initial_state": {"led": c.initial_state.led, "lightbulb": c.initial_state.lightbulb,
                               "slider": c.initial_state.slider, "drawer": c.initial_state.drawer,
                               "blocks": list(c.initial_state.blocks)},
             "tasks": list(c.tasks)} for c in chains]
    return {"format": CHAIN_FILE_FORMAT, "source": source, "chain_len": len(chains[0].tasks), "chains": rows}


def save_chains(path: str, chains: Sequence[Chain], source: str = "") -> None:
    """Write `chains` as a chain file (see chains_to_json); every chain is checked first."""
    import json
    import os

    for i, c in enumerate(chains):
        _check_file_chain(c, f"chain {i}")
    doc = chains_to_json(chains, source)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, path)


def _check_file_chain(chain: Chain, where: str) -> None:
    """ValueError naming `where` if the env cannot start `chain` or a task's precondition fails."""
    try:
        numeric_state(chain.initial_state)
        simulate_chain(chain)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def chains_from_json(doc, where: str = "chain file") -> tuple[Chain, ...]:
    """Parse and check a chain file's document: every start state must be one the env can build
    (nothing grasped or stacked), every task known and executable in turn (exactly one of its rules
    applies, categories pairwise distinct), all chains of one length. ValueError naming the chain
    and the reason otherwise."""
    if not isinstance(doc, dict) or doc.get("format") != CHAIN_FILE_FORMAT or not isinstance(doc.get("chains"), list):
        raise ValueError(f"{where}: not a chain file (expected a JSON object with format {CHAIN_FILE_FORMAT!r} "
                         "and a list 'chains')")
    if not doc["chains"]:
        raise ValueError(f"{where}: holds no chains")
    out = []
    for i, row in enumerate(doc["chains"]):
        at = f"{where}: chain {i}"
        if not isinstance(row, dict) or not isinstance(row.get("initial_state"), dict) or not isinstance(row.get("tasks"), list):
            raise ValueError(f"{at}: needs an object 'initial_state' and a list 'tasks'")
        s = row["initial_state"]
        missing = [k for k in _STATE_FIELDS if k not in s]
        if missing:
            raise ValueError(f"{at}: initial_state lacks {missing}")
        blocks = s["blocks"]
        try:
            state = SymbolicState(led=s["led"], lightbulb=s["lightbulb"], slider=s["slider"], drawer=s["drawer"],
                                  blocks=tuple(blocks) if isinstance(blocks, list) else blocks,
                                  grasped=int(isinstance(blocks, list) and "grasped" in blocks))
            for t in row["tasks"]:
                task_index(t)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{at}: {e}") from None
        chain = Chain(state, tuple(row["tasks"]))
        _check_file_chain(chain, at)
        out.append(chain)
    lens = sorted({len(c.tasks) for c in out})
    if len(lens) != 1:
        raise ValueError(f"{where}: chains must share one length, got lengths {lens}")
    _check_chain_len(lens[0])
    if "chain_len" in doc and doc["chain_len"] != lens[0]:
        raise ValueError(f"{where}: says chain_len {doc['chain_len']} but its chains have {lens[0]} tasks")
    return tuple(out)


def load_chains(path: str) -> tuple[Chain, ...]:
    """The chains of a chain file written by save_chains (or by hand), checked by chains_from_json."""
    import json

    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"chain file {path!r} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"chain file {path!r} is not valid JSON: {e}") from None
    return chains_from_json(doc, f"chain file {path!r}")


def main(argv=None) -> None:
    """python -m clover_jax.envs.chains --out chains.json [--num_chains 1000] [--seed 0]: write the
    seed's fixed chain set (generate_chains) as a chain file, to edit or to pin an evaluation to."""
    import argparse

    p = argparse.ArgumentParser(description=main.__doc__.split(":")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--num_chains", type=int, default=DEFAULT_NUM_CHAINS)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    chains = generate_chains(a.num_chains, seed=a.seed)
    save_chains(a.out, chains, source=f"generate_chains({a.num_chains}, seed={a.seed})")
    print(f"wrote {len(chains)} chains to {a.out}")


if __name__ == "__main__":
    main()
