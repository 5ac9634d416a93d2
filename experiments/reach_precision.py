"""How close the IDM brings the arm to one fixed sub-goal: the precision the closed loop can reach.

    python -m experiments.reach_precision --chains 32 --gains 1,1.5,2 --out docs/results/reach_precision_D32.json

For each of N scene-D chain starts (the chain's first subtask) the scripted expert acts for `lead`
steps (state S, mid-task), then `ahead` steps more; the frame it ends on is the goal O_g and its
tool position p_g is where the goal shows the arm. From S the IDM then acts for `steps` steps
towards the fixed O_g (no planner, no reach test), its 6-D arm output multiplied by each of
`gains` (a probe of undershoot: the expert's commands lead the tool, which keeps moving a few
centimetres after a command stops, so demonstrations pair "goal still a few cm away" with
near-zero actions). Printed per gain: the tool's distance to p_g at the start and after 5 / 10 /
all steps, its minimum over the run, and the share of episodes ending within 1 / 2 cm. The expert
itself is at p_g after `ahead` steps by construction. Also printed: the expert's tracking lag in
the same rollouts (distance between its commanded target and the tool), and how well the
controller's reach-test distance D(e_cur(now), e_goal(O_g)) follows the tool's true distance to
p_g over the visited states (Spearman; median D within 1 cm, 1-2 cm, beyond 3 cm; how often
D < D_S = 0.02 there). The tool distance is positional only; rotation is not scored.
Both parts act in the action space the IDM's demonstrations recorded; `--action_frame target|tool`
steps the IDM's part in an env of the other frame instead (a diagnostic; clover_jax.envs.env,
EnvConfig.action_frame).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.configs import defaults


def run(chains: int = 32, chain_seed: int = 0, lead: int = 20, ahead: int = 5, steps: int = 20,
        gains=(1.0,), idm_ckpt: str = defaults.IDM_CHECKPOINT, scene_name: str = "D",
        action_frame: str = "", attribute: bool = False) -> dict:
    """Load the IDM checkpoint, build the scene's env at its image size, and `measure`."""
    from clover_jax.control.closed_loop import controller_from_checkpoint, env_config_from_checkpoint
    from clover_jax.envs import chains as chains_lib
    from clover_jax.envs.env import PlayTableEnv

    check_settings(chains, lead, ahead, steps, gains)
    data_cfg = env_config_from_checkpoint(idm_ckpt, "idm_ckpt")
    env = PlayTableEnv(scene_name, data_cfg)
    action_frame = action_frame or data_cfg.action_frame
    idm_env = None if action_frame == data_cfg.action_frame else PlayTableEnv(
        scene_name, dataclasses.replace(data_cfg, action_frame=action_frame))
    ctrl = controller_from_checkpoint(idm_ckpt, planner=None, num_subgoals=1)
    out = measure(env, ctrl, chains_lib.generate_chains(int(chains), seed=int(chain_seed)), chain_seed=chain_seed,
                  lead=lead, ahead=ahead, steps=steps, gains=gains, idm_env=idm_env,
                  attribute=attribute)
    return {**out, "scene": scene_name, "idm_ckpt": os.path.abspath(idm_ckpt), "idm_action_frame": action_frame}


def check_settings(chains, lead, ahead, steps, gains) -> None:
    gains = [float(g) for g in gains]
    if not gains or min(gains) <= 0 or not all(np.isfinite(gains)):
        raise ValueError(f"gains must be positive numbers, got {gains}")
    for name, v in (("chains", chains), ("lead", lead), ("ahead", ahead), ("steps", steps)):
        if int(v) < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")


