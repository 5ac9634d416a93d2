"""Training loaders over the RLDS demonstration dataset: planner clips and policy pairs.

Pipeline: a split is decoded once, sequentially, through TFDS's array_record data source into a
:class:`FrameTable` (all frames of all episodes in flat numpy arrays, plus segment bounds); the
loaders then sample index sets and gather from it. Gathering from memory is ~3 orders of
magnitude faster than decoding one episode record per sample (which a grain / data-source map
over per-episode records would do; see benchmarks/loader_throughput.py), so no worker processes
are needed on a 2-core machine. Memory: (3 + 4) bytes per pixel per frame, i.e. 28 KB per 64x64
frame, ~1.7 GB per 1k episodes of 60 steps. A background thread prefetches batches.

Sampling is a pure function of (seed, step): sample position p = step * B + b belongs to epoch
p // N (N = number of anchors); each epoch is a fresh permutation of the anchors drawn from
``np.random.default_rng([seed, epoch])``. So iterators are infinite, run in epochs, restart at
any step (``batches_from(step)``, needed to resume training), and are repeatable for a seed.

Planner clips (:class:`PlannerClipLoader`): an anchor is a frame t of a task segment [s, e); the
clip is the conditioning frame t and K frames t + j * stride, j = 1..K. Anchors are
t in [s, max(s, e - 1 - K * stride)], so windows lie inside one segment; a segment shorter than
K * stride + 1 frames has the single anchor s and frame indices past e - 1 are clamped to e - 1
(the last frame of the segment is repeated: the scene after success stays still).

Policy pairs (:class:`PolicyPairLoader`): an anchor is a frame t with t + 1 still inside its
segment; k is uniform in [1, min(k_max, e - 1 - t)] (drawn per sample and epoch), the goal is
frame t + k and the action is action[t]. With `hold_fraction` h > 0 (beyond the paper's recipe)
a share h of the samples are *hold* pairs instead: goal = current frame (k = 0) and the 6-D arm
label zero (the gripper label as recorded), which means "stay" in the tool action frame. With
`goal_relabel` (beyond the paper's recipe; tool-frame data only) the 6-D arm label is the action
that puts the target at the goal frame's tool pose: (tcp[t + k] - tcp[t]) / pos_scale and the
wrapped euler difference / rot_scale, clipped to [-1, 1], instead of the expert's recorded action
(which points at its waypoint, beyond the goal frame). With `motion_offset` d > 0 (beyond the
paper's recipe; the IDM's model.motion_offset) a pair also holds the frame max(t - d, s), s the
segment's first frame: the controller starts every subtask with an empty history the same way.
A segment of a dataset whose metadata records pair_goal "last_frame" (data_pipelines.held_goal_dagger)
pairs every frame with the segment's last frame instead, with its recorded (already relabelled)
action; `held_goal_repeat` r lists those anchors r times per epoch. No hold pair and no goal
relabelling applies to them. With `held_goal_gain` g > 0 their arm label is recomputed from what
the frames show instead: g * (the goal's tool pose - the current tool pose) / the action scales
(the angle wrapped), clipped to [-1, 1]; the recorded label counts from the env's commanded
target, which the frames do not show. With `empty_grasp_fraction` f > 0 (beyond the paper's
recipe; for an IDM whose gripper head reads the opening) a share f of the pairs whose goal frame
shows the fingers apart (on a block or open: wider than HOLD_MIN_WIDTH) say the fingers have
closed on nothing instead: their current opening is drawn in [0, EMPTY_GRASP_MAX_OPENING) and
their gripper label is "open", the retry a hand that missed or dropped its block must make.
Demonstrations rarely show that state (the expert shuts its hand on nothing for pushes, sliders,
the drawer and buttons, whose goals show the hand shut too), so without it such a head learns to
keep a missed grasp shut forever.

Normalisation (statistics of the *train* split by default, cached in ``stats-<split>.json``):
  * RGB: uint8 / 127.5 - 1, in [-1, 1].
  * Depth is first clipped at DEPTH_FAR (2 m; the background reads the renderer's far plane).
  * Planner depth: a fixed metric range [d_lo, d_hi] = train-split depth percentiles 0.1 / 99.9,
    mapped linearly to [-1, 1] and clipped. Chosen over the official release's per-clip min-max
    because a fixed map keeps depth metric (the same value means the same distance in every clip,
    depth RMSE is in one unit, and planned depth can be mapped back to metres for the policy),
    while per-clip min-max rescales every clip differently and blows up sensor noise in flat clips.
  * Policy depth: (depth - depth_mean) / depth_std (:func:`normalize_policy_frames`; the interface of clover_jax.data.synthetic
    that experiments/train_policy.py consumes).
"""
from __future__ import annotations

import hashlib
import os
import queue
import threading
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from clover_jax.data.rlds_format import (PAIR_GOALS, ROBOT_OBS_DIM, DatasetFormatError, open_split, read_json,
                                         write_json_atomic)
from clover_jax.envs.layout import GRIPPER_ACTION, GRIPPER_MAX_WIDTH, GRIPPER_WIDTH, HOLD_MIN_WIDTH, TCP_EULER, TCP_POS

STATS_VERSION = 3
DEPTH_PERCENTILES = (0.1, 1.0, 5.0, 50.0, 95.0, 99.0, 99.9)
# Depth beyond this many metres is clipped to it before any statistic or normalisation. The scene
# has no floor, so rays that miss everything read the renderer's far plane (~90 m): about 60% of
# the static camera's pixels at 64 px, while every surface lies within 0.7-1.9 m. Unclipped, the
# background dominated the moments (mean 58 m, std 43 m) and squeezed the whole workspace into
# 0.03 standard deviations of the policy's depth input.
DEPTH_FAR = 2.0


def _text(v) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


