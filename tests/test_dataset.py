"""Demonstration dataset: TFDS (array_record, no TensorFlow) round trip, loaders, resume, errors.

Synthetic episodes only (data_pipelines.synthetic_episodes), 16x16 px, a hash-based stand-in
for the sentence encoder; no env.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")

from clover_jax.data.loaders import (FrameTable, PlannerClipLoader, PolicyPairLoader, dataset_statistics,  # noqa: E402
                                     holding_target, tool_pose_target)
from clover_jax.data.rlds_format import DatasetFormatError, open_split  # noqa: E402
from data_pipelines.rlds_dataset import EpisodeError, RLDSWriter, write_split  # noqa: E402
from data_pipelines.synthetic_episodes import HashEncoder, synthetic_episode, synthetic_episodes  # noqa: E402
from clover_jax.envs.tasks import TASK_NAMES  # noqa: E402

H = W = 16
T = 20
N_TRAIN, N_VAL, PER_SHARD = 6, 2, 2
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _write(path, split="train", n=N_TRAIN, scene="A", **kw):
    return write_split(path, split, synthetic_episodes(n, height=H, width=W, num_steps=T, scene=scene),
                       height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(), progress=False, **kw)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    path = str(root / "clover_rlds" / "1.0.0")
    _write(path, "train")
    _write(path, "validation", n=N_VAL, scene="D")
    return path


@pytest.fixture(scope="module")
def table(dataset):
    return FrameTable.load(dataset, "train", height=H, width=W)


def test_tfds_reads_back_without_tensorflow(dataset):
    assert "tensorflow" not in sys.modules
    b = tfds.builder_from_directory(dataset)
    assert b.info.splits["train"].num_examples == N_TRAIN
    assert b.info.splits["validation"].num_examples == N_VAL
    assert b.info.splits["train"].num_shards == N_TRAIN // PER_SHARD
    assert (b.info.metadata["height"], b.info.metadata["width"]) == (H, W)
    src = tfds.data_source("clover_rlds", data_dir=os.path.dirname(os.path.dirname(dataset)))["train"]
    assert len(src) == N_TRAIN
    for i in (0, 2):  # episode 2 is a 2-task sequence
        ref = synthetic_episode(i, height=H, width=W, num_steps=T, num_tasks=2 if i == 2 else 1)
        ex = src[i]
        md = ex["episode_metadata"]
        assert md["episode_id"].decode() == ref["episode_id"] and md["scene"].decode() == "A"
        assert md["task"].decode() == ref["task"] and int(md["num_steps"]) == T
        bounds = list(ref.get("task_boundaries", [0]))
        assert [int(x) for x in md["task_boundaries"]] == bounds
        instr = ref["instruction"] if i == 2 else [ref["instruction"]]
        assert [s.decode() for s in md["instructions"]] == instr
        steps = list(ex["steps"])
        assert len(steps) == T
        np.testing.assert_array_equal(np.stack([s["observation"]["rgb"] for s in steps]), ref["rgb"])
        np.testing.assert_array_equal(np.stack([s["observation"]["depth"] for s in steps]), ref["depth"])
        np.testing.assert_array_equal(np.stack([s["observation"]["robot_obs"] for s in steps]), ref["robot_obs"])
        np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), ref["action"])
        assert steps[0]["observation"]["rgb"].dtype == np.uint8 and steps[0]["observation"]["depth"].dtype == np.float32
        assert [bool(s["is_first"]) for s in steps] == [t == 0 for t in range(T)]
        assert [bool(s["is_last"]) for s in steps] == [t == T - 1 for t in range(T)]
        assert bool(steps[-1]["is_terminal"])
        seg = np.searchsorted(bounds, np.arange(T), side="right") - 1
        assert [s["language_instruction"].decode() for s in steps] == [instr[g] for g in seg]
        emb = HashEncoder().encode(instr)["pooled"]
        np.testing.assert_allclose(np.stack([s["language_embedding"] for s in steps]), emb[seg])


def test_planner_clips(table):
    K, stride = 3, 4
    ld = PlannerClipLoader(table, 5, seed=1, num_frames=K, stride=stride, encoder=HashEncoder())
    b = ld.batch_at(0)
    assert b["cond_rgbd"].shape == (5, H, W, 4) and b["frames_rgbd"].shape == (5, K, H, W, 4)
    assert b["lang_tokens"].shape == (5, 32, 384) and b["lang_mask"].shape == (5, 32) and b["lang_mask"].dtype == bool
    assert b["lang_pooled"].shape == (5, 384)
    for k in ("cond_rgbd", "frames_rgbd", "lang_tokens", "lang_pooled"):
        assert b[k].dtype == np.float32
    for x in (b["cond_rgbd"], b["frames_rgbd"]):
        assert x.min() >= -1 and x.max() <= 1
    # windows inside one segment; padding by repeating the segment's last frame
    t = ld.anchors
    seg = table.frame_seg[t]
    last = table.seg_end[seg] - 1
    assert np.all(t + stride * K <= np.maximum(last, table.seg_start[seg] + stride * K))
    rows, _ = ld.sample_ids(0)
    t0 = ld.anchors[rows[0]]
    np.testing.assert_allclose(b["cond_rgbd"][0, ..., :3], table.rgb[t0] / 127.5 - 1, atol=1e-6)
    want = HashEncoder().encode([table.sentences[table.seg_sentence[table.frame_seg[t0]]]])
    np.testing.assert_array_equal(b["lang_tokens"][0], want["tokens"][0])
    # long clip in a short segment: clamped to the last frame
    long = PlannerClipLoader(table, 2, num_frames=8, stride=5, encoder=HashEncoder())
    assert np.all(np.diff(long.anchors) >= 0) and len(long.anchors) == len(table.seg_start)
    fb = long.batch_at(0)["frames_rgbd"]
    np.testing.assert_array_equal(fb[:, -1], fb[:, -2])
    # tail clips (beyond the paper): every frame but a segment's last starts a clip, clamped futures
    tail = PlannerClipLoader(table, 2, num_frames=K, stride=stride, encoder=HashEncoder(), tail_clips=True)
    want = np.concatenate([np.arange(s, max(s + 1, e - 1)) for s, e in zip(table.seg_start, table.seg_end)])
    np.testing.assert_array_equal(tail.anchors, want)
    assert set(ld.anchors) < set(tail.anchors)
    late = np.nonzero(tail.anchors == table.seg_end[0] - 2)[0]  # the first segment's second-to-last frame
    fl = tail.clips_at(late)["frames_rgbd"][0]
    for k in range(1, K):  # its future is the segment's last frame, repeated
        np.testing.assert_array_equal(fl[k], fl[0])
    # determinism, epochs, resume
    again = PlannerClipLoader(table, 5, seed=1, num_frames=K, stride=stride, encoder=HashEncoder())
    other = PlannerClipLoader(table, 5, seed=2, num_frames=K, stride=stride, encoder=HashEncoder())
    far = int(3 * ld.steps_per_epoch) + 1
    it = again.batches_from(far)
    for n in range(2):
        got = next(it)
        for k, v in ld.batch_at(far + n).items():
            np.testing.assert_array_equal(got[k], v)
    it.close()
    assert not np.array_equal(other.batch_at(0)["cond_rgbd"], b["cond_rgbd"])
    seen = np.concatenate([ld.sample_ids(s)[0] for s in range(int(np.ceil(ld.steps_per_epoch)))])
    assert set(seen[:ld.num_anchors]) == set(range(ld.num_anchors))  # every anchor once per epoch


def test_hold_pairs_have_the_current_frame_as_goal_and_a_zero_arm_label(table):
    ld = PolicyPairLoader(table, 64, seed=3, k_max=5, hold_fraction=0.5)
    holds = 0
    for step in range(4):
        rows, ep = ld.sample_ids(step)
        t, hold = ld.anchors[rows], ld.hold_mask(rows, ep)
        b = ld.batch_at(step)
        holds += int(hold.sum())
        np.testing.assert_array_equal(b["goal_steps"][hold], 0)
        np.testing.assert_array_equal(b["rgb_goal"][hold], b["rgb_cur"][hold])
        np.testing.assert_array_equal(b["action"][hold, :6], 0)
        np.testing.assert_array_equal(b["action"][hold, 6], table.action[t[hold], 6])  # gripper as recorded
        np.testing.assert_array_equal(b["action"][~hold], table.action[t[~hold]])
        assert b["goal_steps"][~hold].min() >= 1
    assert 0.35 * 256 < holds < 0.65 * 256
    assert ld.statistics()["hold_fraction"] == 0.5
    assert not PolicyPairLoader(table, 64, seed=3).hold_mask(*ld.sample_ids(0)).any()  # off by default
    with pytest.raises(ValueError, match="hold_fraction must be in"):
        PolicyPairLoader(table, 8, hold_fraction=1.0)


def test_policy_pairs(table):
    ld = PolicyPairLoader(table, 7, seed=3, k_max=5)
    b = next(ld.batches_from(0))
    for k in ("rgb_cur", "rgb_goal"):
        assert b[k].shape == (7, H, W, 3) and b[k].dtype == np.float32 and b[k].min() >= -1 and b[k].max() <= 1
    for k in ("depth_cur", "depth_goal"):
        assert b[k].shape == (7, H, W, 1) and b[k].dtype == np.float32
    assert b["action"].shape == (7, 7) and b["lang_emb"].shape == (7, 384)
    assert set(b) == {"rgb_cur", "depth_cur", "rgb_goal", "depth_goal", "action", "lang_emb", "goal_steps",
                      "gripper_open_cur", "gripper_open_goal", "tool_pose_cur", "tool_pose_goal",
                      "holding_cur", "holding_goal"}
    assert b["tool_pose_cur"].shape == (7, 6) and b["tool_pose_cur"].dtype == np.float32
    assert b["goal_steps"].shape == (7,) and b["goal_steps"].dtype == np.float32
    assert table.robot_obs.shape == (table.num_frames, 15) and table.robot_obs.dtype == np.float32
    s = ld.statistics()
    json.dumps(s)
    np.testing.assert_allclose(b["depth_cur"].mean(), 0.0, atol=1.5)
    # k in [1, 5] inside the segment; action is the current frame's
    for step in range(4):
        rows, ep = ld.sample_ids(step)
        t = ld.anchors[rows]
        k = ld.goal_offsets(rows, ep)
        assert k.min() >= 1 and k.max() <= 5
        assert np.all(table.frame_seg[t] == table.frame_seg[t + k])
        bb = ld.batch_at(step)
        np.testing.assert_array_equal(bb["action"], table.action[t])
        np.testing.assert_allclose(bb["rgb_goal"], table.rgb[t + k] / 127.5 - 1, atol=1e-6)
        np.testing.assert_array_equal(bb["goal_steps"], k)
        for key, frame in (("gripper_open_cur", t), ("gripper_open_goal", t + k)):  # width / 8 cm, clipped
            np.testing.assert_allclose(bb[key], np.clip(table.robot_obs[frame, 6] / 0.08, 0, 1), rtol=1e-6)
            assert bb[key].dtype == np.float32 and bb[key].min() >= 0 and bb[key].max() <= 1
        np.testing.assert_array_equal(bb["tool_pose_goal"], tool_pose_target(table.robot_obs[t + k]))
        np.testing.assert_array_equal(bb["holding_cur"], holding_target(table.robot_obs[t]))
        assert bb["holding_goal"].dtype == np.float32 and set(np.unique(bb["holding_goal"])) <= {0.0, 1.0}
    ks = np.concatenate([ld.goal_offsets(*ld.sample_ids(s)) for s in range(40)])
    assert set(ks.tolist()) == {1, 2, 3, 4, 5}
    b2 = PolicyPairLoader(table, 7, seed=3).batch_at(0)
    for k in b:
        np.testing.assert_array_equal(b[k], b2[k])


def test_goal_gripper_label_is_the_command_in_force_at_the_goal_frame(table):
    ld = PolicyPairLoader(table, 64, seed=3, k_max=5, gripper_label="goal", hold_fraction=0.3)
    step_ld = PolicyPairLoader(table, 64, seed=3, k_max=5, hold_fraction=0.3)
    differs = 0
    for step in range(6):
        rows, ep = ld.sample_ids(step)
        t, hold = ld.anchors[rows], ld.hold_mask(rows, ep)
        g = t + np.where(hold, 0, ld.goal_offsets(rows, ep))
        b, b_step = ld.batch_at(step), step_ld.batch_at(step)
        np.testing.assert_array_equal(b["action"][:, :6], b_step["action"][:, :6])  # the arm is untouched
        # the last command before the goal frame (the env records it in the goal frame's robot_obs)
        np.testing.assert_array_equal(b["action"][~hold, 6], table.action[g[~hold] - 1, 6])
        np.testing.assert_array_equal(b["action"][hold, 6], table.action[t[hold], 6])  # goal == current
        differs += int(np.sum(b["action"][:, 6] != b_step["action"][:, 6]))
        for key in b:
            if key != "action":
                np.testing.assert_array_equal(b[key], b_step[key])
    assert differs > 0  # pairs that straddle a recorded switch were drawn
    assert ld.statistics()["gripper_label"] == "goal" and step_ld.statistics()["gripper_label"] == "step"
    with pytest.raises(ValueError, match="gripper_label must be one of"):
        PolicyPairLoader(table, 8, gripper_label="future")


def test_empty_grasp_pairs_say_closed_on_nothing_and_open(table):
    from clover_jax.data.loaders import EMPTY_GRASP_MAX_OPENING, GRIPPER_OPEN, HOLD_MIN_WIDTH
    from clover_jax.envs.layout import GRIPPER_WIDTH

    ld = PolicyPairLoader(table, 64, seed=3, k_max=5, empty_grasp_fraction=0.5)
    plain = PolicyPairLoader(table, 64, seed=3, k_max=5)
    n_empty = n_apart = 0
    for step in range(8):
        rows, ep = ld.sample_ids(step)
        g = ld.anchors[rows] + ld.goal_offsets(rows, ep)
        goal_apart = table.robot_obs[g, GRIPPER_WIDTH] > HOLD_MIN_WIDTH
        empty = ld.empty_grasp_mask(rows, ep, g)
        assert not np.any(empty & ~goal_apart)  # only pairs whose goal shows the fingers apart
        b, b0 = ld.batch_at(step), plain.batch_at(step)
        n_empty += int(empty.sum())
        n_apart += int(goal_apart.sum())
        assert np.all(b["gripper_open_cur"][empty] < EMPTY_GRASP_MAX_OPENING)
        assert np.all(b["gripper_open_cur"][empty] >= 0.0)
        np.testing.assert_array_equal(b["action"][empty, 6], GRIPPER_OPEN)
        np.testing.assert_array_equal(b["holding_cur"][empty], 0.0)
        # the arm label, the frames and every other pair are untouched
        np.testing.assert_array_equal(b["action"][:, :6], b0["action"][:, :6])
        np.testing.assert_array_equal(b["action"][~empty], b0["action"][~empty])
        np.testing.assert_array_equal(b["gripper_open_cur"][~empty], b0["gripper_open_cur"][~empty])
        for key in ("rgb_cur", "rgb_goal", "depth_cur", "depth_goal", "gripper_open_goal", "holding_goal"):
            np.testing.assert_array_equal(b[key], b0[key])
    assert n_apart > 20 and 0.25 * n_apart < n_empty < 0.75 * n_apart
    assert ld.statistics()["empty_grasp_fraction"] == 0.5
    rows, ep = plain.sample_ids(0)
    assert not plain.empty_grasp_mask(rows, ep, plain.anchors[rows] + plain.goal_offsets(rows, ep)).any()
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="empty_grasp_fraction must be in"):
            PolicyPairLoader(table, 8, empty_grasp_fraction=bad)


def test_tool_pose_target_by_hand():
    from clover_jax.envs.env import HOME_TCP

    ro = np.zeros((4, 15), np.float32)
    ro[:, 0:3] = HOME_TCP + np.array([[0.0, 0, 0], [0.1, 0, 0], [0, -0.05, 0.02], [0, 0, 0]])
    ro[:, 5] = [0.0, 0.25, np.pi - 0.25, np.pi + 0.1]  # the last wraps to -pi + 0.1
    got = tool_pose_target(ro)
    assert got.shape == (4, 6) and got.dtype == np.float32
    np.testing.assert_allclose(got[:, :3], [[0, 0, 0], [1, 0, 0], [0, -0.5, 0.2], [0, 0, 0]], atol=1e-5)
    np.testing.assert_allclose(got[:, 3], np.array([0.0, 0.25, np.pi - 0.25, -np.pi + 0.1]) / 0.5, atol=1e-5)
    np.testing.assert_allclose(got[:, 4], np.cos(2 * ro[:, 5]), atol=1e-6)
    np.testing.assert_allclose(got[:, 5], np.sin(2 * ro[:, 5]), atol=1e-6)


def test_motion_pairs_add_the_frame_d_steps_earlier_clamped_to_the_segment_start(table):
    ld = PolicyPairLoader(table, 64, seed=3, k_max=5, motion_offset=3)
    clamped = 0
    for step in range(4):
        rows, _ = ld.sample_ids(step)
        t = ld.anchors[rows]
        start = table.seg_start[table.frame_seg[t]]
        prev = np.maximum(t - 3, start)
        clamped += int(np.sum(t - 3 < start))
        b = ld.batch_at(step)
        np.testing.assert_allclose(b["rgb_prev"], table.rgb[prev] / 127.5 - 1, atol=1e-6)
        assert b["depth_prev"].shape == b["depth_cur"].shape
        np.testing.assert_array_equal(b["rgb_cur"], PolicyPairLoader(table, 64, seed=3, k_max=5).batch_at(step)["rgb_cur"])
    assert 0 < clamped < 256  # both cases were drawn
    assert ld.statistics()["motion_offset"] == 3
    assert "rgb_prev" not in PolicyPairLoader(table, 8, seed=3).batch_at(0)  # off by default
    with pytest.raises(ValueError, match="motion_offset must be an integer >= 0"):
        PolicyPairLoader(table, 8, motion_offset=-1)


def test_statistics_cached(dataset, table):
    st = dataset_statistics(table)
    f = os.path.join(dataset, "stats-train.json")
    assert os.path.exists(f)
    assert st["num_episodes"] == N_TRAIN and st["num_steps"] == N_TRAIN * T
    assert len(st["action_mean"]) == 7 and st["depth_min"] <= st["depth_percentiles"]["50.0"] <= st["depth_max"]
    mtime = os.path.getmtime(f)
    assert dataset_statistics(table) == st and os.path.getmtime(f) == mtime
    val = FrameTable.load(dataset, "validation", height=H, width=W)
    ld = PolicyPairLoader(val, 2)  # normalised with the train split's statistics
    assert ld.stats["split"] == "train"


def test_background_depth_is_clipped_before_statistics_and_normalisation(table):
    """Rays that hit nothing read the renderer's far plane (~90 m); they must not swamp the depth
    statistics (they once set the policy's depth mean to 58 m) and must normalise like DEPTH_FAR."""
    import dataclasses

    from clover_jax.data.loaders import DEPTH_FAR, normalize_policy_frames, policy_depth_norm

    depth = table.depth.copy()
    depth[:, :4] = 90.19  # a background band on every frame
    bg = dataclasses.replace(table, depth=depth, fingerprint=table.fingerprint + "-bg")
    st = dataset_statistics(bg, cache=False)
    assert st["depth_far"] == DEPTH_FAR and st["depth_max"] <= DEPTH_FAR and st["depth_raw_max"] > 90
    assert st["depth_far_fraction"] >= 4 / H
    assert st["depth_mean"] < DEPTH_FAR and st["depth_percentiles"]["99.9"] <= DEPTH_FAR
    norm = policy_depth_norm(st)
    _, a = normalize_policy_frames(table.rgb[:2], np.full((2, H, W), 90.19, np.float32), norm)
    _, b = normalize_policy_frames(table.rgb[:2], np.full((2, H, W), DEPTH_FAR, np.float32), norm)
    np.testing.assert_array_equal(a, b)
    pol = PolicyPairLoader(bg, 3, stats=st).batch_at(0)
    assert np.abs(pol["depth_cur"]).max() < 20  # standardised, not 90 m outliers
    clip = PlannerClipLoader(bg, 2, stats=st, encoder=HashEncoder()).batch_at(0)["cond_rgbd"][..., 3]
    assert clip.min() >= -1 and clip.max() <= 1 and np.all(clip[:, :4] == 1.0)
    with pytest.raises(ValueError, match="depth_mean"):
        policy_depth_norm({"depth_std": 1.0})


_KILL_SCRIPT = textwrap.dedent("""
    import sys, time
    from data_pipelines.rlds_dataset import write_split
    from data_pipelines.synthetic_episodes import HashEncoder, synthetic_episodes
    def slow():
        for i, ep in enumerate(synthetic_episodes({n}, height={h}, width={w}, num_steps={t})):
            if i >= {per}:
                time.sleep(0.5)
            yield ep
    write_split(sys.argv[1], "train", slow(), height={h}, width={w}, episodes_per_shard={per},
                encoder=HashEncoder(), progress=False)
""")


def _shards(path):
    return {n: open(os.path.join(path, n), "rb").read() for n in sorted(os.listdir(path)) if ".array_record-" in n
            and not n.startswith(".")}


def test_kill_and_resume_is_byte_identical(tmp_path):
    ref = str(tmp_path / "ref")
    _write(ref)
    part = str(tmp_path / "part")
    script = _KILL_SCRIPT.format(n=N_TRAIN, h=H, w=W, t=T, per=PER_SHARD)
    proc = subprocess.Popen([sys.executable, "-c", script, part], cwd=REPO)
    prog = os.path.join(part, "progress-train.json")
    deadline = time.time() + 60
    try:
        while time.time() < deadline:
            if os.path.exists(prog) and json.load(open(prog))["shards"]:
                break
            assert proc.poll() is None, "writer subprocess exited early"
            time.sleep(0.05)
        else:
            pytest.fail("first shard not written in time")
        time.sleep(0.6)  # into the second shard's episodes
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    state = json.load(open(prog))
    assert not state["complete"] and 1 <= len(state["shards"]) < N_TRAIN // PER_SHARD
    # readers: our loaders refuse the partial split; TFDS sees only completed shards
    with pytest.raises(DatasetFormatError, match="partially written"):
        FrameTable.load(part, "train")
    n_done = sum(s["num_episodes"] for s in state["shards"])
    assert len(tfds.builder_from_directory(part).as_data_source("train")) == n_done
    with open(os.path.join(part, ".tmp-clover_rlds-train.array_record-00009-1"), "wb") as f:
        f.write(b"half a shard")  # a leftover of a killed write is ignored and cleaned up
    w = RLDSWriter(part, "train", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(), progress=False)
    assert w.num_episodes_done == n_done
    summary = w.write(synthetic_episodes(N_TRAIN, height=H, width=W, num_steps=T))
    assert summary["episodes_written"] == N_TRAIN - n_done and summary["episodes_total"] == N_TRAIN
    a, b = _shards(ref), _shards(part)
    assert list(a) == list(b) and all(a[k] == b[k] for k in a)
    assert json.load(open(os.path.join(part, "progress-train.json")))["shards"] == \
        json.load(open(os.path.join(ref, "progress-train.json")))["shards"]
    assert FrameTable.load(part, "train").num_frames == N_TRAIN * T
    # each shard names the host that rendered it (episodes differ between vector extensions)
    from clover_jax.host import host_description

    assert all(sh["host"] == host_description() for sh in state["shards"] + w._prog["shards"])
    # the producer may also leave the done episodes out (after an exception mid-run here)
    skip = str(tmp_path / "skip")

    def failing():
        yield from synthetic_episodes(5, height=H, width=W, num_steps=T)
        raise RuntimeError("producer crashed")

    with pytest.raises(RuntimeError, match="crashed"):
        RLDSWriter(skip, "train", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(),
                   progress=False).write(failing())
    w = RLDSWriter(skip, "train", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(), progress=False)
    assert w.num_episodes_done == 4
    w.write(synthetic_episodes(N_TRAIN, height=H, width=W, num_steps=T, start=w.num_episodes_done))
    assert _shards(skip) == a
    # or re-yield only the last few done ones (generate.py restarts at a batch boundary of a later
    # scene); a done episode after a later done one is a changed order and refused
    tail = str(tmp_path / "tail")
    with pytest.raises(RuntimeError, match="crashed"):
        RLDSWriter(tail, "train", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(),
                   progress=False).write(failing())
    eps = list(synthetic_episodes(N_TRAIN, height=H, width=W, num_steps=T))
    with pytest.raises(DatasetFormatError, match="out of manifest order"):
        RLDSWriter(tail, "train", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(),
                   progress=False).write([eps[3], eps[1]] + eps[4:])
    RLDSWriter(tail, "train", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(),
               progress=False).write(eps[2:])
    assert _shards(tail) == a


def test_errors(tmp_path, dataset):
    missing = str(tmp_path / "nope")
    with pytest.raises(DatasetFormatError, match="does not exist"):
        FrameTable.load(missing, "train")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetFormatError, match="no TFDS metadata"):
        FrameTable.load(str(empty), "train")
    with pytest.raises(DatasetFormatError, match="no split 'test'.*train, validation"):
        FrameTable.load(dataset, "test")
    with pytest.raises(DatasetFormatError, match=r"16x16.*64 was expected"):
        FrameTable.load(dataset, "train", height=64, width=64)
    with pytest.raises(DatasetFormatError, match="already complete"):
        _write(dataset)
    with pytest.raises(DatasetFormatError, match="config"):
        RLDSWriter(dataset, "train", height=H, width=W, episodes_per_shard=3, encoder=HashEncoder())
    with pytest.raises(DatasetFormatError, match="16x16"):
        RLDSWriter(dataset, "extra", height=32, width=32, encoder=HashEncoder())
    bad = synthetic_episode(0, height=H, width=W, num_steps=T)
    bad["depth"] = bad["depth"][:, :8]
    with pytest.raises(EpisodeError, match="'A-0-0': depth has shape"):
        write_split(str(tmp_path / "bad"), "train", [bad], height=H, width=W, encoder=HashEncoder(), progress=False)
    bad = synthetic_episode(0, height=H, width=W, num_steps=T)
    bad["task"] = "fly_away"
    with pytest.raises(EpisodeError, match="unknown task 'fly_away'"):
        write_split(str(tmp_path / "bad2"), "train", [bad], height=H, width=W, encoder=HashEncoder(), progress=False)