def measure(env, ctrl, chain_list: list, *, chain_seed: int = 0, lead: int = 20, ahead: int = 5, steps: int = 20,
            gains=(1.0,), idm_env=None, attribute: bool = False) -> dict:
    """The measurement of the module docstring for `env` (with a camera at the IDM's image size) and
    `ctrl` (a FeedbackController: its policy, parameters and depth normalisation; no planner used).
    idm_env: the env (same scene and camera, e.g. another EnvConfig.action_frame) that steps the
    IDM's part; default `env` (the expert's part always runs in `env`, as the demonstrations did).
    attribute: also take the final D apart (`attribute_final_distance`), per gain under
    "final_D_attribution"."""
    from clover_jax.envs import chains as chains_lib
    from clover_jax.envs import layout
    from clover_jax.envs.env import InitialCondition
    from clover_jax.envs.experts import ScriptedExpert
    from clover_jax.envs.rollout import rollout_subtask
    from clover_jax.envs.rotations import wrap_angle
    from experiments.embedding_distance import spearman

    check_settings(len(chain_list), lead, ahead, steps, gains)
    if ctrl.policy.motion_offset:
        raise ValueError("reach_precision runs the IDM without its embedding history; an IDM with "
                         f"model.motion_offset = {ctrl.policy.motion_offset} needs one (not supported here)")
    gains = [float(g) for g in gains]
    expert = ScriptedExpert(env)
    params = ctrl.params["policy"]
    task_ids = jnp.asarray(chains_lib.chain_task_ids(chain_list)[:, 0])
    conds = [InitialCondition.from_numeric(chains_lib.numeric_state(c.initial_state)) for c in chain_list]
    cond = jax.tree.map(lambda *x: jnp.stack(x), *conds)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(chain_seed), i))(jnp.arange(len(conds)))
    tcp_of = lambda st: st.obs["robot_obs"][:, layout.TCP_POS]
    yaw_of = lambda st: st.obs["robot_obs"][:, layout.TCP_EULER][:, 2]
    width_of = lambda st: st.obs["robot_obs"][:, layout.GRIPPER_WIDTH]

    @jax.jit
    def expert_part(keys, cond, task_ids):
        st = jax.vmap(env.reset)(keys, cond)
        lag = lambda before, action, after, run, cs: jnp.linalg.norm(after.info["target_pos"] - tcp_of(after), axis=-1)
        res, lags = rollout_subtask(env, expert, task_ids, st, budget=lead, loop="scan", record=lag)
        goal = rollout_subtask(env, expert, task_ids, res.final, budget=ahead).final
        return res.final, goal, lags

    start, goal, lags = expert_part(keys, cond, task_ids)
    n, r = len(conds), len(gains)
    tile = lambda x: jnp.concatenate([x] * r, axis=0)
    start_b = jax.tree.map(tile, start)
    goal_b = jax.tree.map(tile, goal)
    gain_b = jnp.repeat(jnp.asarray(gains, jnp.float32), n)

    @jax.jit
    def idm_part(start_b, goal_b, gain_b):
        e_goal = ctrl.embed(params, goal_b.obs["rgb"], goal_b.obs["depth"], "goal")
        p_goal = tcp_of(goal_b)
        step = jax.vmap((idm_env or env).step)
        off_goal = lambda st: (jnp.abs(wrap_angle(yaw_of(st) - yaw_of(goal_b))), jnp.abs(width_of(st) - width_of(goal_b)),
                               ctrl.policy.distance(ctrl.embed(params, st.obs["rgb"], st.obs["depth"], "cur"), e_goal))

        def body(st, _):
            e_cur = ctrl.embed(params, st.obs["rgb"], st.obs["depth"], "cur")
            before = (jnp.linalg.norm(tcp_of(st) - p_goal, axis=-1), ctrl.policy.distance(e_cur, e_goal))
            a = ctrl.policy.predict_action_from_embeddings(params, e_cur, e_goal, ctrl.gripper_close_threshold)
            a = jnp.concatenate([jnp.clip(a[:, :6] * gain_b[:, None], -1.0, 1.0), a[:, 6:]], axis=-1)
            st = step(st, a)
            return st, (jnp.linalg.norm(tcp_of(st) - p_goal, axis=-1), before)

        final, (dist, before) = jax.lax.scan(body, start_b, None, length=steps)
        # [B], [steps, B], 2 x [steps, B], 3 x [B] (yaw error, finger-width difference, D at the end), final states
        return jnp.linalg.norm(tcp_of(start_b) - p_goal, axis=-1), dist, before, off_goal(final), final

    d0, dist, (tool_before, emb_before), (yaw_end, width_end, d_end), final = idm_part(start_b, goal_b, gain_b)
    d0, dist, tool_before, emb_before, yaw_end, width_end, d_end = jax.device_get(
        (d0, dist, tool_before, emb_before, yaw_end, width_end, d_end))
    attribution = attribute_final_distance(env, ctrl, final, goal_b) if attribute else None
    lags = np.asarray(jax.device_get(lags))
    out = {"chains": n, "chain_seed": chain_seed, "lead": lead, "ahead": ahead, "steps": steps,
           "expert_tracking_lag_m": {"median": float(np.median(lags)), "p90": float(np.percentile(lags, 90))},
           "gains": {}}
    # does the reach test's distance D(e_cur(now), e_goal(goal)) say where the tool is? (every visited
    # state of every gain, before its action)
    tb, eb = tool_before.ravel(), emb_before.ravel()
    out["embedding_distance"] = {
        "spearman_vs_tool_distance": spearman(tb, eb),
        "median_D_tool_within_1cm": float(np.median(eb[tb < 0.01])) if np.any(tb < 0.01) else None,
        "median_D_tool_1_to_2cm": float(np.median(eb[(tb >= 0.01) & (tb < 0.02)])) if np.any((tb >= 0.01) & (tb < 0.02)) else None,
        "median_D_tool_beyond_3cm": float(np.median(eb[tb >= 0.03])) if np.any(tb >= 0.03) else None,
        "share_D_below_d_s_0.02_within_1cm": float(np.mean(eb[tb < 0.01] < 0.02)) if np.any(tb < 0.01) else None,
        "share_D_below_d_s_0.02_beyond_2cm": float(np.mean(eb[tb >= 0.02] < 0.02)) if np.any(tb >= 0.02) else None,
        "states": int(tb.size)}
    at = lambda k: dist[min(k, steps) - 1]
    for i, g in enumerate(gains):
        sl = slice(i * n, (i + 1) * n)
        row = {"start_m": float(np.mean(d0[sl])), "after_5_m": float(np.mean(at(5)[sl])),
               "after_10_m": float(np.mean(at(10)[sl])), "final_m": float(np.mean(dist[-1, sl])),
               "final_median_m": float(np.median(dist[-1, sl])), "min_m": float(np.mean(dist[:, sl].min(0))),
               "final_within_1cm": float(np.mean(dist[-1, sl] < 0.01)),
               "final_within_2cm": float(np.mean(dist[-1, sl] < 0.02)),
               # what else than the tool's position the reach test's D sees at the end
               "final_yaw_error_deg_median": float(np.degrees(np.median(yaw_end[sl]))),
               "final_yaw_within_5deg": float(np.mean(yaw_end[sl] < np.radians(5.0))),
               "final_finger_width_diff_mm_median": float(1000 * np.median(width_end[sl])),
               "final_D_median": float(np.median(d_end[sl])),
               "final_D_below_0.02": float(np.mean(d_end[sl] < 0.02)),
               "final_per_episode": {"tool_m": [float(x) for x in dist[-1, sl]],
                                     "yaw_error_deg": [float(x) for x in np.degrees(yaw_end[sl])],
                                     "finger_width_diff_mm": [float(x) for x in 1000 * width_end[sl]],
                                     "D": [float(x) for x in d_end[sl]]},
               "per_step_mean_m": [float(x) for x in dist[:, sl].mean(1)]}
        if attribution is not None:
            row["final_D_attribution"] = summarise_attribution({k: v[sl] for k, v in attribution.items()})
        out["gains"][f"{g:g}"] = row
    return out