@dataclass
class FrameTable:
    """Every frame of one split, decoded, in flat arrays (N frames, E episodes, G segments, S sentences).

    rgb        uint8   [N, H, W, 3]
    depth      float32 [N, H, W]     metres
    action     float32 [N, 7]
    robot_obs  float32 [N, 15]   proprioception as recorded (clover_jax.envs.layout); training
                                 targets only (the policies never see it as an input)
    frame_seg  int32   [N]           segment of each frame
    seg_start, seg_end  int64 [G]    global frame range [start, end) of each segment
    seg_sentence int32 [G]           index into `sentences` of each segment's instruction
    seg_task   list[str] [G]
    sentences  list[str] [S]         unique instructions, in first-seen order
    sentence_emb float32 [S, 384]    the stored (pooled) language_embedding of each sentence
    episode_ids list[str] [E]; episode_scene list[str] [E]
    fingerprint: sha256 over the split's shard hashes (identifies the data for caches)
    scene_signature: the appearance signature the frames were rendered with (metadata.json;
        None for data that predates it or was not rendered from the scenes)
    action_space: the env action space the actions were taken in (metadata.json; None for data
        that predates it: the legacy target frame, clover_jax.envs.env.LEGACY_ACTION_SPACE)
    seg_goal_last bool [G] (None: all False): the segment's policy pairs take its last frame as
        every frame's goal (metadata "pair_goal" = "last_frame", data_pipelines.held_goal_dagger)
        instead of frame t + k
    """

    path: str
    split: str
    height: int
    width: int
    rgb: np.ndarray
    depth: np.ndarray
    action: np.ndarray
    robot_obs: np.ndarray
    frame_seg: np.ndarray
    seg_start: np.ndarray
    seg_end: np.ndarray
    seg_sentence: np.ndarray
    seg_task: list
    sentences: list
    sentence_emb: np.ndarray
    episode_ids: list
    episode_scene: list
    fingerprint: str
    scene_signature: str | None = None
    action_space: dict | None = None
    seg_goal_last: np.ndarray | None = None

    @property
    def goal_last(self) -> np.ndarray:
        """seg_goal_last as a bool array [G] (all False when unset)."""
        if self.seg_goal_last is None:
            return np.zeros(len(self.seg_start), bool)
        return np.asarray(self.seg_goal_last, bool)

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    @classmethod
    def load(cls, path: str, split: str, *, height: int | None = None, width: int | None = None,
             require_complete: bool = True, progress: bool = False) -> "FrameTable":
        """Decode split `split` of the dataset in `path` (errors: see rlds_format.open_split)."""
        source, meta = open_split(path, split, height=height, width=width, require_complete=require_complete)
        pair_goal = meta.get("pair_goal")
        if pair_goal is not None and pair_goal not in PAIR_GOALS:
            raise DatasetFormatError(f"{path!r} records pair_goal {pair_goal!r}; this reader knows {PAIR_GOALS}")
        prog = meta["splits"][split]
        H, W = int(meta["height"]), int(meta["width"])
        n_eps = len(source)
        n_frames = sum(s["num_steps"] for s in prog["shards"])
        rgb = np.empty((n_frames, H, W, 3), np.uint8)
        depth = np.empty((n_frames, H, W), np.float32)
        action = np.empty((n_frames, 7), np.float32)
        robot_obs = np.empty((n_frames, ROBOT_OBS_DIM), np.float32)
        frame_seg = np.empty((n_frames,), np.int32)
        seg_start, seg_end, seg_sentence, seg_task = [], [], [], []
        sentences: dict[str, int] = {}
        emb: list[np.ndarray] = []
        ids, scenes = [], []
        it = range(n_eps)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, unit="ep", desc=f"decode {split}")
        f = 0
        for i in it:
            ex = source[i]
            md = ex["episode_metadata"]
            steps = list(ex["steps"])
            T = len(steps)
            if f + T > n_frames:
                raise DatasetFormatError(f"{path!r} split {split!r}: episodes hold more steps than the manifest says")
            for t, st in enumerate(steps):
                rgb[f + t] = st["observation"]["rgb"]
                depth[f + t] = st["observation"]["depth"]
                action[f + t] = st["action"]
                robot_obs[f + t] = st["observation"]["robot_obs"]
            bounds = [int(b) for b in md["task_boundaries"]] + [T]
            tasks = [_text(x) for x in md["tasks"]]
            for g, (b0, b1) in enumerate(zip(bounds[:-1], bounds[1:])):
                sent = _text(steps[b0]["language_instruction"])
                if sent not in sentences:
                    sentences[sent] = len(sentences)
                    emb.append(np.asarray(steps[b0]["language_embedding"], np.float32))
                frame_seg[f + b0:f + b1] = len(seg_start)
                seg_start.append(f + b0)
                seg_end.append(f + b1)
                seg_sentence.append(sentences[sent])
                seg_task.append(tasks[g])
            ids.append(_text(md["episode_id"]))
            scenes.append(_text(md["scene"]))
            f += T
        if f != n_frames:
            raise DatasetFormatError(f"{path!r} split {split!r}: read {f} steps, manifest lists {n_frames}")
        fp = hashlib.sha256("".join(s["sha256"] for s in prog["shards"]).encode()).hexdigest()
        return cls(path=path, split=split, height=H, width=W, rgb=rgb, depth=depth, action=action,
                   robot_obs=robot_obs, frame_seg=frame_seg, seg_start=np.asarray(seg_start, np.int64), seg_end=np.asarray(seg_end, np.int64),
                   seg_sentence=np.asarray(seg_sentence, np.int32), seg_task=seg_task, sentences=list(sentences),
                   sentence_emb=np.stack(emb), episode_ids=ids, episode_scene=scenes, fingerprint=fp,
                   scene_signature=meta.get("scene_signature"), action_space=meta.get("action_space"),
                   seg_goal_last=np.full(len(seg_start), pair_goal == "last_frame") if pair_goal else None)

    @classmethod
    def concatenate(cls, tables: list["FrameTable"]) -> "FrameTable":
        """One table holding the frames of `tables` in order (e.g. demonstrations plus expert-relabelled
        on-policy data). Path and split are the first table's (its statistics normalise the mixture);
        the fingerprint hashes all fingerprints. Tables of another resolution or scene appearance
        raise ValueError."""
        if not tables:
            raise ValueError("FrameTable.concatenate needs at least one table")
        first = tables[0]
        if len(tables) == 1:
            return first
        from clover_jax.envs.env import recorded_action_space

        def space(tb):  # the env's one reading of an unrecorded space: the legacy target frame
            return recorded_action_space({"action_space": tb.action_space})

        for tb in tables[1:]:
            if (tb.height, tb.width) != (first.height, first.width):
                raise ValueError(f"cannot mix {tb.path!r} ({tb.height}x{tb.width}) with {first.path!r} "
                                 f"({first.height}x{first.width}): the resolutions differ")
            if tb.scene_signature != first.scene_signature:
                raise ValueError(f"cannot mix {tb.path!r} (scene signature {tb.scene_signature}) with {first.path!r} "
                                 f"({first.scene_signature}): the frames were rendered from different scenes")
            if space(tb) != space(first):
                raise ValueError(f"cannot mix {tb.path!r} (action space {tb.action_space}) with {first.path!r} "
                                 f"({first.action_space}): the actions mean different motions")
        sentences: dict[str, int] = {}
        emb, seg_sentence, offsets = [], [], np.cumsum([0] + [tb.num_frames for tb in tables])
        seg_counts = np.cumsum([0] + [len(tb.seg_start) for tb in tables])
        for tb in tables:
            remap = []
            for j, sent in enumerate(tb.sentences):
                if sent not in sentences:
                    sentences[sent] = len(sentences)
                    emb.append(tb.sentence_emb[j])
                remap.append(sentences[sent])
            seg_sentence.append(np.asarray(remap, np.int32)[tb.seg_sentence])
        cat = lambda name: np.concatenate([getattr(tb, name) for tb in tables])
        fp = hashlib.sha256("".join(tb.fingerprint for tb in tables).encode()).hexdigest()
        return cls(path=first.path, split=first.split, height=first.height, width=first.width,
                   rgb=cat("rgb"), depth=cat("depth"), action=cat("action"), robot_obs=cat("robot_obs"),
                   frame_seg=np.concatenate([tb.frame_seg + seg_counts[i] for i, tb in enumerate(tables)]).astype(np.int32),
                   seg_start=np.concatenate([tb.seg_start + offsets[i] for i, tb in enumerate(tables)]),
                   seg_end=np.concatenate([tb.seg_end + offsets[i] for i, tb in enumerate(tables)]),
                   seg_sentence=np.concatenate(seg_sentence), seg_task=sum((list(tb.seg_task) for tb in tables), []),
                   sentences=list(sentences), sentence_emb=np.stack(emb),
                   episode_ids=sum((list(tb.episode_ids) for tb in tables), []),
                   episode_scene=sum((list(tb.episode_scene) for tb in tables), []), fingerprint=fp,
                   scene_signature=first.scene_signature, action_space=first.action_space,
                   seg_goal_last=(np.concatenate([tb.goal_last for tb in tables])
                                  if any(tb.seg_goal_last is not None for tb in tables) else None))


