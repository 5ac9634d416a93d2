"""experiments.embedding_distance (paper Fig. 3): Spearman, raw-pixel distances, sampling, errors,
and the analysis end to end on a 16 px synthetic RLDS dataset with tiny IDM / BC checkpoints
trained for a few steps through experiments.train_policy."""
from __future__ import annotations

import itertools
import json
import math
import os
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("tensorflow_datasets")
pytest.importorskip("matplotlib")

from clover_jax.configs.policy import get_config  # noqa: E402
from clover_jax.data.loaders import FrameTable, PolicyPairLoader, normalize_policy_frames  # noqa: E402
from clover_jax.data.rlds_format import DatasetFormatError  # noqa: E402
from clover_jax.training.checkpoint import CheckpointMismatchError  # noqa: E402
from data_pipelines.rlds_dataset import write_split  # noqa: E402
from data_pipelines.synthetic_episodes import HashEncoder, synthetic_episodes  # noqa: E402
from experiments import embedding_distance as ed  # noqa: E402
from experiments.train_policy import run  # noqa: E402

H = W = 16
T = 24
OFFSETS = (2, 4, 6)


def _write(path, split, n, scene):
    write_split(path, split, synthetic_episodes(n, height=H, width=W, num_steps=T, scene=scene),
                height=H, width=W, episodes_per_shard=2, encoder=HashEncoder(), progress=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("ed_data") / "clover_rlds" / "1.0.0")
    _write(path, "train", 4, "A")
    _write(path, "validation", 3, "D")  # episode 2 is a 2-task sequence: 4 segments
    return path


def _train(dataset, workdir, kind, probe=False, opening=False, empty_grasp=0.0):
    c = get_config("tiny")
    c.model.kind = kind
    c.model.gripper_opening_input = opening
    c.data.empty_grasp_fraction = empty_grasp
    c.model.gripper_probe = c.model.pose_probe = probe
    c.loss.gripper_probe_weight = c.loss.pose_probe_weight = 0.5 if probe else 0.0
    c.data.path = dataset
    c.train.update(dict(num_steps=4, steps_per_call=2, batch_size=8, log_every=2, eval_every=4, eval_batches=1,
                        ckpt_every=4))
    run(c, workdir, progress=False, tensorboard=False)
    return workdir


@pytest.fixture(scope="module")
def checkpoints(dataset, tmp_path_factory):
    base = tmp_path_factory.mktemp("ed_runs")
    return {"idm": _train(dataset, str(base / "policy"), "idm"), "bc": _train(dataset, str(base / "policy_bc"), "bc")}


