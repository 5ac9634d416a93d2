"""A planner without a generative model: the motion of the most similar demonstration (a diagnostic
baseline beyond the paper).

    plan(params, task_ids int32 [B], states State [B], rng=None)
        -> {"rgb": uint8 [B, K, H, W, 3], "depth": float32 [B, K, H, W] (metres)}

the interface of `OraclePlanner` and `DiffusionPlanner`. For each episode it takes, among the
training clips of the episode's task, the one whose conditioning frame is nearest to the current
observation by `retrieval_features` (depth and the RGB's deviation from the frame's own median
colour, so the desk's colour, which differs between scenes, drops out), and adds that clip's
change against its own conditioning frame to the current frame (in the planner's normalised
RGB-D space, clipped to [-1, 1]). Clips are those of `PlannerClipLoader` (frames t + j * stride,
j = 1..K, clamped to the segment's last frame).

What it measures: how far "the demonstrations' motion from the most similar start" steers the
IDM, i.e. how predictable the future is from one frame and the task at this data size, without
any learning. `params` hold the whole training split (frames and features), passed to the jitted
controller as arguments, never as constants.
"""
from __future__ import annotations

import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.data.loaders import denormalize_planner_frames, normalize_planner_frames, planner_depth_norm
from clover_jax.envs import tasks


@struct.dataclass
class Observed:
    """States reduced to what a planner reads, for planning outside the env: obs = {"rgb": uint8
    [B, H, W, 3], "depth": float32 metres [B, H, W]}."""

    obs: dict