def compute_statistics(table: FrameTable) -> dict:
    """Dataset statistics (JSON-able): action mean/std/min/max [7], depth min/max/mean/std/percentiles, counts.

    Depth figures are of the depth clipped at DEPTH_FAR (``depth_far``; ``depth_far_fraction`` is
    the share of pixels at or beyond it, ``depth_raw_max`` the unclipped maximum). Moments are exact
    (float64 accumulation, in chunks); percentiles use every pixel of every 4th frame.
    """
    d = table.depth
    n = d.size
    s1 = s2 = 0.0
    n_far = 0
    raw_max, d_min, d_max = -np.inf, np.inf, -np.inf
    for i in range(0, d.shape[0], 4096):
        raw = d[i:i + 4096]
        raw_max = max(raw_max, float(raw.max()))
        c = np.minimum(raw, np.float32(DEPTH_FAR), dtype=np.float64)
        s1 += float(c.sum())
        s2 += float(np.square(c).sum())
        n_far += int(np.count_nonzero(raw >= DEPTH_FAR))
        d_min, d_max = min(d_min, float(c.min())), max(d_max, float(c.max()))
    mean = s1 / n
    sub = np.minimum(d[::4].ravel(), np.float32(DEPTH_FAR))
    pct = np.percentile(sub, DEPTH_PERCENTILES)
    a = table.action.astype(np.float64)
    seg_len = table.seg_end - table.seg_start
    tasks: dict[str, int] = {}
    for t in table.seg_task:
        tasks[t] = tasks.get(t, 0) + 1
    scenes: dict[str, int] = {}
    for s in table.episode_scene:
        scenes[s] = scenes.get(s, 0) + 1
    return {
        "version": STATS_VERSION, "split": table.split, "fingerprint": table.fingerprint,
        "scene_signature": table.scene_signature,
        "action_space": table.action_space,
        "height": table.height, "width": table.width,
        "num_episodes": len(table.episode_ids), "num_steps": table.num_frames, "num_segments": int(len(seg_len)),
        "segment_length": {"min": int(seg_len.min()), "max": int(seg_len.max()), "mean": float(seg_len.mean())},
        "segments_per_task": dict(sorted(tasks.items())), "episodes_per_scene": dict(sorted(scenes.items())),
        "num_sentences": len(table.sentences),
        "action_mean": a.mean(0).tolist(), "action_std": a.std(0).tolist(),
        "action_min": a.min(0).tolist(), "action_max": a.max(0).tolist(),
        "depth_far": float(DEPTH_FAR), "depth_far_fraction": n_far / n, "depth_raw_max": raw_max,
        "depth_min": d_min, "depth_max": d_max, "depth_mean": mean,
        "depth_std": float(np.sqrt(max(s2 / n - mean * mean, 0.0))),
        "depth_percentiles": {str(p): float(v) for p, v in zip(DEPTH_PERCENTILES, pct)},
    }


def dataset_statistics(table: FrameTable, *, cache: bool = True) -> dict:
    """Statistics of `table`, cached as ``stats-<split>.json`` beside the data (recomputed when the
    data changed, i.e. the fingerprint differs; a read-only directory just skips the cache)."""
    p = os.path.join(table.path, f"stats-{table.split}.json")
    if cache:
        old = read_json(p)
        if old and old.get("fingerprint") == table.fingerprint and old.get("version") == STATS_VERSION:
            return old
    stats = compute_statistics(table)
    if cache:
        try:
            write_json_atomic(p, stats)
        except OSError:
            pass
    return stats