def attribute_final_distance(env, ctrl, final, goal) -> dict[str, np.ndarray]:
    """What holds the reach test's D(e_cur(F), e_goal(G)) above 0 between the IDM's final states F
    and the goal states G (batched State pytrees, [B] leading), by counterfactual pictures:
      "final": F's own picture (the D the table reports), "goal_floor": G's own picture, i.e. D at
      the goal itself (the "cur" and "goal" queries differ, so it need not be 0);
      "goal_with_final_<part>": G's picture with F's <part> (a qpos group of `env.qpos_groups()`,
      or "lights": the LED and bulb), how much that part alone adds;
      "final_with_goal_<part>": F's picture with G's <part>, how much setting that part right removes;
      "rgb_final_depth_goal" / "rgb_goal_depth_final": the channels mixed;
      "goal_query": D(e_goal(F), e_goal(G)), the goal query on both sides (0 at the goal).
    Returns {name: D [B]} (numpy)."""
    from clover_jax.envs import layout

    params = ctrl.params["policy"]
    groups = env.qpos_groups()
    lights_of = lambda st: st.info["scene_obs"][:, jnp.array([layout.LED, layout.LIGHTBULB])]

    @jax.jit
    def run(final, goal):
        e_goal = ctrl.embed(params, goal.obs["rgb"], goal.obs["depth"], "goal")
        d = lambda rgb, depth: ctrl.policy.distance(ctrl.embed(params, rgb, depth, "cur"), e_goal)
        render = jax.vmap(env.render_qpos)
        q_f, q_g = final.data.qpos, goal.data.qpos
        out = {"final": d(final.obs["rgb"], final.obs["depth"]), "goal_floor": d(goal.obs["rgb"], goal.obs["depth"]),
               "rgb_final_depth_goal": d(final.obs["rgb"], goal.obs["depth"]),
               "rgb_goal_depth_final": d(goal.obs["rgb"], final.obs["depth"]),
               "goal_query": ctrl.policy.distance(ctrl.embed(params, final.obs["rgb"], final.obs["depth"], "goal"), e_goal)}
        for name, idx in groups.items():
            out[f"goal_with_final_{name}"] = d(*render(goal, q_g.at[:, idx].set(q_f[:, idx])))
            out[f"final_with_goal_{name}"] = d(*render(final, q_f.at[:, idx].set(q_g[:, idx])))
        out["goal_with_final_lights"] = d(*render(goal, q_g, lights_of(final)))
        out["final_with_goal_lights"] = d(*render(final, q_f, lights_of(goal)))
        return out

    return {k: np.asarray(v) for k, v in jax.device_get(run(final, goal)).items()}