def test_scene_signature_is_recorded_and_guards_the_directory(tmp_path):
    from clover_jax.data.loaders import compute_statistics

    path = str(tmp_path / "signed")
    _write(path, "train", n=2, scene_signature="abc123")
    with open(os.path.join(path, "metadata.json")) as f:
        assert json.load(f)["scene_signature"] == "abc123"
    t = FrameTable.load(path, "train", height=H, width=W)
    assert t.scene_signature == "abc123" and compute_statistics(t)["scene_signature"] == "abc123"
    with pytest.raises(DatasetFormatError, match="scene appearance abc123.*rendered with def456"):
        RLDSWriter(path, "validation", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(),
                   scene_signature="def456")
    unsigned = str(tmp_path / "unsigned")
    _write(unsigned, "train", n=2)
    assert FrameTable.load(unsigned, "train", height=H, width=W).scene_signature is None


def test_action_space_is_recorded_and_guards_the_directory(tmp_path):
    from clover_jax.data.loaders import compute_statistics

    space = {"frame": "tool", "pos_scale": 0.07, "rot_scale": 0.2}
    path = str(tmp_path / "tool")
    _write(path, "train", n=2, action_space=space)
    with open(os.path.join(path, "metadata.json")) as f:
        assert json.load(f)["action_space"] == space
    t = FrameTable.load(path, "train", height=H, width=W)
    assert t.action_space == space and compute_statistics(t)["action_space"] == space
    with pytest.raises(DatasetFormatError, match="holds actions in the action space.*cannot add split 'validation'"):
        RLDSWriter(path, "validation", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(),
                   action_space={"frame": "target", "pos_scale": 0.02, "rot_scale": 0.05})
    legacy = str(tmp_path / "legacy")
    _write(legacy, "train", n=2)
    old = FrameTable.load(legacy, "train", height=H, width=W)
    assert old.action_space is None
    with pytest.raises(ValueError, match="action space"):
        FrameTable.concatenate([t, old])
    # goal relabelling: the arm label is the tool-frame action to the goal frame's tool pose
    ld = PolicyPairLoader(t, 16, seed=1, k_max=3, goal_relabel=True)
    rows, ep = ld.sample_ids(0)
    cur = ld.anchors[rows]
    goal = cur + ld.goal_offsets(rows, ep)
    b = ld.batch_at(0)
    want_pos = np.clip((t.robot_obs[goal, 0:3] - t.robot_obs[cur, 0:3]) / 0.07, -1, 1)
    np.testing.assert_allclose(b["action"][:, :3], want_pos, rtol=1e-5, atol=1e-6)
    d = (t.robot_obs[goal, 3:6] - t.robot_obs[cur, 3:6] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(b["action"][:, 3:6], np.clip(d / 0.2, -1, 1), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(b["action"][:, 6], t.action[cur, 6])
    with pytest.raises(ValueError, match="goal_relabel needs tool-frame data"):
        PolicyPairLoader(old, 4, goal_relabel=True)


def test_concatenated_tables_and_the_mixture_loader(dataset, table, tmp_path):
    from clover_jax.configs.policy import get_config
    from clover_jax.data.loaders import policy_data_source

    extra_path = str(tmp_path / "extra" / "1.0.0")
    write_split(extra_path, "train", synthetic_episodes(3, height=H, width=W, num_steps=T, scene="B", seed=7),
                height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder(), progress=False)
    extra = FrameTable.load(extra_path, "train", height=H, width=W)
    cat = FrameTable.concatenate([table, extra])
    n0 = table.num_frames
    assert cat.num_frames == n0 + extra.num_frames and cat.path == table.path
    np.testing.assert_array_equal(cat.rgb[n0:], extra.rgb)
    np.testing.assert_array_equal(cat.robot_obs[:n0], table.robot_obs)
    g0 = len(table.seg_start)
    np.testing.assert_array_equal(cat.seg_start[g0:], extra.seg_start + n0)
    np.testing.assert_array_equal(cat.frame_seg[n0:], extra.frame_seg + g0)
    for g in (0, g0, len(cat.seg_start) - 1):  # every segment keeps its own sentence and embedding
        src, j = (table, g) if g < g0 else (extra, g - g0)
        assert cat.sentences[cat.seg_sentence[g]] == src.sentences[src.seg_sentence[j]]
        np.testing.assert_array_equal(cat.sentence_emb[cat.seg_sentence[g]], src.sentence_emb[src.seg_sentence[j]])
    assert len(set(cat.sentences)) == len(cat.sentences) and cat.fingerprint not in (table.fingerprint, extra.fingerprint)
    other = FrameTable.load(extra_path, "train", height=H, width=W)
    other.scene_signature = "0000"
    with pytest.raises(ValueError, match="scene signature"):
        FrameTable.concatenate([table, other])
    # an unrecorded action space is the legacy one: it mixes with data that records it, not with another
    from clover_jax.envs.env import LEGACY_ACTION_SPACE

    legacy, recorded = (FrameTable.load(extra_path, "train", height=H, width=W) for _ in range(2))
    legacy.action_space, recorded.action_space = None, dict(LEGACY_ACTION_SPACE)
    assert FrameTable.concatenate([legacy, recorded]).num_frames == 2 * extra.num_frames
    recorded.action_space = dict(LEGACY_ACTION_SPACE, frame="tool")
    with pytest.raises(ValueError, match="action space"):
        FrameTable.concatenate([legacy, recorded])
    # the training source: the demonstrations' statistics normalise the mixture, their cache is untouched
    stats_before = dataset_statistics(table)
    c = get_config("tiny")
    c.model.image_size = H
    c.data.path, c.data.extra_train_paths = dataset, extra_path
    src = policy_data_source(c, "train")
    assert src.table.num_frames == cat.num_frames and src.statistics()["extra_paths"] == [extra_path]
    assert src.statistics()["dataset"]["fingerprint"] == table.fingerprint == dataset_statistics(table)["fingerprint"]
    assert src.norm["depth_mean"] == stats_before["depth_mean"]
    assert policy_data_source(c, "eval").table.split == "validation"


def test_held_goal_pairs_take_the_episode_last_frame_as_goal(table, tmp_path):
    """A dataset recorded with pair_goal "last_frame" (data_pipelines.held_goal_dagger) pairs every
    frame with its episode's last frame and keeps the recorded label; mixed with demonstrations,
    `held_goal_repeat` lists its anchors that many times per epoch, and the planner refuses it."""
    path = str(tmp_path / "held")
    _write(path, "train", n=2, pair_goal="last_frame")
    with open(os.path.join(path, "metadata.json")) as f:
        assert json.load(f)["pair_goal"] == "last_frame"
    held = FrameTable.load(path, "train", height=H, width=W)
    assert held.goal_last.all() and not table.goal_last.any()
    mix = FrameTable.concatenate([table, held])
    np.testing.assert_array_equal(mix.goal_last, np.r_[np.zeros(len(table.seg_start), bool),
                                                       np.ones(len(held.seg_start), bool)])
    ld = PolicyPairLoader(mix, 64, seed=2, k_max=3, hold_fraction=0.3, held_goal_repeat=3)
    pairs = lambda tb: int(np.sum(tb.seg_end - tb.seg_start - 1))  # frames with a later frame in their segment
    assert ld.statistics()["held_goal_pairs"] == 3 * pairs(held) and int((~ld.held).sum()) == pairs(table)
    seen_held = 0
    for step in range(int(np.ceil(ld.steps_per_epoch))):
        rows, ep = ld.sample_ids(step)
        t = ld.anchors[rows]
        h = ld.held[rows]
        b = ld.batch_at(step)
        last = mix.seg_end[mix.frame_seg[t]] - 1
        np.testing.assert_array_equal(b["goal_steps"][h], (last - t)[h])  # the episode's last frame, never a hold pair
        np.testing.assert_array_equal(b["action"][h], mix.action[t[h]])
        assert b["goal_steps"][~h].max() <= 3
        seen_held += int(h.sum())
    assert seen_held >= 3 * pairs(held) - 64  # listed three times per epoch (the last batch may wrap)
    # held_goal_gain: the arm label from the frames' tool poses (legacy action space: 0.02 m, 0.05 rad)
    lg = PolicyPairLoader(mix, 64, seed=2, k_max=3, held_goal_gain=0.5)
    rows, ep = lg.sample_ids(0)
    t, h = lg.anchors[rows], lg.held[rows]
    g = t + lg.goal_offsets(rows, ep)
    b = lg.batch_at(0)
    ro = mix.robot_obs
    np.testing.assert_allclose(b["action"][h, :3], np.clip(0.5 * (ro[g[h], 0:3] - ro[t[h], 0:3]) / 0.02, -1, 1),
                               rtol=1e-5, atol=1e-6)
    d = np.angle(np.exp(1j * (ro[g[h], 3:6] - ro[t[h], 3:6])))
    np.testing.assert_allclose(b["action"][h, 3:6], np.clip(0.5 * d / 0.05, -1, 1), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(b["action"][h, 6], mix.action[t[h], 6])
    np.testing.assert_array_equal(b["action"][~h], mix.action[t[~h]])  # demonstrations keep theirs
    assert h.any() and lg.statistics()["held_goal_gain"] == 0.5
    with pytest.raises(ValueError, match="held_goal_gain must be in"):
        PolicyPairLoader(mix, 8, held_goal_gain=1.5)
    with pytest.raises(ValueError, match="held_goal_repeat must be an integer >= 1"):
        PolicyPairLoader(mix, 8, held_goal_repeat=0)
    with pytest.raises(DatasetFormatError, match="held goal"):
        PlannerClipLoader(held, 2, encoder=HashEncoder())
    with pytest.raises(ValueError, match="pair_goal must be None or one of"):
        RLDSWriter(str(tmp_path / "bad"), "train", height=H, width=W, pair_goal="first_frame")
    with pytest.raises(DatasetFormatError, match="pairs frames with goals as last_frame"):
        RLDSWriter(path, "validation", height=H, width=W, episodes_per_shard=PER_SHARD, encoder=HashEncoder())


def test_repeat_tasks_lists_the_pairs_of_matching_segments_that_many_times(table):
    """`repeat_tasks` / `task_repeat` (beyond the paper, off by default) list the anchors of the
    segments whose task name starts with a given prefix task_repeat times per epoch, the others
    once; prefixes that match no task and counts below 1 are clear errors."""
    base = PolicyPairLoader(table, 8, seed=0, k_max=3, prefetch=0)
    name = table.seg_task[0]
    hit_seg = np.array([t.startswith(name) for t in table.seg_task])
    ld = PolicyPairLoader(table, 8, seed=0, k_max=3, prefetch=0, repeat_tasks=name, task_repeat=3)
    hit = hit_seg[table.frame_seg[base.anchors]]
    assert ld.num_anchors == base.num_anchors + 2 * int(hit.sum())
    counts = np.bincount(ld.anchors, minlength=table.num_frames)
    np.testing.assert_array_equal(counts[base.anchors], np.where(hit, 3, 1))
    assert ld.statistics()["repeat_tasks"] == [name] and ld.statistics()["task_repeat"] == 3
    off = PolicyPairLoader(table, 8, seed=0, k_max=3, prefetch=0, repeat_tasks=name, task_repeat=1)
    np.testing.assert_array_equal(off.anchors, base.anchors)
    with pytest.raises(ValueError, match="match no task name"):
        PolicyPairLoader(table, 8, repeat_tasks="fly_to_the_moon", task_repeat=2)
    with pytest.raises(ValueError, match="task_repeat must be an integer >= 1"):
        PolicyPairLoader(table, 8, repeat_tasks=name, task_repeat=0)
    absent = next(t for t in TASK_NAMES if not any(s.startswith(t) for s in table.seg_task))
    with pytest.raises(DatasetFormatError, match="no segment's task starts with"):
        PolicyPairLoader(table, 8, repeat_tasks=absent, task_repeat=2)


def test_retrieval_planner_finds_a_clip_in_its_own_table_through_a_desk_colour_change(table):
    """RetrievalPlanner (eval_planner --retrieval, ablation_planner=retrieval): a clip's start frame
    shown to a planner over the table it came from retrieves a clip with the same features, whose
    plan is that clip's own future; a uniform colour shift leaves the features as they are (the desk
    colour drops out); a task without clips is an error, or a copy-frame plan when allowed."""
    import types

    import jax
    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import Observed, RetrievalPlanner, retrieval_features
    from clover_jax.data.loaders import denormalize_planner_frames
    from clover_jax.envs import tasks

    with pytest.raises(ValueError, match="no training clip of task"):
        RetrievalPlanner(table, num_frames=3, stride=2)
    with pytest.warns(UserWarning, match="copy-frame plans"):
        planner = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False)
    assert planner.tasks_without_clips and set(planner.tasks_without_clips).isdisjoint(table.seg_task)
    ld = PlannerClipLoader(table, 6, seed=3, num_frames=3, stride=2, encoder=HashEncoder(), stats=None)
    assert planner.num_clips == ld.num_anchors
    # an evaluation report names the frames plans come from, directly or through a refining planner
    from experiments.evaluate import lookup_data_identity

    ident = {"path": "p", "fingerprint": table.fingerprint, "num_steps": table.num_frames,
             "num_segments": len(table.seg_start)}
    assert lookup_data_identity(planner, "p") == ident
    assert lookup_data_identity(types.SimpleNamespace(retrieval=planner), "p") == ident
    assert lookup_data_identity(types.SimpleNamespace(retrieval=None), "p") is None
    with pytest.warns(UserWarning, match="copy-frame plans"):
        tails = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, tail_clips=True)
    assert tails.num_clips == PlannerClipLoader(table, 6, num_frames=3, stride=2, encoder=HashEncoder(),
                                                tail_clips=True).num_anchors > planner.num_clips
    rows, _ = ld.sample_ids(0)
    clips = ld.clips_at(rows)
    np.testing.assert_array_equal(clips["frames_rgbd"], ld.batch_at(0)["frames_rgbd"])
    tids = jnp.asarray([tasks.task_index(table.seg_task[s]) for s in table.frame_seg[ld.anchors[rows]]], jnp.int32)
    rgb, depth = denormalize_planner_frames(clips["cond_rgbd"], planner.norm)
    now = Observed(obs={"rgb": jnp.asarray(rgb), "depth": jnp.asarray(depth)})
    got = np.asarray(jax.jit(planner.neighbours)(planner.params, tids, jnp.asarray(clips["cond_rgbd"])))
    feats = np.asarray(planner.params["feats"])
    np.testing.assert_allclose(feats[got], feats[rows], atol=1e-5)  # a twin start frame may be found instead
    exact = got == rows
    assert exact.any()
    plan = jax.jit(planner.plan)(planner.params, tids, now)
    assert plan["rgb"].shape == rgb.shape[:1] + (3,) + rgb.shape[1:] and plan["rgb"].dtype == jnp.uint8
    t_rgb, t_d = denormalize_planner_frames(clips["frames_rgbd"], planner.norm)
    np.testing.assert_allclose(np.asarray(plan["rgb"])[exact].astype(int), t_rgb[exact].astype(int), atol=1)
    np.testing.assert_allclose(np.asarray(plan["depth"])[exact], t_d[exact], atol=1e-3)
    shifted = clips["cond_rgbd"] + np.float32(0.1) * np.array([1, -1, 1, 0], np.float32)
    np.testing.assert_allclose(retrieval_features(shifted), retrieval_features(clips["cond_rgbd"]), atol=1e-5)
    absent = next(i for i, t in enumerate(tasks.TASK_NAMES) if t not in set(table.seg_task))
    copy = jax.jit(planner.plan)(planner.params, jnp.full_like(tids, absent), now)
    np.testing.assert_array_equal(np.asarray(copy["rgb"]), np.repeat(np.asarray(rgb)[:, None], 3, axis=1))
    with pytest.raises(ValueError, match="anchor rows"):
        ld.clips_at(np.array([ld.num_anchors]))
    with pytest.raises(ValueError, match="px frames"):
        planner.plan(planner.params, tids, types.SimpleNamespace(obs={"rgb": jnp.zeros((6, 8, 8, 3), jnp.uint8),
                                                                      "depth": jnp.ones((6, 8, 8))}))


def test_a_subtasks_first_plans_look_up_only_fitting_clips(table):
    """fitting_first_steps (beyond the paper): over a tail-clip table, a plan made within the
    subtask's first N steps (the planner memory, steps since the subtask began, below N) never
    takes a clip that does not fit its segment, even when its own conditioning frame is the query;
    later plans do find that tail clip. The memory starts at 0 and counts steps; the switch is
    refused without tail clips and for a negative or fractional N."""
    import warnings

    import jax
    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import Observed, RetrievalPlanner
    from clover_jax.data.loaders import denormalize_planner_frames, normalize_planner_frames
    from clover_jax.envs import tasks

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ret = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, tail_clips=True,
                               fitting_first_steps=2)
        with pytest.raises(ValueError, match="needs tail_clips"):
            RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, fitting_first_steps=2)
        for bad in (-1, 1.5, True):
            with pytest.raises(ValueError, match="non-negative integer"):
                RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, tail_clips=True,
                                 fitting_first_steps=bad)
    assert ret.has_memory and 0 < ret.num_fitting_clips < ret.num_clips
    fits = np.asarray(ret.params["fits"])
    tail_rows = np.flatnonzero(~fits)[:4]
    anchors = np.asarray(ret.params["cond"])[tail_rows]
    tids = jnp.asarray(np.asarray(ret.params["task"])[tail_rows])
    cond = normalize_planner_frames(table.rgb[anchors], table.depth[anchors], ret.norm)
    rgb, depth = denormalize_planner_frames(cond, ret.norm)
    now = Observed(obs={"rgb": jnp.asarray(rgb), "depth": jnp.asarray(depth)})
    memory = ret.init_memory(tids, now)
    np.testing.assert_array_equal(np.asarray(memory), 0)
    early = np.asarray(jax.jit(ret._nearest)(ret.params, tids, jnp.asarray(cond), None, ret.fitting_only(memory))[0])
    assert fits[early].all()
    assert (np.asarray(ret.params["task"])[early] == np.asarray(tids)).all()
    later = ret.update_memory(ret.update_memory(memory, now), now)
    np.testing.assert_array_equal(np.asarray(later), 2)
    found = np.asarray(jax.jit(ret._nearest)(ret.params, tids, jnp.asarray(cond), None, ret.fitting_only(later))[0])
    feats = np.asarray(ret.params["feats"])
    np.testing.assert_allclose(feats[found], feats[tail_rows], atol=1e-5)  # itself (or a twin frame)
    first = jax.jit(ret.plan)(ret.params, tids, now, None, memory)
    nb = ret._frames(ret.params, ret.params["fut"][early]) - ret._frames(ret.params, ret.params["cond"][early])[:, None]
    want = denormalize_planner_frames(jnp.clip(jnp.asarray(cond)[:, None] + nb, -1, 1), ret.norm)[0]
    np.testing.assert_allclose(np.asarray(first["rgb"]).astype(int), np.asarray(want).astype(int), atol=1)
    assert ret.fitting_only(None) is None