class _IndexedLoader:
    """Shared epoch/permutation/prefetch machinery; subclasses define anchors and `_gather`."""

    def __init__(self, table: FrameTable, batch_size: int, seed: int, prefetch: int):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.table, self.batch_size, self.seed, self.prefetch = table, int(batch_size), int(seed), int(prefetch)
        self._perm_cache: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()

    @property
    def num_anchors(self) -> int:
        return int(len(self.anchors))

    @property
    def steps_per_epoch(self) -> float:
        return self.num_anchors / self.batch_size

    def _epoch(self, e: int) -> np.ndarray:
        """Epoch e's permutation of anchor rows (cached for the 2 most recent epochs)."""
        with self._lock:
            p = self._perm_cache.get(e)
            if p is None:
                p = np.random.default_rng([self.seed, e]).permutation(self.num_anchors)
                self._perm_cache[e] = p
                for k in sorted(self._perm_cache)[:-2]:
                    del self._perm_cache[k]
            return p

    def sample_ids(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(anchor rows [B], epochs [B]) of batch `step`."""
        pos = int(step) * self.batch_size + np.arange(self.batch_size)
        ep, i = pos // self.num_anchors, pos % self.num_anchors
        rows = np.empty(self.batch_size, np.int64)
        for e in np.unique(ep):
            m = ep == e
            rows[m] = self._epoch(int(e))[i[m]]
        return rows, ep

    def batch_at(self, step: int) -> dict:
        """The batch of step `step`: a pure function of (data, seed, step)."""
        rows, ep = self.sample_ids(step)
        return self._gather(rows, ep)

    def batches_from(self, start_step: int = 0) -> Iterator[dict]:
        """Infinite iterator: item n is batch_at(start_step + n); a background thread prefetches."""
        if self.prefetch <= 0:
            step = int(start_step)
            while True:
                yield self.batch_at(step)
                step += 1
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()

        def work():
            step = int(start_step)
            try:
                while not stop.is_set():
                    item = self.batch_at(step)
                    while not stop.is_set():
                        try:
                            q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            pass
                    step += 1
            except BaseException as e:  # surface errors in the consumer
                q.put(e)

        th = threading.Thread(target=work, daemon=True, name=f"{type(self).__name__}-prefetch")
        th.start()
        try:
            while True:
                item = q.get()
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            th.join(timeout=5)

    def __iter__(self):
        return self.batches_from(0)


def _check_stats(stats: dict, table: FrameTable, keys) -> dict:
    missing = [k for k in keys if k not in stats]
    if missing:
        raise ValueError(f"normalisation statistics lack {missing} (pass dataset_statistics(...) output)")
    return stats


def _norm_stats(table: FrameTable, stats: dict | None, norm_split: str | None) -> dict:
    """Statistics used for normalisation: given `stats`, else those of split `norm_split` of the same
    dataset (default train; the table's own split when that does not exist)."""
    if stats is not None:
        return stats
    if norm_split and norm_split != table.split and os.path.exists(os.path.join(table.path, f"progress-{norm_split}.json")):
        cached = read_json(os.path.join(table.path, f"stats-{norm_split}.json"))
        if cached and cached.get("version") == STATS_VERSION:
            return cached
        return dataset_statistics(FrameTable.load(table.path, norm_split, height=table.height, width=table.width))
    return dataset_statistics(table)


def policy_depth_norm(stats: dict) -> dict:
    """The policy's depth normalisation {depth_mean, depth_std, depth_far} from a statistics dict
    (dataset_statistics output, or a checkpoint's dataset_stats). Statistics without depth_far
    (synthetic data) get no clip (depth_far None)."""
    missing = [k for k in ("depth_mean", "depth_std") if k not in stats]
    if missing:
        raise ValueError(f"normalisation statistics lack {missing} (pass dataset_statistics(...) output or a "
                         "checkpoint's dataset_stats)")
    far = stats.get("depth_far")
    return {"depth_mean": float(stats["depth_mean"]), "depth_std": float(max(float(stats["depth_std"]), 1e-6)),
            "depth_far": None if far is None else float(far)}


def _unit_rgb_and_clipped_depth(rgb, depth, depth_far):
    """Shared first step of the policy's and the planner's normalisation: (xp, rgb as float32 in
    [-1, 1], depth float32 clipped at depth_far (None: no clip)); xp is numpy or jax.numpy."""
    xp = _jnp() if _is_jax(rgb) or _is_jax(depth) else np
    rgb_n = xp.asarray(rgb).astype(xp.float32) * xp.float32(1 / 127.5) - xp.float32(1.0)
    d = xp.asarray(depth, dtype=xp.float32)
    if depth_far is not None:
        d = xp.minimum(d, xp.float32(depth_far))
    return xp, rgb_n, d


def normalize_policy_frames(rgb: np.ndarray, depth: np.ndarray, norm: dict) -> tuple[np.ndarray, np.ndarray]:
    """Frames as the policy sees them: the normalisation of :class:`PolicyPairLoader` batches.

    rgb uint8 [..., H, W, 3] -> float32 in [-1, 1] (x / 127.5 - 1); depth metres [..., H, W] ->
    float32 [..., H, W, 1] = (min(depth, depth_far) - depth_mean) / depth_std, in float32 arithmetic.
    `norm` is :func:`policy_depth_norm` output (or any dict it accepts). Works on numpy and jax arrays
    (the closed-loop controller normalises env observations with it inside jit).
    """
    n = policy_depth_norm(norm)
    xp, rgb_n, d = _unit_rgb_and_clipped_depth(rgb, depth, n["depth_far"])
    return rgb_n, _policy_depth(xp, d, n)


def _policy_depth(xp, d, n: dict):
    """Depth in metres [..., H, W], already clipped at depth_far -> the policy's [..., H, W, 1]."""
    return ((d - xp.float32(n["depth_mean"])) / xp.float32(n["depth_std"]))[..., None]


def planner_depth_norm(stats: dict) -> dict:
    """The planner's fixed metric depth map {depth_lo, depth_hi, depth_far} from a statistics dict
    (dataset_statistics output, a PlannerClipLoader's statistics(), or a planner checkpoint's
    dataset_stats): [depth_lo, depth_hi] = the train split's depth percentiles 0.1 / 99.9."""
    if "depth_lo" in stats and "depth_hi" in stats:
        lo, hi, far = float(stats["depth_lo"]), float(stats["depth_hi"]), stats.get("depth_far")
    else:
        src = stats.get("dataset", stats)
        if "depth_percentiles" not in src:
            raise ValueError("normalisation statistics lack depth_percentiles (pass dataset_statistics(...) output "
                             "or a planner checkpoint's dataset_stats)")
        lo, hi = float(src["depth_percentiles"]["0.1"]), float(src["depth_percentiles"]["99.9"])
        far = src.get("depth_far")
    if not hi > lo:
        hi = lo + 1e-3
    return {"depth_lo": lo, "depth_hi": hi, "depth_far": None if far is None else float(far)}


def normalize_planner_frames(rgb, depth, norm: dict):
    """Frames as the planner sees them: rgb uint8 [..., H, W, 3], depth metres [..., H, W] ->
    float32 RGB-D [..., H, W, 4] in [-1, 1] (depth clipped at depth_far, then mapped linearly from
    [depth_lo, depth_hi] and clipped). numpy or jax arrays."""
    n = planner_depth_norm(norm)
    xp, rgb_n, d = _unit_rgb_and_clipped_depth(rgb, depth, n["depth_far"])
    d = (d - xp.float32(n["depth_lo"])) * xp.float32(2.0 / (n["depth_hi"] - n["depth_lo"])) - xp.float32(1.0)
    return xp.concatenate([rgb_n, xp.clip(d, -1.0, 1.0)[..., None]], axis=-1)


def denormalize_planner_frames(rgbd, norm: dict):
    """Inverse of normalize_planner_frames: [..., H, W, 4] in [-1, 1] -> (rgb uint8 [..., H, W, 3],
    depth float32 metres [..., H, W]). numpy or jax arrays."""
    xp, x, depth = _planner_rgb_and_metres(rgbd, norm)
    return xp.round((x[..., :3] + 1.0) * 127.5).astype(xp.uint8), depth


def _planner_rgb_and_metres(rgbd, norm: dict):
    """(xp, rgbd clipped to [-1, 1] as float32, its depth channel in metres [..., H, W])."""
    n = planner_depth_norm(norm)
    xp = _jnp() if _is_jax(rgbd) else np
    x = xp.clip(xp.asarray(rgbd, dtype=xp.float32), -1.0, 1.0)
    depth = (x[..., 3] + 1.0) * xp.float32(0.5 * (n["depth_hi"] - n["depth_lo"])) + xp.float32(n["depth_lo"])
    return xp, x, depth


def planner_to_policy_frames(rgbd, planner_norm: dict, policy_norm: dict):
    """Planner-normalised RGB-D [..., H, W, 4] in [-1, 1] -> the policy's (rgb [..., H, W, 3] in
    [-1, 1], depth [..., H, W, 1]) without a round trip through uint8, so gradients pass (the
    planner's embedding loss). Same result as normalize_policy_frames(*denormalize_planner_frames(x))
    up to the uint8 rounding of RGB. numpy or jax arrays."""
    n = policy_depth_norm(policy_norm)
    xp, x, d = _planner_rgb_and_metres(rgbd, planner_norm)
    if n["depth_far"] is not None:
        d = xp.minimum(d, xp.float32(n["depth_far"]))
    return x[..., :3], _policy_depth(xp, d, n)


def _is_jax(x) -> bool:
    return type(x).__module__.startswith("jax")  # jax.Array or a tracer; numpy needs no jax import


def _jnp():
    import jax.numpy as jnp

    return jnp


def planner_clip_anchors(table: FrameTable, num_frames: int, stride: int, tail: bool = False) -> np.ndarray:
    """Global frame indices int64 [N] where a planner clip may start: every frame of a segment whose
    K = num_frames frames at `stride` fit before the segment's last frame, or the segment's first
    frame when none does. tail=True (beyond the paper): every frame of a segment but its last (the
    first, for a one-frame segment), so clips also start in the task's last K * stride frames and
    end on its final frame repeated (`planner_clip_frames` clamps): the motion of a task's end,
    which the fitting clips never show (half the frames of the CPU dataset's segments)."""
    span = int(num_frames) * int(stride)
    if tail:
        starts = [np.arange(s, max(s + 1, e - 1)) for s, e in zip(table.seg_start, table.seg_end)]
    else:
        starts = [np.arange(s, max(s, e - 1 - span) + 1) for s, e in zip(table.seg_start, table.seg_end)]
    return np.concatenate(starts).astype(np.int64)


def planner_clip_frames(table: FrameTable, anchors: np.ndarray, num_frames: int, stride: int) -> np.ndarray:
    """Frame indices int64 [N, K] of the clips starting at `anchors`: t + j * stride, j = 1..K,
    clamped to the segment's last frame."""
    anchors = np.asarray(anchors, np.int64)
    last = table.seg_end[table.frame_seg[anchors]] - 1
    return np.minimum(anchors[:, None] + int(stride) * np.arange(1, int(num_frames) + 1)[None], last[:, None])


class PlannerClipLoader(_IndexedLoader):
    """Batches of planner clips (see module docstring).

    Batch dict (numpy):
      cond_rgbd    float32 [B, H, W, 4]     conditioning frame: RGB in [-1, 1], depth in [-1, 1]
      frames_rgbd  float32 [B, K, H, W, 4]  frames t + j * stride, j = 1..K
      lang_tokens  float32 [B, L, 384]      encoder token states of the segment's instruction
      lang_mask    bool    [B, L]
      lang_pooled  float32 [B, 384]         encoder pooled vector
      hint_rgbd    float32 [B, K, H, W, 4]  with `hints` only: a retrieval hint (clover_jax.models.planner)
    Args:
      table: a FrameTable; batch_size: B; seed: sampling seed; num_frames: K; stride: frame stride.
      hints: hints(cond_rgbd [B, H, W, 4], task_ids int [B], segments int [B]) -> [B, K, H, W, 4]
        (`RetrievalPlanner.hint_fn`; segments are the clips' segment ids in `table`).
      encoder: `.encode(list[str])` -> dict(tokens, mask, pooled) (default: project MiniLM).
      tail_clips: clips also start in each segment's last K * stride frames (`planner_clip_anchors`).
      stats / norm_split: normalisation statistics (default: the train split's).
    """

    def __init__(self, table: FrameTable, batch_size: int, *, seed: int = 0, num_frames: int = 8, stride: int = 5,
                 encoder: Any = None, stats: dict | None = None, norm_split: str | None = "train", prefetch: int = 4,
                 hints: Any = None, tail_clips: bool = False):
        super().__init__(table, batch_size, seed, prefetch)
        self.hints = hints
        if hints is not None:
            from clover_jax.envs import tasks

            self.seg_task_id = np.asarray([tasks.task_index(t) for t in table.seg_task], np.int32)
        if table.goal_last.any():
            raise DatasetFormatError(f"{table.path!r} pairs frames with a held goal (pair_goal 'last_frame'): "
                                     "its episodes are policy relabelling data, not videos for the planner")
        if num_frames < 1 or stride < 1:
            raise ValueError(f"num_frames and stride must be >= 1, got {num_frames}, {stride}")
        self.num_frames, self.stride = int(num_frames), int(stride)
        self.anchors = planner_clip_anchors(table, self.num_frames, self.stride, tail=tail_clips)
        self.stats = _check_stats(_norm_stats(table, stats, norm_split), table, ("depth_percentiles",))
        self.norm = planner_depth_norm(self.stats)
        self.depth_lo, self.depth_hi = self.norm["depth_lo"], self.norm["depth_hi"]
        if encoder is None:
            from data_pipelines.rlds_dataset import default_encoder

            encoder = default_encoder()
        enc = encoder.encode(list(table.sentences))
        self.lang_tokens = np.asarray(enc["tokens"], np.float32)
        self.lang_mask = np.asarray(enc["mask"], bool)
        self.lang_pooled = np.asarray(enc["pooled"], np.float32)

    def statistics(self) -> dict:
        return {"source": "rlds_planner_clips", "path": self.table.path, "split": self.table.split,
                "num_frames": self.num_frames, "stride": self.stride, "depth_range": [self.depth_lo, self.depth_hi],
                **self.norm, "image_size": self.table.height, "seed": self.seed, "dataset": self.stats}

    def clips_at(self, rows: np.ndarray) -> dict:
        """The clips of anchor rows `rows` [N] (indices into `anchors`), as a batch dict."""
        rows = np.asarray(rows, np.int64)
        if rows.ndim != 1 or (rows.size and (rows.min() < 0 or rows.max() >= self.num_anchors)):
            raise ValueError(f"anchor rows must be a 1-D array in [0, {self.num_anchors}), got shape {rows.shape}")
        return self._gather(rows, np.zeros_like(rows))

    def _rgbd(self, idx: np.ndarray) -> np.ndarray:
        return normalize_planner_frames(self.table.rgb[idx], self.table.depth[idx], self.norm)

    def _gather(self, rows: np.ndarray, epochs: np.ndarray) -> dict:
        t = self.anchors[rows]
        seg = self.table.frame_seg[t]
        fut = planner_clip_frames(self.table, t, self.num_frames, self.stride)
        sent = self.table.seg_sentence[seg]
        B, K, H, W = len(t), self.num_frames, self.table.height, self.table.width
        out = {"cond_rgbd": self._rgbd(t), "frames_rgbd": self._rgbd(fut.ravel()).reshape(B, K, H, W, 4),
               "lang_tokens": self.lang_tokens[sent], "lang_mask": self.lang_mask[sent],
               "lang_pooled": self.lang_pooled[sent]}
        if self.hints is not None:
            hint = np.asarray(self.hints(out["cond_rgbd"], self.seg_task_id[seg], seg.astype(np.int32)), np.float32)
            if hint.shape != (B, K, H, W, 4):
                raise ValueError(f"hints returned {hint.shape}, expected {(B, K, H, W, 4)}")
            out["hint_rgbd"] = hint
        return out


class PolicyPairLoader(_IndexedLoader):
    """Batches of policy pairs; the batch interface of clover_jax.data.synthetic / train_policy:

      rgb_cur, rgb_goal      float32 [B, H, W, 3] in [-1, 1]
      depth_cur, depth_goal  float32 [B, H, W, 1]  (depth - depth_mean) / depth_std
      action                 float32 [B, 7]        action at the current frame (as recorded); with
                             gripper_label "goal" its gripper entry is the command in force at the
                             goal frame instead (`goal_gripper_label`)
      lang_emb               float32 [B, 384]      stored language_embedding of the segment
      goal_steps             float32 [B]           k, the goal's offset in steps
      gripper_open_cur, gripper_open_goal  float32 [B]  recorded gripper opening width of the
                             current / goal frame over its maximum (0 closed .. 1 open); targets of
                             the optional gripper-state probe loss; the input of an IDM with
                             model.gripper_opening_input (the current frame's only; redrawn for
                             empty-grasp pairs)
      tool_pose_cur, tool_pose_goal  float32 [B, POSE_TARGET_DIM]  tool_pose_target (pose read-out)
      holding_cur, holding_goal  float32 [B]  holding_target, 1 = the hand holds an object (holding
                             read-out); training-only targets like the two above
      rgb_prev, depth_prev   (motion_offset > 0 only) the frame max(t - motion_offset, segment start)
    With lookup_goal_fraction > 0 (beyond the paper, training split only) that share of the pairs
    shows as goal the lookup's plan frame from the current frame (`lookup_goals`, a LookupGoals over
    this table) instead of the demonstration's own future; goal_steps and the goal's training-only
    targets (opening, tool pose, holding) are then those of the demonstration's frame that many
    steps ahead (LookupGoals.steps, at most the segment's end), the action label unchanged.
    Also has `statistics()` (JSON-able; saved in checkpoints) and `batch_at(step)`.
    """

    def __init__(self, table: FrameTable, batch_size: int, *, seed: int = 0, k_max: int = 5,
                 stats: dict | None = None, norm_split: str | None = "train", prefetch: int = 4,
                 extra_paths: tuple = (), hold_fraction: float = 0.0, goal_relabel: bool = False,
                 motion_offset: int = 0, held_goal_repeat: int = 1, held_goal_gain: float = 0.0,
                 repeat_tasks: tuple = (), task_repeat: int = 1, gripper_label: str = "step",
                 empty_grasp_fraction: float = 0.0, lookup_goal_fraction: float = 0.0, lookup_goals=None):
        super().__init__(table, batch_size, seed, prefetch)
        if not (np.isfinite(lookup_goal_fraction) and 0.0 <= float(lookup_goal_fraction) < 1.0):
            raise ValueError(f"lookup_goal_fraction must be in [0, 1) (0: off), got {lookup_goal_fraction!r}")
        if lookup_goal_fraction and lookup_goals is None:
            raise ValueError("lookup_goal_fraction > 0 needs lookup_goals (a clover_jax.control.retrieval_planner."
                             "LookupGoals over this table)")
        if lookup_goals is not None and len(lookup_goals.found) != table.num_frames:
            raise ValueError(f"lookup_goals index {len(lookup_goals.found)} frames, the table holds {table.num_frames}: "
                             "they must be built over this very table")
        self.lookup_goal_fraction = float(lookup_goal_fraction)
        self.lookup_goals = lookup_goals if self.lookup_goal_fraction else None
        self.gripper_label = check_gripper_label(gripper_label)
        if not (np.isfinite(empty_grasp_fraction) and 0.0 <= float(empty_grasp_fraction) < 1.0):
            raise ValueError(f"empty_grasp_fraction must be in [0, 1) (0: off), got {empty_grasp_fraction!r}")
        self.empty_grasp_fraction = float(empty_grasp_fraction)
        if k_max < 1:
            raise ValueError(f"k_max must be >= 1, got {k_max}")
        self.motion_offset = check_motion_offset(motion_offset)
        if not 0.0 <= float(hold_fraction) < 1.0:
            raise ValueError(f"hold_fraction must be in [0, 1), got {hold_fraction}")
        self.k_max = int(k_max)
        self.hold_fraction = float(hold_fraction)
        self.goal_relabel = bool(goal_relabel)
        if self.goal_relabel:
            space = table.action_space or {}
            if space.get("frame") != "tool":
                raise ValueError(f"goal_relabel needs tool-frame data (actions relative to the tool's pose); {table.path!r} "
                                 f"records the action space {space or 'none (the legacy target frame)'}")
        if isinstance(held_goal_repeat, bool) or int(held_goal_repeat) != held_goal_repeat or held_goal_repeat < 1:
            raise ValueError(f"held_goal_repeat must be an integer >= 1, got {held_goal_repeat!r}")
        self.held_goal_repeat = int(held_goal_repeat)
        if not (np.isfinite(held_goal_gain) and 0.0 <= float(held_goal_gain) <= 1.0):
            raise ValueError(f"held_goal_gain must be in [0, 1] (0: the recorded labels), got {held_goal_gain!r}")
        self.held_goal_gain = float(held_goal_gain)
        if self.held_goal_gain or self.goal_relabel:
            from clover_jax.envs.env import recorded_action_space

            space = recorded_action_space({"action_space": table.action_space})
            self._scales = (float(space["pos_scale"]), float(space["rot_scale"]))
        last = table.seg_end[table.frame_seg] - 1
        anchors = np.nonzero(np.arange(table.num_frames) < last)[0].astype(np.int64)
        held = table.goal_last[table.frame_seg[anchors]]
        if self.held_goal_repeat > 1 and held.any():
            anchors = np.concatenate([anchors[~held]] + [anchors[held]] * self.held_goal_repeat)
        self.repeat_tasks, self.task_repeat = check_task_repeat(repeat_tasks, task_repeat)
        if self.repeat_tasks and self.task_repeat > 1:
            seg_hit = np.array([t.startswith(self.repeat_tasks) for t in table.seg_task], bool)
            hit = seg_hit[table.frame_seg[anchors]]
            if not hit.any():
                raise DatasetFormatError(f"{table.path!r} split {table.split!r}: no segment's task starts with "
                                         f"any of repeat_tasks {list(self.repeat_tasks)}")
            anchors = np.concatenate([anchors] + [anchors[hit]] * (self.task_repeat - 1))
        self.anchors = anchors
        self.held = table.goal_last[table.frame_seg[self.anchors]]  # goal = the segment's last frame
        self.to_end = last[self.anchors] - self.anchors  # steps to the segment's last frame, >= 1
        self.room = np.minimum(self.to_end, self.k_max)  # k in [1, room]
        if self.num_anchors == 0:
            raise DatasetFormatError(f"{table.path!r} split {table.split!r}: no segment has two frames")
        self.stats = _check_stats(_norm_stats(table, stats, norm_split), table, ("depth_mean", "depth_std"))
        self.norm = policy_depth_norm(self.stats)
        self.extra_paths = list(extra_paths)  # further datasets concatenated into `table` (recorded only)

    def statistics(self) -> dict:
        s = self.stats
        return {"source": "rlds_policy_pairs", "path": self.table.path, "split": self.table.split,
                "extra_paths": list(self.extra_paths),
                **self.norm, "k_max": self.k_max, "hold_fraction": self.hold_fraction,
                "goal_relabel": self.goal_relabel, "motion_offset": self.motion_offset,
                "held_goal_repeat": self.held_goal_repeat, "held_goal_pairs": int(self.held.sum()),
                "held_goal_gain": self.held_goal_gain,
                "repeat_tasks": list(self.repeat_tasks), "task_repeat": self.task_repeat,
                "gripper_label": self.gripper_label, "empty_grasp_fraction": self.empty_grasp_fraction,
                "lookup_goal_fraction": self.lookup_goal_fraction,
                "lookup_goals": self.lookup_goals.describe() if self.lookup_goals is not None else None,
                "image_size": self.table.height, "seed": self.seed,
                "action_mean": s.get("action_mean"), "action_std": s.get("action_std"), "dataset": s}

    def _uniform(self, rows: np.ndarray, epochs: np.ndarray, stream: int) -> np.ndarray:
        """u in [0, 1) per sample, a pure function of (seed, epoch, anchor row, stream)."""
        u = np.empty(len(rows))
        for e in np.unique(epochs):
            m = epochs == e
            u[m] = np.random.default_rng([self.seed, int(e), stream]).random(self.num_anchors)[rows[m]]
        return u

    def goal_offsets(self, rows: np.ndarray, epochs: np.ndarray) -> np.ndarray:
        """k per sample: uniform in [1, room], a pure function of (seed, epoch, anchor row); for a
        held-goal anchor the offset to its segment's last frame."""
        k = 1 + np.floor(self._uniform(rows, epochs, 1) * self.room[rows]).astype(np.int64)
        if self.held.any():
            t = self.anchors[rows]
            k = np.where(self.held[rows], self.table.seg_end[self.table.frame_seg[t]] - 1 - t, k)
        return k

    def hold_mask(self, rows: np.ndarray, epochs: np.ndarray) -> np.ndarray:
        """bool per sample: a hold pair (goal = current, arm label 0), with probability hold_fraction."""
        if self.hold_fraction == 0.0:
            return np.zeros(len(rows), bool)
        return (self._uniform(rows, epochs, 2) < self.hold_fraction) & ~self.held[rows]

    def empty_grasp_mask(self, rows: np.ndarray, epochs: np.ndarray, g: np.ndarray) -> np.ndarray:
        """bool per sample: an empty-grasp pair (fingers closed on nothing, label "open"), with
        probability empty_grasp_fraction among the pairs whose goal frames g [P] show the fingers
        apart (wider than HOLD_MIN_WIDTH: on a block or open)."""
        if self.empty_grasp_fraction == 0.0:
            return np.zeros(len(rows), bool)
        goal_apart = self.table.robot_obs[g, GRIPPER_WIDTH] > HOLD_MIN_WIDTH
        return (self._uniform(rows, epochs, 3) < self.empty_grasp_fraction) & goal_apart

    def lookup_goal_mask(self, rows: np.ndarray, epochs: np.ndarray) -> np.ndarray:
        """bool per sample: a lookup-goal pair (its goal image is the lookup's plan frame from the
        current frame, `LookupGoals`), with probability lookup_goal_fraction among the demonstration
        pairs whose frame has a clip to look up."""
        if self.lookup_goals is None:
            return np.zeros(len(rows), bool)
        t = self.anchors[rows]
        return (self._uniform(rows, epochs, 5) < self.lookup_goal_fraction) & ~self.held[rows] & self.lookup_goals.found[t]

    def _tool_pose_label(self, t: np.ndarray, g: np.ndarray, gain: float) -> np.ndarray:
        """Arm labels [P, 6] from the recorded tool poses of frames t and goals g [P]: gain x (goal -
        current) / the action scales (the euler difference wrapped to (-pi, pi]), clipped to [-1, 1]."""
        pos_scale, rot_scale = self._scales
        ro = self.table.robot_obs
        d_euler = np.angle(np.exp(1j * (ro[g, TCP_EULER] - ro[t, TCP_EULER])))
        arm = np.concatenate([(ro[g, TCP_POS] - ro[t, TCP_POS]) / pos_scale, d_euler / rot_scale], axis=-1)
        return np.clip(gain * arm, -1.0, 1.0)

    def _gather(self, rows: np.ndarray, epochs: np.ndarray) -> dict:
        t = self.anchors[rows]
        hold = self.hold_mask(rows, epochs)
        k = np.where(hold, 0, self.goal_offsets(rows, epochs))
        look = self.lookup_goal_mask(rows, epochs) & ~hold
        if self.lookup_goals is not None:  # the goal's training-only targets: the demonstration's real future
            k = np.where(look, np.minimum(self.lookup_goals.steps, self.to_end[rows]), k)
        g = t + k
        tb = self.table
        action = tb.action[t].copy()
        held = self.held[rows]
        if self.goal_relabel:  # held-goal pairs keep their recorded labels (already relabelled)
            action[~held, :6] = self._tool_pose_label(t[~held], g[~held], 1.0)
        if self.held_goal_gain:
            action[held, :6] = self._tool_pose_label(t[held], g[held], self.held_goal_gain)
        action[hold, :6] = 0.0
        if self.gripper_label == "goal":
            action[:, 6] = goal_gripper_label(tb, t, g)
        rgb_cur, depth_cur = normalize_policy_frames(tb.rgb[t], tb.depth[t], self.norm)
        rgb_goal, depth_goal = normalize_policy_frames(tb.rgb[g], tb.depth[g], self.norm)
        if look.any():
            rgb_goal[look], depth_goal[look] = normalize_policy_frames(*self.lookup_goals.frames(t[look]), self.norm)
        out = {"rgb_cur": rgb_cur, "depth_cur": depth_cur, "rgb_goal": rgb_goal, "depth_goal": depth_goal,
               "action": action, "lang_emb": tb.sentence_emb[tb.seg_sentence[tb.frame_seg[t]]],
               "goal_steps": k.astype(np.float32),
               "gripper_open_cur": gripper_opening(tb.robot_obs[t]),
               "gripper_open_goal": gripper_opening(tb.robot_obs[g]),
               "tool_pose_cur": tool_pose_target(tb.robot_obs[t]),
               "tool_pose_goal": tool_pose_target(tb.robot_obs[g]),
               "holding_cur": holding_target(tb.robot_obs[t]),
               "holding_goal": holding_target(tb.robot_obs[g])}
        empty = self.empty_grasp_mask(rows, epochs, g)
        if empty.any():
            out["gripper_open_cur"][empty] = (EMPTY_GRASP_MAX_OPENING * self._uniform(rows, epochs, 4)[empty]
                                              ).astype(np.float32)
            out["holding_cur"][empty] = 0.0
            action[empty, 6] = GRIPPER_OPEN
        if self.motion_offset:
            p = previous_frames(tb, t, self.motion_offset)
            out["rgb_prev"], out["depth_prev"] = normalize_policy_frames(tb.rgb[p], tb.depth[p], self.norm)
        return out


GRIPPER_LABELS = ("step", "goal")
GRIPPER_OPEN = 1.0  # the gripper entry of an action: > 0 opens, < 0 closes
# openings (width / GRIPPER_MAX_WIDTH) of fingers closed on nothing in an empty-grasp pair: below
# HOLD_MIN_WIDTH (0.02 m, 0.25), far below a closed hand on a block (~0.56-0.62)
EMPTY_GRASP_MAX_OPENING = 0.2


def check_gripper_label(value) -> str:
    """`value` if it names a gripper label of PolicyPairLoader (GRIPPER_LABELS), else a ValueError."""
    if value not in GRIPPER_LABELS:
        raise ValueError(f"gripper_label must be one of {list(GRIPPER_LABELS)} ('step': the command recorded at the "
                         f"current frame; 'goal': the command in force at the goal frame), got {value!r}")
    return str(value)


def goal_gripper_label(table: FrameTable, t: np.ndarray, g: np.ndarray) -> np.ndarray:
    """float32 [P]: the gripper command in force at goal frames g [P] of pairs anchored at t [P]
    (g >= t, same segment): the last command of the window t .. g - 1, action[g - 1, 6]; a pair with
    g == t keeps action[t, 6]. Over the k steps before a recorded switch it already says the
    switched state, so a gripper head that also reads the opening is not trained to switch at one
    exact frame (beyond the paper's recipe, which labels with the current frame's command)."""
    t, g = np.asarray(t), np.asarray(g)
    if np.any(g < t):
        raise ValueError("goal_gripper_label: a goal frame comes before its current frame")
    return table.action[np.maximum(g - 1, t), 6].astype(np.float32)


def check_task_repeat(repeat_tasks, task_repeat) -> tuple[tuple, int]:
    """(task-name prefixes, repeat count) checked: prefixes a comma-separated string or a sequence
    of non-empty names, each a prefix of at least one of the 34 tasks; the count an integer >= 1."""
    from clover_jax.envs.tasks import TASK_NAMES

    if isinstance(repeat_tasks, str):
        repeat_tasks = [p.strip() for p in repeat_tasks.split(",") if p.strip()]
    prefixes = tuple(str(p) for p in repeat_tasks)
    unknown = [p for p in prefixes if not any(t.startswith(p) for t in TASK_NAMES)]
    if unknown:
        raise ValueError(f"repeat_tasks {unknown} match no task name (they are prefixes of task names, e.g. 'rotate_')")
    if isinstance(task_repeat, bool) or int(task_repeat) != task_repeat or task_repeat < 1:
        raise ValueError(f"task_repeat must be an integer >= 1, got {task_repeat!r}")
    return prefixes, int(task_repeat)


def check_motion_offset(value, name: str = "motion_offset") -> int:
    """`value` as an int >= 0 (0 = off), else a ValueError naming `name`."""
    if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 0):
        raise ValueError(f"{name} must be an integer >= 0 (0 = off), got {value!r}")
    return int(value)


def previous_frames(table: FrameTable, t: np.ndarray, offset: int) -> np.ndarray:
    """Frame indices max(t - offset, first frame of t's segment) [P] for frames t [P]."""
    return np.maximum(t - int(offset), table.seg_start[table.frame_seg[t]])


# tool_pose_target's layout and units
POSE_TARGET_DIM = 6
POSE_POS_SCALE = 0.1  # m per unit
POSE_YAW = 3  # index of the yaw
POSE_YAW_SCALE = 0.5  # rad per unit


def tool_pose_target(robot_obs: np.ndarray) -> np.ndarray:
    """robot_obs [..., 15] -> the tool pose as a probe target [..., POSE_TARGET_DIM] float32:
    (x, y, z) - HOME_TCP in units of POSE_POS_SCALE; the yaw in (-pi, pi] (0 at the home pose) in
    units of POSE_YAW_SCALE; cos 2 yaw and sin 2 yaw.

    The yaw itself is linear in turns, so differences of probed embeddings carry the turn and its
    direction (the expert's tool stays within about +-120 deg of home, far from the wrap at
    +-180 deg). The two-finger hand looks nearly the same after a half turn; cos / sin 2 yaw code
    what the pixels show without that ambiguity.
    """
    from clover_jax.envs.env import HOME_TCP

    ro = np.asarray(robot_obs, np.float64)
    yaw = np.angle(np.exp(1j * ro[..., TCP_EULER][..., 2]))
    pos = (ro[..., TCP_POS] - HOME_TCP) / POSE_POS_SCALE
    return np.concatenate([pos, (yaw / POSE_YAW_SCALE)[..., None], np.cos(2 * yaw)[..., None],
                           np.sin(2 * yaw)[..., None]], axis=-1).astype(np.float32)


def gripper_opening(robot_obs):
    """robot_obs [..., 15] -> gripper opening in [0, 1] [...]: width / GRIPPER_MAX_WIDTH, clipped
    (numpy or jax arrays; what an IDM with model.gripper_opening_input reads)."""
    xp = _jnp() if _is_jax(robot_obs) else np
    return xp.clip(robot_obs[..., GRIPPER_WIDTH] / GRIPPER_MAX_WIDTH, 0.0, 1.0).astype(xp.float32)


def holding_target(robot_obs: np.ndarray) -> np.ndarray:
    """robot_obs [..., 15] -> float32 [...]: 1 where the hand holds an object, i.e. the last gripper
    command was "close" (robot_obs[GRIPPER_ACTION] < 0) and the fingers stopped more than
    HOLD_MIN_WIDTH apart (on a block they stand ~0.045-0.05 m apart, on nothing they close to ~0);
    else 0. A training-only target (the policy never reads proprioception)."""
    closed = robot_obs[..., GRIPPER_ACTION] < 0
    return (closed & (robot_obs[..., GRIPPER_WIDTH] > HOLD_MIN_WIDTH)).astype(np.float32)


def policy_data_source(config, split: str, *, seed_offset: int = 1_000_003) -> PolicyPairLoader:
    """What experiments/train_policy.make_data_source needs for a real dataset at config.data.path.

    split "train" -> dataset split "train" (seed config.train.seed); "eval" -> "validation"
    (seed + seed_offset). Resolution is config.model.image_size (checked against the data).
    config.data.extra_train_paths (comma-separated datasets, e.g. data_pipelines.dagger's) are
    appended to the train split; the demonstrations' statistics normalise the mixture.
    """
    ds_split = {"train": "train", "eval": "validation"}.get(split, split)
    size = int(config.model.image_size)
    table = FrameTable.load(config.data.path, ds_split, height=size, width=size)
    seed = int(config.train.seed) + (seed_offset if split == "eval" else 0)
    extra = [p for p in str(config.data.get("extra_train_paths", "")).split(",") if p]
    stats = None
    if extra and ds_split == "train":
        stats = dataset_statistics(table)  # the demonstrations normalise the mixture
        table = FrameTable.concatenate([table] + [FrameTable.load(p, "train", height=size, width=size) for p in extra])
    look_fraction = float(config.data.get("lookup_goal_fraction", 0.0)) if ds_split == "train" else 0.0
    lookup_goals = None
    if look_fraction:
        if extra:
            raise ValueError("lookup_goal_fraction looks goals up in the demonstrations' own table: it cannot be "
                             f"combined with extra_train_paths ({extra})")
        from clover_jax.control.retrieval_planner import LookupGoals

        lookup_goals = LookupGoals(table, dict(config.data.get("lookup", {})),
                                   plan_frame=int(config.data.get("lookup_plan_frame", 1)))
    return PolicyPairLoader(table, int(config.train.batch_size), seed=seed, k_max=int(config.data.k_max), stats=stats,
                            lookup_goal_fraction=look_fraction, lookup_goals=lookup_goals,
                            extra_paths=extra if ds_split == "train" else (),
                            hold_fraction=float(config.data.get("hold_fraction", 0.0)),
                            goal_relabel=bool(config.data.get("goal_relabel", False)),
                            held_goal_repeat=int(config.data.get("held_goal_repeat", 1)),
                            held_goal_gain=float(config.data.get("held_goal_gain", 0.0)),
                            repeat_tasks=str(config.data.get("repeat_tasks", "")) if ds_split == "train" else (),
                            task_repeat=int(config.data.get("task_repeat", 1)) if ds_split == "train" else 1,
                            gripper_label=str(config.data.get("gripper_label", "step")),
                            empty_grasp_fraction=float(config.data.get("empty_grasp_fraction", 0.0))
                            if ds_split == "train" else 0.0,
                            motion_offset=int(config.model.get("motion_offset", 0)))
