"""The evaluated methods, each one name, as settings of the same two controllers.

  clover         diffusion planner + IDM + Algorithm 1 (D_S, D_R, no timeout)
  clover_oracle  the same with the oracle planner (perfect sub-goals)
  open_loop      sub-goal index advances every dt steps, a new plan when the plan is used up;
                 no D_S, no D_R (paper section 4.3; one row per dt in control.open_loop_dt)
  no_replan      Algorithm 1 with D_R off
  timeout        Algorithm 1 plus the official release's rule: advance after `timeout` steps on
                 one sub-goal
  bc             the behaviour-cloning policy with the instruction, no planner

Every method but `bc` is a FeedbackController whose D_S / D_R / timeout are per-episode arrays
of its loop state, so all rows that share a planner run as one batch of (chain, method) pairs
through one compiled rollout (`expand_methods` -> `MethodRow`s; `row_settings` -> the arrays).
The ablations (open_loop, no_replan, timeout) use `control.ablation_planner`. The reach-test
switches control.reach_query / control.d_s_relative / control.advance_on_pass / control.min_dwell /
control.gripper_settle / control.timeout_replans / control.stall_window, control.stall_eps (`reach_settings`; clover_jax.control.closed_loop; off by default, beyond
the paper) apply to every row that uses D_S.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from clover_jax.control.closed_loop import (check_gripper_settle, check_min_dwell, check_reach_combination,
                                           check_stall, reach_query_code, STALL_EPS)

METHODS = ("clover", "clover_oracle", "open_loop", "no_replan", "timeout", "bc")
PLANNERS = ("oracle", "diffusion", "retrieval")


@dataclasses.dataclass(frozen=True)
class MethodRow:
    """One evaluated row: `label` (report key, e.g. "open_loop_dt5"), `method` (one of METHODS),
    `planner` ("oracle" | "diffusion" | None for bc) and the controller settings."""

    label: str
    method: str
    planner: str | None
    d_s: float = 0.0
    d_r: float = math.inf
    timeout: int = 0
    reach_query: str = "cur"
    d_s_relative: bool = False
    advance_on_pass: bool = False
    min_dwell: int = 1
    timeout_replans: bool = False
    gripper_settle: int = 0
    stall_window: int = 0
    stall_eps: float = STALL_EPS


def check_threshold(name: str, v) -> float:
    v = float(v)
    if math.isnan(v) or v < 0:
        raise ValueError(f"{name} must be a non-negative number (inf: off), got {v}")
    return v


def parse_methods(text: str) -> list[str]:
    """'a,b' -> ['a', 'b']; unknown or repeated names are a ValueError listing the valid ones."""
    names = [m.strip() for m in str(text).split(",") if m.strip()]
    if not names:
        raise ValueError(f"no method given; valid methods: {', '.join(METHODS)}")
    bad = [m for m in names if m not in METHODS]
    if bad:
        raise ValueError(f"unknown method(s) {bad}; valid methods: {', '.join(METHODS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"method listed twice in {names}")
    return names


def reach_settings(control) -> dict:
    """The reach-test switches of the `control` config section as MethodRow fields
    (reach_query, d_s_relative, advance_on_pass, min_dwell, gripper_settle, timeout_replans, stall_window,
    stall_eps); bad values are a ValueError."""
    stall_window, stall_eps = check_stall(control.stall_window, control.stall_eps)
    reach = dict(reach_query=str(control.reach_query), d_s_relative=bool(control.d_s_relative),
                 advance_on_pass=bool(control.advance_on_pass), min_dwell=check_min_dwell(control.min_dwell),
                 timeout_replans=bool(control.timeout_replans),
                 gripper_settle=check_gripper_settle(control.gripper_settle),
                 stall_window=stall_window, stall_eps=stall_eps)
    reach_query_code(reach["reach_query"])
    for switch in ("d_s_relative", "advance_on_pass"):
        check_reach_combination(reach["reach_query"], switch, reach[switch])
    return reach


def describe_reach(control: dict) -> str:
    """One line naming a non-default reach test of a report's `control` config ("" for the paper's)."""
    parts = []
    if control.get("reach_query", "cur") != "cur":
        parts.append(f"reach query `{control['reach_query']}`")
    if control.get("d_s_relative"):
        parts.append("D_S relative to each sub-goal's step")
    if control.get("advance_on_pass"):
        parts.append("advance once nearer the next sub-goal")
    if control.get("min_dwell", 1) > 1:
        parts.append(f"minimum dwell {control['min_dwell']} steps")
    if control.get("timeout_replans"):
        parts.append("a sub-goal unreached at the timeout is replanned, not skipped")
    if control.get("stall_window", 0) > 0:
        parts.append(f"a sub-goal whose D set no new minimum (by > {control['stall_eps']}) for "
                     f"{control['stall_window']} steps is given up as at the timeout")
    if control.get("gripper_settle", 0) > 0:
        parts.append(f"no reach test within {control['gripper_settle']} steps of a gripper command change")
    if 0 < control.get("plan_horizon", 0) < control.get("num_subgoals", 0):
        parts.append(f"a new plan after the first {control['plan_horizon']} of every plan's "
                     f"{control['num_subgoals']} sub-goals (receding horizon)")
    return "Reach test (beyond the paper): " + ", ".join(parts) if parts else ""


def expand_methods(names: list[str], control) -> list[MethodRow]:
    """The rows for method `names` under the `control` config section (see
    clover_jax.configs.evaluation); bad thresholds / intervals are a ValueError."""
    d_s = check_threshold("control.d_s", control.d_s)
    d_r = check_threshold("control.d_r", control.d_r)
    ablation = str(control.ablation_planner)
    if ablation not in PLANNERS:
        raise ValueError(f"control.ablation_planner must be one of {PLANNERS}, got {ablation!r}")
    timeout = int(control.timeout)
    if timeout < 1:
        raise ValueError(f"control.timeout must be >= 1 (the timeout method's steps per sub-goal), got {timeout}")
    dts = [int(x) for x in np.atleast_1d(control.open_loop_dt)]
    if not dts or min(dts) < 1:
        raise ValueError(f"control.open_loop_dt must hold intervals >= 1, got {tuple(control.open_loop_dt)}")
    reach = reach_settings(control)
    rows = []
    for m in parse_methods(",".join(names)):
        if m == "clover":
            rows.append(MethodRow(m, m, "diffusion", d_s, d_r, 0, **reach))
        elif m == "clover_oracle":
            rows.append(MethodRow(m, m, "oracle", d_s, d_r, 0, **reach))
        elif m == "open_loop":
            rows += [MethodRow(f"open_loop_dt{dt}", m, ablation, 0.0, math.inf, dt) for dt in dts]
        elif m == "no_replan":
            rows.append(MethodRow(m, m, ablation, d_s, math.inf, 0, **reach))
        elif m == "timeout":
            rows.append(MethodRow(m, m, ablation, d_s, d_r, timeout, **reach))
        else:
            rows.append(MethodRow(m, m, None))
    for r in rows:
        if r.reach_query == "tool" and r.planner == "diffusion":
            raise ValueError(f"method {r.label!r} plans with the diffusion planner, but control.reach_query "
                             "'tool' needs the oracle planner's tool states")
    return rows


def row_settings(rows: list[MethodRow], num_chains: int) -> dict[str, np.ndarray]:
    """Per-episode controller settings for chains x rows laid out row-major (row r's chains are
    episodes r*N .. r*N+N-1): {"d_s", "d_r": float32 [R*N], "timeout": int32 [R*N],
    "reach_mode": int32 [R*N] (closed_loop.reach_query_code), "d_s_relative", "advance_on_pass",
    "timeout_replans": bool [R*N], "min_dwell", "gripper_settle", "stall_window": int32 [R*N],
    "stall_eps": float32 [R*N]} (FeedbackController.init's
    arguments)."""
    rep = lambda v, dt: np.repeat(np.asarray(v, dt), num_chains)
    return {"d_s": rep([r.d_s for r in rows], np.float32), "d_r": rep([r.d_r for r in rows], np.float32),
            "timeout": rep([r.timeout for r in rows], np.int32),
            "reach_mode": rep([reach_query_code(r.reach_query) for r in rows], np.int32),
            "d_s_relative": rep([r.d_s_relative for r in rows], bool),
            "advance_on_pass": rep([r.advance_on_pass for r in rows], bool),
            "timeout_replans": rep([r.timeout_replans for r in rows], bool),
            "min_dwell": rep([r.min_dwell for r in rows], np.int32),
            "gripper_settle": rep([r.gripper_settle for r in rows], np.int32),
            "stall_window": rep([r.stall_window for r in rows], np.int32),
            "stall_eps": rep([r.stall_eps for r in rows], np.float32)}