def retrieval_features(rgbd, pool: int = 2):
    """Nearest-neighbour features of planner frames [N, H, W, 4] (normalised, [-1, 1]; numpy or jax)
    -> float32 [N, F]: depth and RGB minus each frame's per-channel median, average-pooled
    `pool` x `pool` (an odd trailing row / column dropped)."""
    xp = jnp if isinstance(rgbd, jax.Array) else np
    n, h, w, _ = rgbd.shape
    x = xp.asarray(rgbd, dtype=xp.float32)
    med = xp.median(x[..., :3].reshape(n, -1, 3), axis=1)
    x = xp.concatenate([x[..., :3] - med[:, None, None, :], x[..., 3:]], axis=-1)
    x = x[:, : h - h % pool, : w - w % pool]
    x = x.reshape(n, h // pool, pool, w // pool, pool, 4).mean(axis=(2, 4))
    return x.reshape(n, -1)


def check_fitting_first_steps(steps, tail_clips: bool) -> int:
    """The validated `fitting_first_steps` (see RetrievalPlanner): a non-negative integer, and
    positive only with tail clips (without them every clip fits, and the switch would do nothing)."""
    if isinstance(steps, bool) or int(steps) != steps or steps < 0:
        raise ValueError(f"fitting_first_steps must be a non-negative integer (0 = off), got {steps!r}")
    if steps and not tail_clips:
        raise ValueError(f"fitting_first_steps = {steps} restricts a subtask's first plans to the fitting clips of a "
                         "tail-clip table; it needs tail_clips (retrieval_tail_clips) on")
    return int(steps)


class RetrievalPlanner:
    """See the module docstring.

    table: a `FrameTable` of the training split; num_frames K, stride: the clips' shape; stats:
    normalisation statistics (default: the table's `dataset_statistics`); pool: feature pooling.
    A task without a training clip is a ValueError, unless require_all_tasks=False: then its
    episodes get the current frame as every sub-goal (a copy-frame plan). tail_clips (beyond the
    paper, off): the table also holds the clips that start in a demonstration's last K * stride
    frames, whose futures end on its final frame (`planner_clip_anchors`), so an episode near the
    end of its task can find the demonstrations' end of it.

    fitting_first_steps N (beyond the paper, 0 = off; needs tail_clips): a plan made in a subtask's
    first N steps looks up only the clips whose K * stride frames fit in their segment (the
    default table), later plans the whole tail table. A subtask starts like a demonstration's
    start, where the fitting clips match better (the tail clips' late frames can sit nearer a
    start frame while showing the end of a task). The planner then keeps per-episode memory, the
    steps since the subtask began (int32 [B]; `init_memory`, `update_memory`, the controller's
    planner-memory protocol).
    """

    def __init__(self, table, *, num_frames: int = 8, stride: int = 5, stats: dict | None = None, pool: int = 2,
                 require_all_tasks: bool = True, chunk: int = 2048, tail_clips: bool = False,
                 fitting_first_steps: int = 0):
        from clover_jax.data.loaders import dataset_statistics, planner_clip_anchors, planner_clip_frames

        if table.goal_last.any():  # as PlannerClipLoader refuses it: no videos to look motion up in
            from clover_jax.data.rlds_format import DatasetFormatError

            raise DatasetFormatError(f"{table.path!r} holds relabelling data (pair_goal 'last_frame'), not demonstration videos")
        self.num_frames, self.stride, self.pool = int(num_frames), int(stride), int(pool)
        self.dataset_stats = stats if stats is not None else dataset_statistics(table)
        self.norm = planner_depth_norm(self.dataset_stats)
        self.tail_clips = bool(tail_clips)
        self.fitting_first_steps = check_fitting_first_steps(fitting_first_steps, self.tail_clips)
        self.has_memory = self.fitting_first_steps > 0
        anchors = planner_clip_anchors(table, self.num_frames, self.stride, tail=self.tail_clips)
        fits = np.isin(anchors, planner_clip_anchors(table, self.num_frames, self.stride))
        fut = planner_clip_frames(table, anchors, self.num_frames, self.stride)
        names = np.asarray(table.seg_task, dtype=object)[table.frame_seg[anchors]]
        present = set(names)
        missing = [t for t in tasks.TASK_NAMES if t not in present]
        if missing and require_all_tasks:
            raise ValueError(f"no training clip of task(s) {missing} in {table.path!r} ({table.split})")
        if missing:
            warnings.warn(f"no training clip of task(s) {missing} in {table.path!r} ({table.split}): their "
                          "episodes get copy-frame plans", stacklevel=2)
        self.tasks_without_clips = missing
        feats = np.concatenate([
            retrieval_features(normalize_planner_frames(table.rgb[anchors[lo:lo + chunk]],
                                                        table.depth[anchors[lo:lo + chunk]], self.norm), self.pool)
            for lo in range(0, len(anchors), chunk)])
        self.image_size = int(table.height)
        self.params = {"rgb": jnp.asarray(table.rgb), "depth": jnp.asarray(table.depth, jnp.float32),
                       "feats": jnp.asarray(feats), "feat_sq": jnp.asarray((feats ** 2).sum(-1)),
                       "task": jnp.asarray([tasks.task_index(t) for t in names], jnp.int32),
                       "cond": jnp.asarray(anchors, jnp.int32), "fut": jnp.asarray(fut, jnp.int32),
                       "seg": jnp.asarray(table.frame_seg[anchors], jnp.int32), "fits": jnp.asarray(fits)}
        self.num_clips = int(len(anchors))
        self.num_fitting_clips = int(fits.sum())

    def _frames(self, params, idx):
        return normalize_planner_frames(params["rgb"][idx], params["depth"][idx], self.norm)

    def _nearest(self, params, task_ids, rgbd, exclude_seg, fitting_only=None):
        """(rows [B], found bool [B]): the nearest admissible clips, and whether there was one;
        fitting_only bool [B]: those rows look up only clips that fit their segment."""
        q = retrieval_features(rgbd, self.pool)
        d = params["feat_sq"][None] - 2.0 * q @ params["feats"].T  # + |q|^2, the same for every clip
        ok = params["task"][None] == jnp.asarray(task_ids, jnp.int32)[:, None]
        if exclude_seg is not None:
            ok = ok & (params["seg"][None] != jnp.asarray(exclude_seg, jnp.int32)[:, None])
        if fitting_only is not None:
            ok = ok & (params["fits"][None] | ~jnp.asarray(fitting_only, bool)[:, None])
        d = jnp.where(ok, d, jnp.inf)
        return jnp.argmin(d, axis=1), jnp.isfinite(jnp.min(d, axis=1))

    def neighbours(self, params, task_ids, rgbd, exclude_seg=None) -> jax.Array:
        """Rows [B] of the nearest same-task clips to normalised frames rgbd [B, H, W, 4]; with
        exclude_seg [B] (segment ids of the table, -1 for none) a clip of that segment is never
        its row's neighbour (a training clip must not be shown its own future)."""
        return self._nearest(params, task_ids, rgbd, exclude_seg)[0]

    def fitting_only(self, memory) -> jax.Array | None:
        """bool [B] (the rows whose lookup is restricted to fitting clips) from the planner memory
        (steps since the subtask began, int32 [B]); None without memory or fitting_first_steps."""
        if memory is None or not self.fitting_first_steps:
            return None
        return jnp.asarray(memory) < self.fitting_first_steps

    def init_memory(self, task_ids, states) -> jax.Array:
        """Steps since the subtask began, int32 [B]: zero at its first state."""
        return jnp.zeros(jnp.shape(task_ids), jnp.int32)

    def update_memory(self, memory, states) -> jax.Array:
        return memory + 1

    def change(self, params, task_ids, rgbd, exclude_seg=None, memory=None) -> jax.Array:
        """The nearest same-task clip's change against its own conditioning frame, [B, K, H, W, 4]
        in normalised units, for normalised frames rgbd [B, H, W, 4] (zeros for a task without a
        clip, or without one outside the excluded segment); memory: see `fitting_only`."""
        j, found = self._nearest(params, task_ids, rgbd, exclude_seg, self.fitting_only(memory))
        nb_cond = self._frames(params, params["cond"][j])
        nb_fut = self._frames(params, params["fut"][j])
        return jnp.where(found[:, None, None, None, None], nb_fut - nb_cond[:, None], 0.0)

    def hint_fn(self, exclude_own_segment: bool):
        """hints(cond_rgbd [B, H, W, 4] numpy, task_ids [B], segments [B]) -> numpy [B, K, H, W, 4]:
        `change` as PlannerClipLoader's `hints`. exclude_own_segment: the loader's clips are rows of
        this planner's own table (its training split), so a clip's own segment is left out; False
        for clips of another split (the segment ids are then ignored)."""
        fn = jax.jit(self.change)

        def hints(cond_rgbd, task_ids, segments):
            ex = jnp.asarray(segments, jnp.int32) if exclude_own_segment else None
            return np.asarray(fn(self.params, jnp.asarray(task_ids, jnp.int32), jnp.asarray(cond_rgbd), ex))

        return hints

    def plan(self, params, task_ids, states, rng=None, memory=None) -> dict[str, Any]:
        rgb, depth = states.obs["rgb"], states.obs["depth"]
        if rgb.shape[1:3] != (self.image_size, self.image_size):
            raise ValueError(f"the retrieval planner holds {self.image_size} px frames, got observations "
                             f"of {rgb.shape[1]}x{rgb.shape[2]}")
        cur = normalize_planner_frames(rgb, depth, self.norm)
        out = jnp.clip(cur[:, None] + self.change(params, task_ids, cur, memory=memory), -1.0, 1.0)
        rgb_out, depth_out = denormalize_planner_frames(out, self.norm)
        return {"rgb": rgb_out, "depth": depth_out}


def retrieval_planner_from_dataset(path: str, size: int, *, num_frames: int = 8, stride: int = 5,
                                   split: str = "train", require_all_tasks: bool = False,
                                   for_model: dict | None = None, tail_clips: bool = False,
                                   fitting_first_steps: int = 0) -> RetrievalPlanner:
    """A RetrievalPlanner over split `split` of the dataset at `path`, decoded at `size` px (tasks
    the demonstrations lack get copy-frame plans, with a warning, unless require_all_tasks).

    for_model: the dataset_stats of a model checkpoint that consumes the plans (a hinted or
    retrieval-initialised diffusion planner): the frames are then normalised with the model's
    own statistics, so that a change is in its units, and frames rendered with another
    appearance than the model's training data are refused."""
    from clover_jax.data.loaders import FrameTable
    from clover_jax.envs import scene

    if not path:
        raise ValueError("the retrieval planner needs a dataset path (config: retrieval_data)")
    table = FrameTable.load(path, split, height=size, width=size)
    stats = None
    if for_model:  # a checkpoint that records no statistics leaves the table's own
        scene.check_frames_match(table.scene_signature, for_model, "the planner", path)
        stats = for_model.get("dataset") or for_model
    return RetrievalPlanner(table, num_frames=num_frames, stride=stride, require_all_tasks=require_all_tasks,
                            stats=stats, tail_clips=tail_clips, fitting_first_steps=fitting_first_steps)