def test_block_shift_moves_the_clips_change_by_its_blocks_offset(table):
    """block_shift (beyond the paper): shift_frames moves frames by whole pixels with zeros where
    they come from outside; with the object term, "full" moves every frame of the nearest clip's
    change by the offset between the query's block and the clip's, "ramp" frame k by k / K of it;
    without a block seen in both frames nothing moves. Bad settings are refused."""
    import warnings

    import jax
    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import (TASK_BLOCK, RetrievalPlanner, block_centroids,
                                                      check_lookup_options, shift_frames)
    from clover_jax.envs import layout, scene

    x = np.zeros((1, 2, 5, 6, 1), np.float32)
    x[0, :, 1, 2] = 1.0
    got = np.asarray(shift_frames(jnp.asarray(x), jnp.asarray([[[2, -1], [-3, 0]]], jnp.int32)))
    assert got[0, 0, 3, 1, 0] == 1.0 and got[0, 0].sum() == 1.0
    assert got[0, 1].sum() == 0.0  # moved out of the image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        planners = {m: RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, object_weight=1e6,
                                        block_shift=m) for m in ("off", "full", "ramp")}
        for bad, msg in ((dict(block_shift="full"), "needs object_weight"),
                         (dict(block_shift="up", object_weight=1.0), "must be one of")):
            with pytest.raises(ValueError, match=msg):
                RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, **bad)
    with pytest.raises(ValueError, match="unknown retrieval lookup option"):
        check_lookup_options({"block_weight": 1.0})
    off = planners["off"]
    h = off.image_size
    task_of = np.asarray(off.params["task"])
    tid = next(t for t in np.unique(task_of) if TASK_BLOCK[t] >= 0 and (task_of == t).sum() > 1)
    b = TASK_BLOCK[tid]
    rows = np.flatnonzero(task_of == tid)
    query_row, target = rows[0], rows[-1]
    qframe = np.asarray(off._frames(off.params, off.params["cond"][query_row][None])).copy()
    qframe[0, 4:6, 6:8, :3] = np.asarray(scene.BLOCK_RGBA[layout.BLOCKS[b]][:3]) * 2 - 1  # the block, painted in
    qframe = jnp.asarray(qframe)
    qc, qs = block_centroids(qframe)
    assert bool(qs[0, b])
    # the target clip's block sits 2 rows above and 1 column right of the query's; the others far off
    bc, bs = np.asarray(off.params["block_centre"]).copy(), np.asarray(off.params["block_seen"]).copy()
    bc[rows, b], bs[rows, b] = (0.0, 0.0), True
    bc[target, b] = np.asarray(qc[0, b]) + np.asarray([-2.0, 1.0]) / h
    params = dict(off.params, block_centre=jnp.asarray(bc), block_seen=jnp.asarray(bs))
    ids = jnp.asarray([tid], jnp.int32)
    assert int(jax.jit(off.neighbours)(params, ids, qframe)[0]) == target
    base = jax.jit(off.change)(params, ids, qframe)
    assert float(jnp.abs(base).max()) > 0
    full = jax.jit(planners["full"].change)(params, ids, qframe)
    np.testing.assert_allclose(np.asarray(full), np.asarray(shift_frames(base, jnp.asarray([[[2, -1]] * 3]))), atol=1e-6)
    ramp = jax.jit(planners["ramp"].change)(params, ids, qframe)  # round(k / 3 * (2, -1)): (1, 0), (1, -1), (2, -1)
    np.testing.assert_allclose(np.asarray(ramp), np.asarray(shift_frames(base, jnp.asarray([[[1, 0], [1, -1], [2, -1]]]))),
                               atol=1e-6)
    # a task that names no block is left where it is
    other = next(t for t in np.unique(task_of) if TASK_BLOCK[t] < 0)
    oframe = off._frames(off.params, off.params["cond"][np.flatnonzero(task_of == other)[0]][None])
    oid = jnp.asarray([other], jnp.int32)
    np.testing.assert_allclose(np.asarray(jax.jit(planners["full"].change)(params, oid, oframe)),
                               np.asarray(jax.jit(off.change)(params, oid, oframe)), atol=1e-6)