def summarise_attribution(d: dict[str, np.ndarray]) -> dict:
    """Medians and per-episode values of `attribute_final_distance`'s arrays, and the share below D_S = 0.02."""
    return {k: {"median": float(np.median(v)), "below_0.02": float(np.mean(v < 0.02)),
                "per_episode": [float(x) for x in v]} for k, v in d.items()}


def main(argv=None):
    from clover_jax.envs.env import ACTION_FRAMES

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--chains", type=int, default=32)
    p.add_argument("--chain_seed", type=int, default=0)
    p.add_argument("--lead", type=int, default=20)
    p.add_argument("--ahead", type=int, default=5)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--gains", default="1")
    p.add_argument("--idm_ckpt", default=defaults.IDM_CHECKPOINT)
    p.add_argument("--action_frame", default="", choices=("",) + ACTION_FRAMES,
                   help="the env's action frame for the IDM's part (default: the demonstrations'; the expert's "
                        "part always acts in the demonstrations' action space)")
    p.add_argument("--attribute", action="store_true",
                   help="also take the final D apart by counterfactual pictures (attribute_final_distance)")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    try:
        gains = [float(x) for x in a.gains.split(",") if x.strip()]
    except ValueError:
        p.error(f"--gains must be comma-separated numbers, got {a.gains!r}")
    out = run(a.chains, a.chain_seed, a.lead, a.ahead, a.steps, gains, a.idm_ckpt, action_frame=a.action_frame,
              attribute=a.attribute)
    print(f"expert tracking lag (target - tool): median {100 * out['expert_tracking_lag_m']['median']:.1f} cm, "
          f"p90 {100 * out['expert_tracking_lag_m']['p90']:.1f} cm", file=sys.stderr)
    print("| gain | start (cm) | after 5 | after 10 | final | min | final < 1 cm | < 2 cm | final yaw err (deg, median) "
          "| finger width diff (mm, median) | final D (median) | final D < 0.02 |", file=sys.stderr)
    for g, r in out["gains"].items():
        print(f"| {g} | {100 * r['start_m']:.1f} | {100 * r['after_5_m']:.1f} | {100 * r['after_10_m']:.1f} | "
              f"{100 * r['final_m']:.1f} | {100 * r['min_m']:.1f} | {r['final_within_1cm']:.0%} | "
              f"{r['final_within_2cm']:.0%} | {r['final_yaw_error_deg_median']:.1f} | "
              f"{r['final_finger_width_diff_mm_median']:.1f} | {r['final_D_median']:.3f} | {r['final_D_below_0.02']:.0%} |",
              file=sys.stderr)
    for g, r in out["gains"].items():
        if "final_D_attribution" in r:
            print(f"gain {g}, final D taken apart (median, share below 0.02): " + ", ".join(
                f"{k} {v['median']:.4f} ({v['below_0.02']:.0%})" for k, v in r["final_D_attribution"].items()), file=sys.stderr)
    print("embedding distance D(now, goal) against the tool's distance to the goal: "
          + json.dumps(out["embedding_distance"]), file=sys.stderr)
    if a.out:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    print(json.dumps({g: {k: v for k, v in r.items() if k not in ("per_step_mean_m", "final_per_episode", "final_D_attribution")}
                      for g, r in out["gains"].items()}))


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