@pytest.fixture(scope="module")
def report(dataset, checkpoints, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ed_out"))
    ed.main(["--idm", checkpoints["idm"], "--bc", checkpoints["bc"], "--data", dataset, "--split", "validation",
             "--out", out, "--offsets", ",".join(map(str, OFFSETS)), "--anchors_per_segment", "2",
             "--batch_size", "32", "--no_progress"])
    with open(os.path.join(out, "embedding_distance.json")) as f:
        return out, json.load(f)


# ---------------------------------------------------------------------------------------------- unit

def test_spearman_known_values():
    # scipy.stats.spearmanr([1, 2, 3, 4, 5], [5, 6, 7, 8, 7]) (its documented example, one tie)
    assert ed.spearman([1, 2, 3, 4, 5], [5, 6, 7, 8, 7]) == pytest.approx(0.8207826816681233, abs=1e-12)
    assert ed.spearman([0, 1, 2, 3], [1, 10, 100, 1000]) == pytest.approx(1.0)
    assert ed.spearman([0, 1, 2, 3], [3, 2, 1, 0]) == pytest.approx(-1.0)
    assert math.isnan(ed.spearman([0, 1, 2], [5, 5, 5]))  # constant: undefined
    np.testing.assert_array_equal(ed.rankdata([10, 20, 20, 5]), [2, 3.5, 3.5, 1])


def test_spearman_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for n in (3, 7, 21):
        for _ in range(20):
            x = np.arange(n)[::-1].astype(float)
            y = np.round(rng.normal(size=n), 1)  # rounding makes ties
            want = stats.spearmanr(x, y).statistic
            got = ed.spearman(x, y)
            assert (math.isnan(want) and math.isnan(got)) or got == pytest.approx(want, abs=1e-12)


def test_monotone_sequence_gives_rho_one():
    curves = [{"segment": 0, "anchor": 0, "offset": k, "goal": k} for k in (3, 5)]
    # distance indexed by t' = t..g; steps-to-goal falls as t' grows, so does the distance
    dists = [np.array([0.9, 0.5, 0.2, 0.0]), np.array([1.0, 0.8, 0.6, 0.3, 0.1, 0.0]) ** 2]
    s = ed.summarize(curves, dists)
    assert s["spearman_mean"] == pytest.approx(1.0) and s["spearman_median"] == pytest.approx(1.0)
    assert s["frac_rho_gt_0.8"] == 1.0 and s["n_undefined"] == 0
    assert s["dist_at_start_mean"] == pytest.approx((0.9 + 1.0) / 2) and s["dist_at_goal_mean"] == 0.0
    assert s["per_offset"]["3"]["n_curves"] == 1
    at = s["dist_at_steps"]  # D s steps before the goal: (0.2, 0.1 ** 2) at s = 1, (0.9, 0.6 ** 2) at s = 3
    assert at["0"] == {"mean": 0.0, "median": 0.0, "below_0.02": 1.0, "n": 2}
    assert at["1"]["mean"] == pytest.approx((0.2 + 0.1 ** 2) / 2) and at["1"]["below_0.02"] == 0.5
    assert at["3"]["mean"] == pytest.approx((0.9 + 0.6 ** 2) / 2) and at["3"]["n"] == 2
    assert "D s=1" in ed.format_table({"x": s}) and "100% / 50% / 0% / 0%" in ed.format_table({"x": s})
    rev = ed.summarize(curves, [d[::-1] for d in dists])
    assert rev["spearman_mean"] == pytest.approx(-1.0) and rev["frac_rho_gt_0.8"] == 0.0


def test_raw_pixel_distance_of_a_frame_to_itself_is_zero():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, size=(3, H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.5, size=(3, H, W)).astype(np.float32)
    x = ed.raw_pixel_vectors(rgb, depth, {"depth_mean": 1.0, "depth_std": 0.3, "depth_far": 2.0})
    assert x.shape == (3, H * W * 4) and x.dtype == np.float32
    np.testing.assert_allclose(ed.cosine_distance_np(x, x), 0.0, atol=1e-12)
    assert np.all(ed.cosine_distance_np(x[:1], x[1:]) > 1e-3)


def test_normalisation_is_the_policy_loaders(dataset):
    table = FrameTable.load(dataset, "validation", height=H, width=W)
    ld = PolicyPairLoader(table, 4, seed=3, prefetch=0)
    b = ld.batch_at(0)
    t = ld.anchors[ld.sample_ids(0)[0]]
    st = ld.statistics()
    rgb, dep = normalize_policy_frames(table.rgb[t], table.depth[t], st)
    np.testing.assert_array_equal(rgb, b["rgb_cur"])
    np.testing.assert_array_equal(dep, b["depth_cur"])


def test_sample_curves_stay_inside_segments(dataset):
    table = FrameTable.load(dataset, "validation", height=H, width=W)
    curves = ed.sample_curves(table, scene="D", offsets=OFFSETS, num_segments=0, anchors_per_segment=3, seed=0)
    assert curves and {c["offset"] for c in curves} == set(OFFSETS)
    for c in curves:
        assert c["goal"] == c["anchor"] + c["offset"]
        assert table.seg_start[c["segment"]] <= c["anchor"] and c["goal"] < table.seg_end[c["segment"]]
    again = ed.sample_curves(table, scene="D", offsets=OFFSETS, num_segments=0, anchors_per_segment=3, seed=0)
    assert again == curves
    with pytest.raises(DatasetFormatError, match="no episode on scene 'A'"):
        ed.sample_curves(table, scene="A", offsets=OFFSETS, num_segments=0, anchors_per_segment=3, seed=0)
    with pytest.raises(DatasetFormatError, match="frames the smallest offset needs"):
        ed.sample_curves(table, scene="D", offsets=(T,), num_segments=0, anchors_per_segment=3, seed=0)


def test_scene_filter_on_a_mixed_split(tmp_path):
    path = str(tmp_path / "mixed")
    eps = itertools.chain(synthetic_episodes(3, height=H, width=W, num_steps=T, scene="A"),
                          synthetic_episodes(3, height=H, width=W, num_steps=T, scene="D"))
    write_split(path, "validation", eps, height=H, width=W, episodes_per_shard=2, encoder=HashEncoder(),
                progress=False)
    table = FrameTable.load(path, "validation", height=H, width=W)
    np.testing.assert_array_equal(ed.segment_episodes(table), [0, 1, 2, 2, 3, 4, 5, 5])
    curves = ed.sample_curves(table, scene="D", offsets=OFFSETS, num_segments=0, anchors_per_segment=2, seed=0)
    assert {c["segment"] for c in curves} == {4, 5, 6, 7}


# ---------------------------------------------------------------------------------------------- end to end

def _finite_numbers(tree):
    if isinstance(tree, dict):
        return all(_finite_numbers(v) for v in tree.values())
    if isinstance(tree, (int, float)) and not isinstance(tree, bool):
        return math.isfinite(tree)
    return True


def test_end_to_end(report):
    out, rep = report
    for name in ("embedding_distance.png", "embedding_distance_idm_queries.png", "curves.npz"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    with open(os.path.join(out, "embedding_distance.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    emb = rep["embeddings"]
    assert set(emb) == {"idm", "idm_goal_goal", "idm_cur_cur", "raw_pixels", "bc"}
    assert rep["settings"]["num_curves"] > 0 and rep["settings"]["offsets"] == list(OFFSETS)
    for name, s in emb.items():
        assert _finite_numbers(s), name
        for key in ("spearman_mean", "spearman_median", "dist_at_start_mean", "dist_at_goal_mean"):
            assert s[key] is not None and math.isfinite(s[key]), (name, key)
        assert -1 <= s["spearman_mean"] <= 1 and 0 <= s["frac_rho_gt_0.8"] <= 1
        assert s["n_curves"] == rep["settings"]["num_curves"] and set(s["per_offset"]) == {str(k) for k in OFFSETS}
    # same-embedding variants are 0 at the goal; the raw-pixel curves of moving boxes rise with distance
    for name in ("raw_pixels", "idm_goal_goal", "idm_cur_cur", "bc"):
        assert emb[name]["dist_at_goal_mean"] == pytest.approx(0.0, abs=1e-5), name
    assert emb["raw_pixels"]["spearman_mean"] > 0
    assert emb["idm"]["query_current"] == "cur" and emb["idm"]["query_goal"] == "goal"
    assert rep["checkpoints"]["idm"]["depth_norm"]["source"].startswith("checkpoint")
    z = np.load(os.path.join(out, "curves.npz"))
    assert len(z["idm_distance"]) == int(np.sum(z["offset"] + 1))


def test_clear_errors(dataset, checkpoints, tmp_path):
    out = str(tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="--idm: no checkpoint directory at .*nope"):
        ed.analyse(str(tmp_path / "nope"), checkpoints["bc"], dataset, out=out, progress=False)
    with pytest.raises(FileNotFoundError, match="no checkpoint steps"):
        os.makedirs(tmp_path / "empty")
        ed.analyse(str(tmp_path / "empty"), None, dataset, out=out, progress=False)
    with pytest.raises(CheckpointMismatchError, match="kind 'bc', expected kind 'idm'"):
        ed.analyse(checkpoints["bc"], None, dataset, out=out, progress=False)
    with pytest.raises(DatasetFormatError, match="does not exist"):
        ed.analyse(checkpoints["idm"], checkpoints["bc"], str(tmp_path / "no_data"), out=out, progress=False)
    with pytest.raises(DatasetFormatError, match="no split 'test'"):
        ed.analyse(checkpoints["idm"], None, dataset, split="test", out=out, progress=False)
    assert not os.path.exists(out)


# ---------------------------------------------------------------------------------------------- eval_policy

def test_eval_policy_enumerates_every_in_segment_pair(dataset):
    from experiments.eval_policy import enumerate_pairs

    table = FrameTable.load(dataset, "validation", height=H, width=W)
    t, g = enumerate_pairs(table, 5, "D")
    assert np.all(table.frame_seg[t] == table.frame_seg[g]) and set((g - t).tolist()) == {1, 2, 3, 4, 5}
    want = sum(min(5, e - 1 - a) for s, e in zip(table.seg_start, table.seg_end) for a in range(s, e - 1))
    assert len(t) == want and len(set(zip(t.tolist(), g.tolist()))) == want
    with pytest.raises(ValueError, match="scene 'A'"):
        enumerate_pairs(table, 5, "A")


@pytest.mark.parametrize("kind", ["idm", "bc"])
def test_eval_policy_report_matches_a_direct_computation(dataset, checkpoints, kind):
    from clover_jax.training.checkpoint import load_model_from_checkpoint
    from experiments.eval_policy import enumerate_pairs, evaluate

    rep = evaluate(checkpoints[kind], dataset, split="validation", scene="D", batch_size=16, progress=False)
    table = FrameTable.load(dataset, "validation", height=H, width=W)
    t, g = enumerate_pairs(table, 5, "D")
    assert rep["kind"] == kind and rep["num_pairs"] == len(t)
    policy, params, meta = load_model_from_checkpoint(os.path.join(checkpoints[kind], "checkpoints"))
    norm = ed.depth_normalisation(meta, table)
    i = np.arange(len(t))
    rc, dc = normalize_policy_frames(table.rgb[t[i]], table.depth[t[i]], norm)
    rg, dg = normalize_policy_frames(table.rgb[g[i]], table.depth[g[i]], norm)
    batch = {"rgb_cur": rc, "depth_cur": dc, "rgb_goal": rg, "depth_goal": dg,
             "lang_emb": table.sentence_emb[table.seg_sentence[table.frame_seg[t[i]]]]}
    out = policy.apply(params, batch)
    mse = float(np.mean((np.asarray(out["action"]) - table.action[t, :6]) ** 2))
    acc = float(np.mean((np.asarray(out["gripper_logit"]) > 0) == (table.action[t, 6] > 0)))
    assert rep["action_mse"] == pytest.approx(mse, rel=1e-4) and rep["gripper_acc"] == pytest.approx(acc)
    goal_cmd = table.action[np.maximum(g - 1, t), 6]  # the command in force at the goal frame
    assert rep["gripper_acc_goal_label"] == pytest.approx(float(np.mean((np.asarray(out["gripper_logit"]) > 0) == (goal_cmd > 0))))
    assert 0 <= rep["gripper_acc"] <= 1 and set(rep["per_k"]) == {"1", "2", "3", "4", "5"}
    assert sum(v["n"] for v in rep["per_k"].values()) == len(t)
    assert rep["baselines"]["zero_action_mse"] == pytest.approx(float(np.mean(table.action[t, :6] ** 2)), rel=1e-5)


def test_gripper_breakdown_counts_contexts_by_hand():
    from experiments.eval_policy import gripper_breakdown

    # one segment of 6 frames; commands open, open, closed, closed, closed, open
    grip = np.array([1, 1, -1, -1, -1, 1], np.float32)
    table = SimpleNamespace(action=np.c_[np.zeros((6, 6), np.float32), grip], frame_seg=np.zeros(6, np.int32),
                            seg_task=["lift_red_block_table"])
    t = np.array([0, 0, 2, 3, 1])
    g = np.array([1, 3, 4, 5, 2])  # [t, g): steady open, changes, steady closed, steady closed, steady open
    pred_open = np.array([True, True, False, True, False])
    rep = gripper_breakdown(table, t, g, pred_open)
    assert rep["steady_open"] == {"n": 2, "acc": 0.5}
    assert rep["steady_closed"] == {"n": 2, "acc": 0.5}
    assert rep["changes"] == {"n": 1, "acc": 1.0}
    assert rep["per_task"]["lift_red_block_table"] == {"n": 5, "acc": 0.6, "closed_share": 0.4}


def test_gripper_hysteresis_rule_by_hand():
    from experiments.eval_policy import gripper_hysteresis

    grip = np.array([1, 1, -1, -1, -1, 1], np.float32)  # open, open, closed, closed, closed, open
    table = SimpleNamespace(action=np.c_[np.zeros((6, 6), np.float32), grip], num_frames=6)
    t = np.array([1, 2, 3, 5])  # memories (frame t-1): open, open, closed, closed
    p_close = np.array([0.5, 0.85, 0.3, 0.05])  # labels: open, closed, closed, open
    rep = gripper_hysteresis(table, t, p_close, grid=((0.4, 0.4), (0.8, 0.1)))
    # single threshold 0.4: close, close, open, open -> right on t=2 and t=5
    assert rep["close>0.4,open<0.4"] == 0.5
    # open needs > 0.8 to close (t=1 stays open, t=2 closes), closed needs < 0.1 to open (t=3 stays, t=5 opens)
    assert rep["close>0.8,open<0.1"] == 1.0


def test_action_magnitude_by_hand():
    from experiments.eval_policy import action_magnitude

    label = np.zeros((4, 6), np.float32)
    label[:, 0] = [1.0, -1.0, 0.1, 0.0]  # x moves on the first two pairs
    label[:, 5] = [0.8, -0.8, 0.0, 0.0]  # yaw too
    pred = np.zeros_like(label)
    pred[:, 0] = [0.5, -0.5, 0.05, 0.0]  # half the size everywhere
    pred[:, 5] = [0.4, 0.4, 0.0, 0.0]  # right size once, wrong sign once
    rep = action_magnitude(pred, label)
    assert rep["x"]["ratio"] == pytest.approx(0.5) and rep["x"]["slope"] == pytest.approx(0.5)
    assert rep["x"]["moving_share"] == 0.5
    assert rep["yaw"]["ratio"] == pytest.approx(0.0)  # (0.4 - 0.4) / 2 / 0.8
    assert rep["roll"] == {"ratio": None, "slope": None, "moving_share": 0.0}
    with pytest.raises(ValueError, match=r"\[P, 6\]"):
        action_magnitude(pred[:, :5], label[:, :5])


def test_eval_policy_cli_writes_the_report(dataset, checkpoints, tmp_path, capsys):
    from experiments import eval_policy

    out = str(tmp_path / "r" / "idm.json")
    eval_policy.main(["--ckpt", checkpoints["idm"], "--data", dataset, "--batch_size", "16", "--out", out,
                      "--no_progress"])
    with open(out) as f:
        rep = json.load(f)
    assert json.loads(capsys.readouterr().out) == rep and rep["kind"] == "idm" and rep["num_pairs"] > 0
    assert "gripper_probe" not in rep and "pose_probe" not in rep
    assert list(rep["action_magnitude"]) == ["x", "y", "z", "roll", "pitch", "yaw"]


def test_eval_policy_reports_the_probes_of_a_probe_trained_idm(dataset, tmp_path):
    """Training with the probe on real (RLDS) pairs end to end, then the probes' figures."""
    from experiments.eval_policy import evaluate, probe_report

    ckpt = _train(dataset, str(tmp_path / "probe"), "idm", probe=True)
    with open(os.path.join(ckpt, "metrics.jsonl")) as f:
        lines = [json.loads(line) for line in f]
    assert any("probe_loss" in m for m in lines) and any("pose_probe_loss" in m for m in lines)
    rep = evaluate(ckpt, dataset, split="validation", scene="D", batch_size=16, progress=False)
    pr = rep["gripper_probe"]
    assert set(pr) == {"cur", "goal"} and 0 <= pr["goal"]["open_closed_acc"] <= 1 and pr["cur"]["mae"] >= 0
    pp = rep["pose_probe"]
    assert set(pp["r2_goal"]) == {"x", "y", "z", "yaw", "cos2yaw", "sin2yaw"}
    assert all(np.isfinite(v) for v in pp["r2_cur"].values()) and pp["yaw_change_mae_rad_if_zero"] >= 0


def test_empty_grasp_training_end_to_end_and_its_offline_probe(dataset, tmp_path):
    """An opening-reading IDM trained with empty-grasp pairs records the share in its checkpoint;
    eval_policy probes it with the opening of a hand closed on nothing."""
    from experiments.eval_policy import EMPTY_GRASP_PROBE_OPENING, evaluate

    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir

    ckpt = _train(dataset, str(tmp_path / "egrasp"), "idm", opening=True, empty_grasp=0.3)
    _, _, meta = load_model_from_checkpoint(resolve_checkpoint_dir(ckpt, "ckpt"))
    assert meta["dataset_stats"]["empty_grasp_fraction"] == 0.3
    rep = evaluate(ckpt, dataset, split="validation", scene="D", batch_size=16, progress=False)
    eg = rep["empty_grasp"]
    assert eg["opening"] == EMPTY_GRASP_PROBE_OPENING and 0.0 <= eg["open_rate"] <= 1.0
    assert eg["num_goal_holding"] >= 0


def test_empty_grasp_report_by_hand():
    from experiments.eval_policy import empty_grasp_report

    robot = np.zeros((4, 15), np.float32)
    robot[:, 6] = [0.08, 0.047, 0.047, 0.0]  # open, on a block, on a block, shut on nothing
    robot[:, 14] = [1.0, -1.0, -1.0, -1.0]  # the last gripper command
    table = SimpleNamespace(robot_obs=robot)
    g = np.array([0, 1, 2, 3])
    logits = np.array([3.0, 3.0, -3.0, -3.0], np.float32)  # open, open, close, close
    rep = empty_grasp_report(table, g, logits, 0.4)
    assert rep["open_rate"] == 0.5 and rep["num_goal_holding"] == 2 and rep["open_rate_goal_holding"] == 0.5


def test_pose_probe_report_by_hand():
    from experiments.eval_policy import pose_probe_report

    from clover_jax.data.loaders import tool_pose_target

    robot = np.zeros((4, 15), np.float32)
    robot[:, 0] = [0.0, 0.1, 0.2, 0.3]
    robot[:, 5] = [0.0, 0.2, 0.1, 0.4]
    table = SimpleNamespace(robot_obs=robot)
    t, g = np.array([0, 2]), np.array([1, 3])
    exact = np.stack([tool_pose_target(robot[t]), tool_pose_target(robot[g])])
    rep = pose_probe_report(table, t, g, exact)
    assert rep["r2_cur"]["x"] == pytest.approx(1.0) and rep["r2_goal"]["yaw"] == pytest.approx(1.0)
    assert rep["yaw_change_mae_rad"] == pytest.approx(0.0, abs=1e-6)
    assert rep["yaw_change_mae_rad_if_zero"] == pytest.approx(0.25, abs=1e-6)  # turns of 0.2 and 0.3 rad
    off = exact.copy()
    off[1, :, 3] += 0.2  # the goal probe's yaw 0.1 rad too high: the change is off by 0.1 rad
    assert pose_probe_report(table, t, g, off)["yaw_change_mae_rad"] == pytest.approx(0.1, abs=1e-6)


def test_probe_report_by_hand():
    from experiments.eval_policy import probe_report

    widths = np.array([0.08, 0.0, 0.04, 0.08], np.float32)  # opening 1, 0, 0.5 (closed side), 1
    robot = np.zeros((4, 15), np.float32)
    robot[:, 6] = widths
    table = SimpleNamespace(robot_obs=robot)
    t, g = np.array([0, 1]), np.array([2, 3])
    rep = probe_report(table, t, g, np.array([[0.9, 0.6], [0.2, 0.7]], np.float32))
    assert rep["cur"]["mae"] == pytest.approx((0.1 + 0.6) / 2)
    assert rep["cur"]["open_closed_acc"] == 0.5 and rep["cur"]["acc_when_closed"] == 0.0
    assert rep["goal"]["mae"] == pytest.approx((0.3 + 0.3) / 2)
    assert rep["goal"]["open_closed_acc"] == 1.0 and rep["goal"]["fraction_open"] == 0.5


def test_eval_policy_defaults_to_the_checkpoints_own_data(dataset, checkpoints):
    from experiments.eval_policy import evaluate

    rep = evaluate(checkpoints["idm"], "", split="validation", scene="D", batch_size=16, progress=False, max_pairs=8)
    assert rep["data"] == os.path.abspath(dataset) and rep["num_pairs"] == 8