def test_hand_shift_looks_up_the_block_as_seen_from_the_hand_and_moves_the_change_onto_the_hand(table):
    """block_shift "hand" (beyond the paper): hand_centroid finds the hand's cyan bar (not the blue
    block); the object term then compares the task's block relative to the hand, so the lookup takes
    the clip whose block sits where the query's does as seen from its hand (not the clip whose block
    sits at the query's block in the image), and the clip's change moves by the hand's offset, so
    the clip's arm starts on the current arm."""
    import warnings

    import jax
    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import TASK_BLOCK, RetrievalPlanner, block_centroids, hand_centroid, shift_frames
    from clover_jax.envs import layout, scene

    n = 16
    rgb = np.full((1, n, n, 3), 0.7, np.float32)
    rgb[0, 2:4, 3:7] = np.asarray(scene.HAND_RGBA[:3])
    rgb[0, 10:12, 10:12] = np.asarray(scene.BLOCK_RGBA["blue"][:3])
    frames = np.concatenate([rgb * 2 - 1, np.zeros((1, n, n, 1), np.float32)], -1)
    hc, hs = hand_centroid(frames)
    assert bool(hs[0]) and not bool(hand_centroid(frames[:, 8:])[1][0])
    np.testing.assert_allclose(hc[0], [3.0 / n, 5.0 / n], atol=1e-6)
    assert bool(block_centroids(frames)[1][0, 1])  # the block is still the blue block, the bar is not

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hand = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, object_weight=1e6,
                                block_shift="hand")
    planners = {"hand": hand, "full": hand.with_lookup(block_shift="full")}  # one table for both
    h = hand.image_size
    task_of = np.asarray(hand.params["task"])
    tid = next(t for t in np.unique(task_of) if TASK_BLOCK[t] >= 0 and (task_of == t).sum() > 2)
    b = TASK_BLOCK[tid]
    rows = np.flatnonzero(task_of == tid)
    query_row, decoy, target = rows[0], rows[1], rows[-1]
    qframe = np.asarray(hand._frames(hand.params, hand.params["cond"][query_row][None])).copy()
    qframe[0, 4:6, 6:8, :3] = np.asarray(scene.BLOCK_RGBA[layout.BLOCKS[b]][:3]) * 2 - 1
    qframe[0, 1:3, 1:5, :3] = np.asarray(scene.HAND_RGBA[:3]) * 2 - 1  # the hand, painted in
    qframe = jnp.asarray(qframe)
    qb, qh = np.asarray(block_centroids(qframe)[0][0, b]), np.asarray(hand_centroid(qframe)[0][0])
    assert bool(hand_centroid(qframe)[1][0])
    bc, bs = np.asarray(hand.params["block_centre"]).copy(), np.asarray(hand.params["block_seen"]).copy()
    hcs, hss = np.asarray(hand.params["hand_centre"]).copy(), np.asarray(hand.params["hand_seen"]).copy()
    bc[rows, b], bs[rows, b], hcs[rows], hss[rows] = (0.0, 0.0), True, (0.95, 0.95), True
    bc[decoy, b] = qb  # the block where the query's is, the hand far from it
    bc[target, b], hcs[target] = qb + np.asarray([-2.0, 1.0]) / h, qh + np.asarray([-2.0, 1.0]) / h
    params = dict(hand.params, block_centre=jnp.asarray(bc), block_seen=jnp.asarray(bs),
                  hand_centre=jnp.asarray(hcs), hand_seen=jnp.asarray(hss))
    ids = jnp.asarray([tid], jnp.int32)
    assert int(jax.jit(planners["full"].neighbours)(params, ids, qframe)[0]) == decoy
    assert int(jax.jit(hand.neighbours)(params, ids, qframe)[0]) == target
    base = (hand._frames(params, params["fut"][target][None]) - hand._frames(params, params["cond"][target][None])[:, None])
    got = jax.jit(hand.change)(params, ids, qframe)
    np.testing.assert_allclose(np.asarray(got), np.asarray(shift_frames(base, jnp.asarray([[[2, -1]] * 3]))), atol=1e-6)


def test_match_holding_looks_up_a_clip_in_the_episodes_grasp_phase(table):
    """match_holding (beyond the paper): holding_of reads the hand's state from robot_obs (closed
    command, fingers apart); the lookup then takes the nearest clip whose hand holds exactly when
    the episode's does, and one of the other phase only when the task has none in its own; a plan
    without robot_obs, or a hinted planner's table with it, is refused."""
    import warnings

    import jax
    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import Observed, RetrievalPlanner, check_lookup_options
    from clover_jax.envs.layout import GRIPPER_ACTION, GRIPPER_WIDTH

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False)
        held = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, match_holding=True)
    ro = np.zeros((3, 15), np.float32)
    ro[:, GRIPPER_ACTION], ro[:, GRIPPER_WIDTH] = [-1.0, -1.0, 1.0], [0.05, 0.001, 0.08]
    states = Observed(obs={"robot_obs": jnp.asarray(ro)})
    np.testing.assert_array_equal(np.asarray(held.holding_of(states)), [True, False, False])  # on a block; on nothing; open
    assert plain.holding_of(states) is None
    task_of = np.asarray(plain.params["task"])
    tid = next(t for t in np.unique(task_of) if (task_of == t).sum() > 2)
    rows = np.flatnonzero(task_of == tid)
    q = jnp.asarray(plain._frames(plain.params, plain.params["cond"][rows[0]][None]))
    ids = jnp.asarray([tid], jnp.int32)
    nearest = int(jax.jit(plain.neighbours)(plain.params, ids, q)[0])
    for phase in (True, False):
        hold = np.zeros(len(task_of), bool)
        hold[rows] = not phase
        hold[rows[-1]] = phase  # the one clip of the task in the episode's phase
        params = dict(held.params, holding=jnp.asarray(hold))
        got = int(jax.jit(held.neighbours)(params, ids, q, holding=jnp.asarray([phase]))[0])
        assert got == rows[-1], (phase, got)
        hold[rows] = not phase  # none in its phase: the nearest of the other
        params = dict(held.params, holding=jnp.asarray(hold))
        assert int(jax.jit(held.neighbours)(params, ids, q, holding=jnp.asarray([phase]))[0]) == nearest
    rgb, depth = (np.asarray(v) for v in (table.rgb[:1], table.depth[:1]))
    with pytest.raises(ValueError, match="robot_obs"):
        held.plan(held.params, ids, Observed(obs={"rgb": jnp.asarray(rgb), "depth": jnp.asarray(depth)}))
    with pytest.raises(ValueError, match="needs whether each episode's hand holds"):
        held.neighbours(held.params, ids, q)
    with pytest.raises(ValueError, match="hinted planner"):
        held.hint_fn(True)
    with pytest.raises(ValueError, match="match_holding must be"):
        check_lookup_options({"match_holding": "yes"})


def test_block_centroids_find_each_block_by_its_colour_and_the_lookup_weighs_them(table):
    """object_weight (beyond the paper): block_centroids finds each block's centre from colour
    alone, under shading and beside other colours, and says when a block is not seen; with a
    large weight the lookup takes, among a task's clips, the one whose block sits where the query's
    does, and with weight 0 it ignores the blocks. Bad weights are refused."""
    import warnings

    import jax
    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import (TASK_BLOCK, RetrievalPlanner, block_centroids,
                                                      object_cost)
    from clover_jax.envs import scene, tasks

    n = 16
    rgb = np.full((2, n, n, 3), 0.7, np.float32) * np.array([1.0, 0.97, 0.9], np.float32)  # a desk
    rgb[0, 2:5, 10:13] = 0.6 * np.asarray(scene.BLOCK_RGBA["red"][:3])  # shaded red, rows 2-4, cols 10-12
    rgb[0, 8:10, 1:3] = np.asarray(scene.BLOCK_RGBA["pink"][:3])
    rgb[0, 12:14, 12:14] = (0.65, 0.45, 0.30)  # the drawer's wood is not a block
    frames = np.concatenate([rgb * 2 - 1, np.zeros((2, n, n, 1), np.float32)], -1)
    centre, seen = block_centroids(frames)
    np.testing.assert_array_equal(seen, [[True, False, True], [False, False, False]])
    np.testing.assert_allclose(centre[0, 0], [3.5 / n, 11.5 / n], atol=1e-6)
    np.testing.assert_allclose(centre[0, 2], [9.0 / n, 2.0 / n], atol=1e-6)
    cj, sj = block_centroids(jnp.asarray(frames))
    np.testing.assert_allclose(np.asarray(cj), centre, atol=1e-6)
    cost = np.asarray(object_cost(jnp.asarray([[0.1, 0.2], [0.5, 0.5]]), jnp.asarray([True, False]),
                                  jnp.asarray([[[0.1, 0.5], [0.3, 0.3]]] * 2), jnp.asarray([[True, False]] * 2)))
    np.testing.assert_allclose(cost, [[0.09, 0.5], [0.5, 0.0]], atol=1e-6)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        heavy = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, object_weight=1e6)
        plain = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False)
        for bad in (-1.0, float("nan"), True):
            with pytest.raises(ValueError, match="object_weight"):
                RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, object_weight=bad)
    assert "block_centre" in heavy.params and "block_centre" not in plain.params  # built only when used
    task_of = np.asarray(heavy.params["task"])
    tid = next(t for t in np.unique(task_of) if TASK_BLOCK[t] >= 0)
    rows = np.flatnonzero(task_of == tid)
    assert len(rows) > 1, tasks.TASK_NAMES[tid]
    b = TASK_BLOCK[tid]
    # every clip of the task sees its block in the top-left corner but one, which sees it where the query does
    target, query_row = rows[len(rows) // 2], rows[0]
    qframe = heavy._frames(heavy.params, heavy.params["cond"][query_row][None])
    qc, qs = block_centroids(qframe)
    bc = np.asarray(heavy.params["block_centre"]).copy()
    bs = np.asarray(heavy.params["block_seen"]).copy()
    bc[rows, b], bs[rows, b] = (0.0, 0.0), True
    if bool(qs[0, b]):
        bc[target, b] = np.asarray(qc[0, b])
    else:
        bs[target, b] = False
    params = dict(heavy.params, block_centre=jnp.asarray(bc), block_seen=jnp.asarray(bs))
    ids = jnp.asarray([tid], jnp.int32)
    assert int(jax.jit(heavy.neighbours)(params, ids, qframe)[0]) == target
    feats = np.asarray(plain.params["feats"])
    got = int(jax.jit(plain.neighbours)(dict(plain.params, block_centre=params["block_centre"],
                                             block_seen=params["block_seen"]), ids, qframe)[0])
    np.testing.assert_allclose(feats[got], feats[query_row], atol=1e-5)  # itself (or a twin frame)


def test_retrieval_hints_leave_a_clips_own_segment_out(table):
    """The planner's retrieval hint (model.hint): over its own table a clip's nearest neighbour is
    the clip itself unless its segment is excluded, as the training loader does; then the hint is
    another segment's change of the same task, or zeros when the task has no other segment; the
    loader's batches carry it as hint_rgbd [B, K, H, W, 4]."""
    import warnings

    import jax
    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import RetrievalPlanner
    from clover_jax.envs import tasks

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ret = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False)
    ld = PlannerClipLoader(table, 6, seed=3, num_frames=3, stride=2, encoder=HashEncoder(), stats=None, prefetch=0,
                           hints=ret.hint_fn(exclude_own_segment=True))
    rows, _ = ld.sample_ids(0)
    batch = ld.batch_at(0)
    assert batch["hint_rgbd"].shape == batch["frames_rgbd"].shape and batch["hint_rgbd"].dtype == np.float32
    seg = table.frame_seg[ld.anchors[rows]]
    tids = jnp.asarray([tasks.task_index(table.seg_task[s]) for s in seg], jnp.int32)
    cond = jnp.asarray(batch["cond_rgbd"])
    own = np.asarray(jax.jit(ret.neighbours)(ret.params, tids, cond))
    feats = np.asarray(ret.params["feats"])
    np.testing.assert_allclose(feats[own], feats[rows], atol=1e-5)  # without exclusion: itself (or a twin)
    other = np.asarray(jax.jit(ret.neighbours)(ret.params, tids, cond, jnp.asarray(seg, jnp.int32)))
    clip_seg, clip_task = np.asarray(ret.params["seg"]), np.asarray(ret.params["task"])
    has_other = np.array([((clip_task == t) & (clip_seg != s)).any() for t, s in zip(np.asarray(tids), seg)])
    assert has_other.any()
    assert (clip_seg[other[has_other]] != seg[has_other]).all()
    assert (clip_task[other[has_other]] == np.asarray(tids)[has_other]).all()
    expect = np.asarray(ret._frames(ret.params, ret.params["fut"][other])) - np.asarray(
        ret._frames(ret.params, ret.params["cond"][other]))[:, None]
    np.testing.assert_allclose(batch["hint_rgbd"][has_other], expect[has_other], atol=1e-5)
    assert not batch["hint_rgbd"][~has_other].any()
    # another split's clips: segment ids are ignored, the nearest clip of the task is taken
    free = ret.hint_fn(exclude_own_segment=False)(batch["cond_rgbd"], np.asarray(tids), seg)
    np.testing.assert_allclose(free, np.asarray(jax.jit(ret.change)(ret.params, tids, cond)), atol=1e-6)


def test_the_policy_configs_lookup_defaults_are_the_lookups():
    from clover_jax.configs.policy import get_config as policy_config
    from clover_jax.control.retrieval_planner import LOOKUP_DEFAULTS

    for preset in ("tiny", "cpu", "paper"):
        assert dict(policy_config(preset).data.lookup) == LOOKUP_DEFAULTS, preset


def test_lookup_goals_show_the_lookups_plan_frame_from_another_demonstration(table):
    """LookupGoals (beyond the paper): for every frame, the nearest clip of the same task from
    another segment, its plan frame rendered as RetrievalPlanner renders a plan (the same frames as
    `change` with the frame's own segment excluded), cached beside the data; PolicyPairLoader swaps
    that share of goal images for them, keeping labels, and reports it. Bad settings are refused."""
    import glob
    import warnings

    import jax.numpy as jnp

    from clover_jax.control.retrieval_planner import LookupGoals, RetrievalPlanner, lookup_goal_index
    from clover_jax.data.loaders import denormalize_planner_frames, normalize_planner_frames, normalize_policy_frames
    from clover_jax.envs.tasks import task_index

    for f in glob.glob(os.path.join(table.path, "lookup-goals-train-*.npz")):
        os.remove(f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tiny data lacks most tasks
        goals = LookupGoals(table, {"object_weight": 1.0}, plan_frame=2, num_frames=3, stride=2, progress=False)
        planner = RetrievalPlanner(table, num_frames=3, stride=2, require_all_tasks=False, object_weight=1.0)
    idx, seg = goals.index, table.frame_seg
    t = np.flatnonzero(idx["found"])
    assert 0 < len(t) and goals.steps == 4
    seg_task = np.asarray(table.seg_task)
    assert (seg[idx["cond"][t]] != seg[t]).all() and (seg_task[seg[idx["cond"][t]]] == seg_task[seg[t]]).all()
    np.testing.assert_array_equal(idx["fut"][t], np.minimum(idx["cond"][t] + 4, table.seg_end[seg[idx["cond"][t]]] - 1))
    for u in np.flatnonzero(~idx["found"]):  # nothing to find: no other segment of the task has a clip
        clip_segs = np.asarray(planner.params["seg"])[np.asarray(planner.params["task"]) == task_index(seg_task[seg[u]])]
        assert set(clip_segs.tolist()) <= {int(seg[u])}
    ts = t[:: max(1, len(t) // 7)]
    cur = normalize_planner_frames(table.rgb[ts], table.depth[ts], planner.norm)
    ids = jnp.asarray([task_index(x) for x in seg_task[seg[ts]]], jnp.int32)
    change = planner.change(planner.params, ids, jnp.asarray(cur), exclude_seg=jnp.asarray(seg[ts], jnp.int32))
    want_rgb, want_depth = denormalize_planner_frames(np.clip(cur + np.asarray(change)[:, 1], -1.0, 1.0), planner.norm)
    got_rgb, got_depth = goals.frames(ts)
    np.testing.assert_array_equal(got_rgb, want_rgb)
    np.testing.assert_allclose(got_depth, want_depth, atol=1e-5)
    assert float(np.abs(got_rgb.astype(int) - table.rgb[ts]).max()) > 0  # a change, not the frame itself

    files = glob.glob(os.path.join(table.path, "lookup-goals-train-*.npz"))
    assert len(files) == 1
    before = os.path.getmtime(files[0])
    again = lookup_goal_index(planner, table, plan_frame=2, progress=False)
    assert os.path.getmtime(files[0]) == before
    for k in idx:
        np.testing.assert_array_equal(again[k], idx[k])
    import clover_jax.control.retrieval_planner as rp

    def no_table(*a, **kw):
        raise AssertionError("a cache hit must not build the lookup table")

    real = rp.RetrievalPlanner
    rp.RetrievalPlanner = no_table
    try:  # the same goals from the cache alone, without building the lookup table
        cached = LookupGoals(table, {"object_weight": 1.0}, plan_frame=2, num_frames=3, stride=2, progress=False)
    finally:
        rp.RetrievalPlanner = real
    for k in idx:
        np.testing.assert_array_equal(cached.index[k], idx[k])
    np.testing.assert_array_equal(cached.frames(ts)[0], got_rgb)
    with pytest.raises(ValueError, match="plan_frame must be"):
        lookup_goal_index(planner, table, plan_frame=4, progress=False)

    plain = PolicyPairLoader(table, 16, seed=0, k_max=2)
    loader = PolicyPairLoader(table, 16, seed=0, k_max=2, lookup_goal_fraction=0.5, lookup_goals=goals)
    rows, ep = loader.sample_ids(0)
    look = loader.lookup_goal_mask(rows, ep)
    assert look.any() and (~look).any()
    b, p = loader.batch_at(0), plain.batch_at(0)
    np.testing.assert_array_equal(b["action"], p["action"])
    np.testing.assert_array_equal(b["rgb_goal"][~look], p["rgb_goal"][~look])
    np.testing.assert_array_equal(b["goal_steps"][look], np.minimum(4, loader.to_end[rows][look]))
    want_rgb, want_depth = normalize_policy_frames(*goals.frames(loader.anchors[rows][look]), loader.norm)
    np.testing.assert_array_equal(b["rgb_goal"][look], want_rgb)
    np.testing.assert_allclose(b["depth_goal"][look], want_depth, atol=1e-6)
    stats = json.loads(json.dumps(loader.statistics()))
    assert stats["lookup_goal_fraction"] == 0.5 and stats["lookup_goals"]["plan_frame"] == 2
    with pytest.raises(ValueError, match="lookup_goal_fraction must be"):
        PolicyPairLoader(table, 16, lookup_goal_fraction=1.0, lookup_goals=goals)
    with pytest.raises(ValueError, match="needs lookup_goals"):
        PolicyPairLoader(table, 16, lookup_goal_fraction=0.5)


def test_retrieval_planner_looks_up_clips_in_several_datasets(dataset, tmp_path):
    """retrieval_data "A,B" (evaluate.py): the lookup's table is the union of both train splits, and
    its identity in reports is the union's; an empty entry, a dataset named twice or no path is refused."""
    import warnings

    from clover_jax.control.retrieval_planner import dataset_paths, retrieval_planner_from_dataset

    other = str(tmp_path / "more" / "1.0.0")
    _write(other, "train", n=2, scene="B")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # tasks without clips get copy-frame plans
        one, two = (retrieval_planner_from_dataset(p, H, num_frames=3, stride=2) for p in (dataset, other))
    with pytest.warns(UserWarning, match=f"in '{dataset},{other}' \\(train\\)"):  # the warning names the union
        both = retrieval_planner_from_dataset(f"{dataset}, {other}", H, num_frames=3, stride=2)
    assert both.num_clips == one.num_clips + two.num_clips
    assert both.table_identity["num_steps"] == one.table_identity["num_steps"] + two.table_identity["num_steps"]
    assert both.table_identity["num_segments"] == one.table_identity["num_segments"] + two.table_identity["num_segments"]
    union = FrameTable.concatenate([FrameTable.load(p, "train", height=H, width=W) for p in (dataset, other)])
    assert both.table_identity["fingerprint"] == union.fingerprint != one.table_identity["fingerprint"]
    np.testing.assert_array_equal(np.asarray(both.params["task"]),
                                  np.concatenate([np.asarray(one.params["task"]), np.asarray(two.params["task"])]))
    assert dataset_paths(f" {dataset} ,{other}") == [dataset, other]
    for bad, why in [("", "needs a dataset path"), (f"{dataset},,{other}", "empty entry"),
                     (f"{dataset},{dataset}", "twice")]:
        with pytest.raises(ValueError, match=why):
            retrieval_planner_from_dataset(bad, H, num_frames=3, stride=2)
