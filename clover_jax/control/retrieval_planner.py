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

from clover_jax.data.loaders import denormalize_planner_frames, holding_target, normalize_planner_frames, planner_depth_norm
from clover_jax.envs import layout, scene, tasks
from clover_jax.envs.layout import ROBOT_OBS_DIM

# retrieval_features' default pooling (the lookup's features: 2 x 2 average pools)
DEFAULT_POOL = 2
# the block each task acts on (index into layout.BLOCKS), -1 for a task that names none
TASK_BLOCK = np.asarray([next((i for i, c in enumerate(layout.BLOCKS) if f"_{c}_" in f"_{t}_"), -1)
                         for t in tasks.TASK_NAMES], np.int32)
# a block whose chromaticity (rgb / sum) is within this of its material's, and bright enough
BLOCK_CHROMA_TOL, BLOCK_MIN_BRIGHTNESS = 0.08, 0.3
# the object term's cost (squared image fractions) when the block is seen in one frame only
BLOCK_SEEN_IN_ONE = 0.5
# match_holding: added to the distance of a clip whose hand holds where this episode's does not (or
# the other way round): far above any feature or object distance, so such a clip is taken only
# when the task has no clip in the episode's phase
HOLDING_MISMATCH_COST = 1e6


@struct.dataclass
class Observed:
    """States reduced to what a planner reads, for planning outside the env: obs = {"rgb": uint8
    [B, H, W, 3], "depth": float32 metres [B, H, W]}."""

    obs: dict


def retrieval_features(rgbd, pool: int = DEFAULT_POOL):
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


def colour_centroids(rgbd, colours, min_pixels: int = 2):
    """Where each of the reference colours (float [M, 3], RGB in [0, 1]) is in planner frames rgbd
    [N, H, W, 4] (normalised, [-1, 1]; numpy or jax): (centre float32 [N, M, 2] as (row, column)
    fractions of the image, seen bool [N, M]). A colour's pixels are those whose chromaticity
    (rgb / sum) is within BLOCK_CHROMA_TOL of the reference's, and bright enough (shading scales a
    pixel's colour, which keeps its chromaticity); it is seen with at least `min_pixels` of them
    (an unseen colour's centre is 0.5, 0.5)."""
    xp = jnp if isinstance(rgbd, jax.Array) else np
    n, h, w, _ = rgbd.shape
    rgb = (xp.asarray(rgbd[..., :3], dtype=xp.float32) + 1.0) * 0.5
    total = rgb.sum(-1, keepdims=True)
    chroma = rgb / xp.maximum(total, 1e-3)
    ref = np.asarray(colours, np.float32)[:, :3]
    ref = ref / ref.sum(-1, keepdims=True)  # [M, 3]
    mask = (xp.linalg.norm(chroma[:, :, :, None] - ref, axis=-1) < BLOCK_CHROMA_TOL) & (total > BLOCK_MIN_BRIGHTNESS)
    mask = mask.astype(xp.float32)  # [N, H, W, M]
    count = mask.sum((1, 2))  # [N, M]
    rows = (np.arange(h, dtype=np.float32) + 0.5) / h
    cols = (np.arange(w, dtype=np.float32) + 0.5) / w
    safe = xp.maximum(count, 1.0)
    r = (mask * rows[None, :, None, None]).sum((1, 2)) / safe
    c = (mask * cols[None, None, :, None]).sum((1, 2)) / safe
    seen = count >= min_pixels
    centre = xp.where(seen[..., None], xp.stack([r, c], axis=-1), 0.5)
    return centre.astype(xp.float32), seen


def block_centroids(rgbd, min_pixels: int = 2):
    """Where each block is in planner frames rgbd [N, H, W, 4] (normalised, [-1, 1]; numpy or jax):
    (centre float32 [N, 3, 2] as (row, column) fractions of the image, seen bool [N, 3]), blocks in
    layout.BLOCKS order, found by their material colours (`colour_centroids`)."""
    return colour_centroids(rgbd, [scene.BLOCK_RGBA[c] for c in layout.BLOCKS], min_pixels)


def hand_centroid(rgbd, min_pixels: int = 2):
    """Where the hand is in planner frames rgbd [N, H, W, 4]: (centre float32 [N, 2], seen bool [N]),
    the centre of its cyan bar (scene.HAND_RGBA, `colour_centroids`)."""
    centre, seen = colour_centroids(rgbd, [scene.HAND_RGBA], min_pixels)
    return centre[:, 0], seen[:, 0]


def object_cost(centre_q, seen_q, centre_c, seen_c):
    """The object term of the lookup's distance, [B, N]: squared image-fraction distance between a
    query's target block (centre_q [B, 2], seen_q [B]) and each clip's same block (centre_c [B, N, 2],
    seen_c [B, N]); BLOCK_SEEN_IN_ONE when only one of the two frames shows it, 0 when neither."""
    both = seen_q[:, None] & seen_c
    d2 = ((centre_q[:, None] - centre_c) ** 2).sum(-1)
    return jnp.where(both, d2, jnp.where(seen_q[:, None] ^ seen_c, BLOCK_SEEN_IN_ONE, 0.0))


BLOCK_SHIFTS = ("off", "full", "ramp", "hand")


def check_block_shift(mode, object_weight: float) -> str:
    """The validated `block_shift` (see RetrievalPlanner): one of BLOCK_SHIFTS, and on only with
    the object term (the block centres it needs are computed for it)."""
    if mode not in BLOCK_SHIFTS:
        raise ValueError(f"block_shift must be one of {BLOCK_SHIFTS}, got {mode!r}")
    if mode != "off" and not object_weight:
        raise ValueError(f"block_shift {mode!r} moves the clip's change by its block's offset, which the object "
                         "term finds: it needs object_weight > 0 (retrieval_object_weight)")
    return mode


def shift_frames(x, offset):
    """x [B, K, H, W, C] moved by offset int32 [B, K, 2] (rows, columns; + is down / right) pixels:
    out[b, k, i, j] = x[b, k, i - dy, j - dx], zero where that falls outside the image."""
    _, _, h, w, _ = x.shape
    ys = jnp.arange(h)[None, None] - offset[..., :1]  # [B, K, H]
    xs = jnp.arange(w)[None, None] - offset[..., 1:]  # [B, K, W]
    valid = ((ys >= 0) & (ys < h))[..., :, None] & ((xs >= 0) & (xs < w))[..., None, :]
    rows = jnp.take_along_axis(x, jnp.clip(ys, 0, h - 1)[..., None, None], axis=2)
    out = jnp.take_along_axis(rows, jnp.clip(xs, 0, w - 1)[:, :, None, :, None], axis=3)
    return jnp.where(valid[..., None], out, 0.0)


# the lookup's options beyond the paper (RetrievalPlanner keyword arguments) and their "off" values
LOOKUP_DEFAULTS = {"tail_clips": False, "fitting_first_steps": 0, "object_weight": 0.0, "block_shift": "off",
                   "match_holding": False}


def check_lookup_options(options: dict | None) -> dict:
    """The validated lookup options (a subset of LOOKUP_DEFAULTS' keys, the rest their defaults),
    as RetrievalPlanner takes them; an unknown key or a bad value is a ValueError naming it."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(LOOKUP_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown retrieval lookup option(s) {unknown}; known: {sorted(LOOKUP_DEFAULTS)}")
    out = {**LOOKUP_DEFAULTS, **options}
    out["tail_clips"] = bool(out["tail_clips"])
    out["fitting_first_steps"] = check_fitting_first_steps(out["fitting_first_steps"], out["tail_clips"])
    out["object_weight"] = check_object_weight(out["object_weight"])
    out["block_shift"] = check_block_shift(out["block_shift"], out["object_weight"])
    if not isinstance(out["match_holding"], (bool, np.bool_)):
        raise ValueError(f"match_holding must be True or False, got {out['match_holding']!r}")
    out["match_holding"] = bool(out["match_holding"])
    return out


def describe_lookup(options: dict) -> list[str]:
    """The non-default lookup options in words (for reports)."""
    o = {**LOOKUP_DEFAULTS, **options}
    out = ["tail clips"] if o["tail_clips"] else []
    if o["fitting_first_steps"]:
        out.append(f"a plan in a subtask's first {o['fitting_first_steps']} steps looks up only the clips that "
                   "fit their demonstration")
    if o["object_weight"]:
        out.append(f"the task's block position weighs in the lookup (object_weight {float(o['object_weight']):g})")
    if o["block_shift"] != "off":
        out.append(f"the clip's change is moved by its block's offset (block_shift {o['block_shift']})")
    if o["match_holding"]:
        out.append("the lookup takes a clip whose hand holds an object exactly when this episode's does (match_holding)")
    return out


def check_object_weight(weight) -> float:
    """The validated `object_weight` (see RetrievalPlanner): a finite number >= 0."""
    if isinstance(weight, bool) or not np.isfinite(float(weight)) or float(weight) < 0:
        raise ValueError(f"object_weight must be a finite number >= 0 (0 = off), got {weight!r}")
    return float(weight)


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
    normalisation statistics (default: the table's `dataset_statistics`); pool: feature pooling;
    source: how error messages and warnings name the table's data (default: its path).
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

    object_weight w (beyond the paper, 0 = off): for a task that names a block, the lookup's
    distance also counts w times the squared distance (in image fractions) between that block's
    centre in the current frame and in the clip's first frame (`block_centroids`, from colour
    alone), so the clip shows the arm going where this episode's block is, not where a
    demonstration's was.

    block_shift (beyond the paper, "off"; needs object_weight): the nearest clip's block still sits
    a few pixels from this episode's (blocks are 4-6 px wide at 64 px), so its arm reaches beside
    it. "full" moves the clip's change (every frame) by the pixel offset between the two block
    centres, "ramp" moves frame k by k / K of it (the first frames stay where the current arm is,
    the last reach the block). Only for a task that names a block, seen in both frames. A change
    moved by the block's offset also moves the part that erases the clip's arm from its first
    position, which then lands beside the current arm and leaves it in the plan (a second arm).
    "hand" keeps that from happening: the object term compares the task's block as seen from the
    hand (block centre minus the hand's cyan bar's centre, `hand_centroid`, in each frame), and the
    clip's change moves by the offset between the two hands, so the clip's arm starts on the current
    arm and reaches for a block that sits where this episode's does relative to it. Only for a
    task that names a block, with the hand seen in both frames.

    match_holding (beyond the paper, off): the lookup takes a clip whose first frame's hand holds an
    object (`holding_of`: the gripper commanded closed and the fingers stopped apart, from
    proprioception, `robot_obs`) exactly when this episode's hand does, unless the task has no clip
    in that phase. A frame cannot tell a hand closed on a block from one about to close (the
    fingers are hidden under the hand's bar at 64 px), and a clip of the other phase shows the
    wrong half of the task: a lift without the grasp, or a descent and release after it.
    """

    def __init__(self, table, *, num_frames: int = 8, stride: int = 5, stats: dict | None = None, pool: int = DEFAULT_POOL,
                 require_all_tasks: bool = True, chunk: int = 2048, tail_clips: bool = False,
                 fitting_first_steps: int = 0, object_weight: float = 0.0, block_shift: str = "off",
                 match_holding: bool = False, source: str | None = None):
        from clover_jax.data.loaders import dataset_statistics, planner_clip_anchors, planner_clip_frames

        source = table.path if source is None else source  # how messages name the data (a union: all its paths)

        if table.goal_last.any():  # as PlannerClipLoader refuses it: no videos to look motion up in
            from clover_jax.data.rlds_format import DatasetFormatError

            raise DatasetFormatError(f"{source!r} holds relabelling data (pair_goal 'last_frame'), not demonstration videos")
        self.num_frames, self.stride, self.pool = int(num_frames), int(stride), int(pool)
        self.dataset_stats = stats if stats is not None else dataset_statistics(table)
        # the clips' own data (dataset_stats may be a consuming model's): which frames plans come from
        self.table_identity = {"fingerprint": table.fingerprint, "num_steps": int(table.num_frames),
                               "num_segments": int(len(table.seg_start))}
        self.norm = planner_depth_norm(self.dataset_stats)
        self.tail_clips = bool(tail_clips)
        self.fitting_first_steps = check_fitting_first_steps(fitting_first_steps, self.tail_clips)
        self.has_memory = self.fitting_first_steps > 0
        self.object_weight = check_object_weight(object_weight)
        self.block_shift = check_block_shift(block_shift, self.object_weight)
        self.match_holding = bool(match_holding)
        anchors = planner_clip_anchors(table, self.num_frames, self.stride, tail=self.tail_clips)
        fits = np.isin(anchors, planner_clip_anchors(table, self.num_frames, self.stride))
        fut = planner_clip_frames(table, anchors, self.num_frames, self.stride)
        names = np.asarray(table.seg_task, dtype=object)[table.frame_seg[anchors]]
        present = set(names)
        missing = [t for t in tasks.TASK_NAMES if t not in present]
        if missing and require_all_tasks:
            raise ValueError(f"no training clip of task(s) {missing} in {source!r} ({table.split})")
        if missing:
            warnings.warn(f"no training clip of task(s) {missing} in {source!r} ({table.split}): their "
                          "episodes get copy-frame plans", stacklevel=2)
        self.tasks_without_clips = missing
        feats, centres, seen = [], [], []
        for lo in range(0, len(anchors), chunk):
            frames = normalize_planner_frames(table.rgb[anchors[lo:lo + chunk]], table.depth[anchors[lo:lo + chunk]],
                                              self.norm)
            feats.append(retrieval_features(frames, self.pool))
            if self.object_weight:  # only then: it costs as much as the features
                c, v = block_centroids(frames)
                hc, hv = hand_centroid(frames)
                centres.append(np.concatenate([c, hc[:, None]], axis=1))  # blocks, then the hand
                seen.append(np.concatenate([v, hv[:, None]], axis=1))
        feats = np.concatenate(feats)
        self.image_size = int(table.height)
        self.params = {"rgb": jnp.asarray(table.rgb), "depth": jnp.asarray(table.depth, jnp.float32),
                       "feats": jnp.asarray(feats), "feat_sq": jnp.asarray((feats ** 2).sum(-1)),
                       "task": jnp.asarray([tasks.task_index(t) for t in names], jnp.int32),
                       "cond": jnp.asarray(anchors, jnp.int32), "fut": jnp.asarray(fut, jnp.int32),
                       "seg": jnp.asarray(table.frame_seg[anchors], jnp.int32), "fits": jnp.asarray(fits)}
        if self.object_weight:
            centres, seen = np.concatenate(centres), np.concatenate(seen)
            self.params.update(block_centre=jnp.asarray(centres[:, :-1]), block_seen=jnp.asarray(seen[:, :-1]),
                               hand_centre=jnp.asarray(centres[:, -1]), hand_seen=jnp.asarray(seen[:, -1]))
        self.params["holding"] = jnp.asarray(holding_target(table.robot_obs[anchors]) > 0)  # bool [N], for match_holding
        self.num_clips = int(len(anchors))
        self.num_fitting_clips = int(fits.sum())

    def with_lookup(self, *, block_shift: str | None = None, match_holding: bool | None = None) -> "RetrievalPlanner":
        """This planner with another `block_shift` and / or `match_holding` (None: unchanged),
        sharing its table (params), block and hand centres and clip phases."""
        import copy

        out = copy.copy(self)
        if block_shift is not None:
            out.block_shift = check_block_shift(block_shift, self.object_weight)
        if match_holding is not None:
            out.match_holding = bool(match_holding)
        return out

    def _frames(self, params, idx):
        return normalize_planner_frames(params["rgb"][idx], params["depth"][idx], self.norm)

    def _nearest(self, params, task_ids, rgbd, exclude_seg, fitting_only=None, holding=None):
        """(rows [B], found bool [B], offset float32 [B, 2]): the nearest admissible clips, whether
        there was one, and (with the object term) the task's block centre in rgbd minus its centre
        in the clip's first frame, in image fractions (0 without a block seen in both; with
        block_shift "hand" the same for the hand's centre);
        fitting_only bool [B]: those rows look up only clips that fit their segment; holding bool
        [B] (with match_holding): whether each episode's hand holds an object."""
        q = retrieval_features(rgbd, self.pool)
        d = params["feat_sq"][None] - 2.0 * q @ params["feats"].T  # + |q|^2, the same for every clip
        task_ids = jnp.asarray(task_ids, jnp.int32)
        if self.object_weight:
            block = jnp.asarray(TASK_BLOCK)[task_ids]  # [B]
            has = block >= 0
            b = jnp.maximum(block, 0)
            cq, vq = block_centroids(rgbd)
            rows = jnp.arange(task_ids.shape[0])
            cq, vq = cq[rows, b], vq[rows, b]  # [B, 2], [B]: the task's block
            cc, vc = jnp.moveaxis(params["block_centre"][:, b], 1, 0), params["block_seen"][:, b].T  # [B, N, .]
            if self.block_shift == "hand":  # the block as seen from the hand, in both frames
                hq, hvq = hand_centroid(rgbd)
                cq, vq = cq - hq, vq & hvq
                cc, vc = cc - params["hand_centre"][None], vc & params["hand_seen"][None]
            cost = object_cost(cq, vq, cc, vc)
            d = d + self.object_weight * jnp.where(has[:, None], cost, 0.0)
        if self.match_holding:
            if holding is None:
                raise ValueError("match_holding needs whether each episode's hand holds an object (holding=)")
            mismatch = params["holding"][None] != jnp.asarray(holding, bool)[:, None]
            d = d + jnp.where(mismatch, HOLDING_MISMATCH_COST, 0.0)
        ok = params["task"][None] == task_ids[:, None]
        if exclude_seg is not None:
            ok = ok & (params["seg"][None] != jnp.asarray(exclude_seg, jnp.int32)[:, None])
        if fitting_only is not None:
            ok = ok & (params["fits"][None] | ~jnp.asarray(fitting_only, bool)[:, None])
        d = jnp.where(ok, d, jnp.inf)
        j = jnp.argmin(d, axis=1)
        offset = jnp.zeros((task_ids.shape[0], 2), jnp.float32)
        if self.object_weight and self.block_shift == "hand":
            both = has & hvq & params["hand_seen"][j]
            offset = jnp.where(both[:, None], hq - params["hand_centre"][j], 0.0)
        elif self.object_weight:
            both = has & vq & vc[rows, j]
            offset = jnp.where(both[:, None], cq - cc[rows, j], 0.0)
        return j, jnp.isfinite(jnp.min(d, axis=1)), offset

    def neighbours(self, params, task_ids, rgbd, exclude_seg=None, holding=None) -> jax.Array:
        """Rows [B] of the nearest same-task clips to normalised frames rgbd [B, H, W, 4]; with
        exclude_seg [B] (segment ids of the table, -1 for none) a clip of that segment is never
        its row's neighbour (a training clip must not be shown its own future)."""
        return self._nearest(params, task_ids, rgbd, exclude_seg, holding=holding)[0]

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

    def holding_of(self, states) -> jax.Array | None:
        """Whether each episode's hand holds an object, bool [B], from states.obs["robot_obs"] [B, 15]
        (the gripper commanded closed and the fingers stopped apart: `holding_target`); None
        without match_holding."""
        if not self.match_holding:
            return None
        ro = states.obs.get("robot_obs")
        if ro is None:
            raise ValueError("match_holding reads the gripper from the observations' robot_obs: give states whose "
                             f"obs hold 'robot_obs' [B, {ROBOT_OBS_DIM}]")
        if ro.shape[-1] != ROBOT_OBS_DIM:
            raise ValueError(f"robot_obs must hold {ROBOT_OBS_DIM} values per episode, got shape {tuple(ro.shape)}")
        return holding_target(ro) > 0

    def change(self, params, task_ids, rgbd, exclude_seg=None, memory=None, holding=None) -> jax.Array:
        """The nearest same-task clip's change against its own conditioning frame, [B, K, H, W, 4]
        in normalised units, for normalised frames rgbd [B, H, W, 4] (zeros for a task without a
        clip, or without one outside the excluded segment), moved by `block_shift`; memory: see
        `fitting_only`; holding: see `_nearest`."""
        j, found, offset = self._nearest(params, task_ids, rgbd, exclude_seg, self.fitting_only(memory), holding)
        nb_cond = self._frames(params, params["cond"][j])
        nb_fut = self._frames(params, params["fut"][j])
        change = nb_fut - nb_cond[:, None]
        if self.block_shift != "off":
            k, h, w = change.shape[1:4]
            frac = jnp.arange(1, k + 1) / k if self.block_shift == "ramp" else jnp.ones(k)
            pixels = offset[:, None] * frac[None, :, None] * jnp.asarray([h, w], jnp.float32)
            change = shift_frames(change, jnp.round(pixels).astype(jnp.int32))
        return jnp.where(found[:, None, None, None, None], change, 0.0)

    def hint_fn(self, exclude_own_segment: bool):
        """hints(cond_rgbd [B, H, W, 4] numpy, task_ids [B], segments [B]) -> numpy [B, K, H, W, 4]:
        `change` as PlannerClipLoader's `hints`. exclude_own_segment: the loader's clips are rows of
        this planner's own table (its training split), so a clip's own segment is left out; False
        for clips of another split (the segment ids are then ignored)."""
        if self.match_holding:
            raise ValueError("match_holding needs each clip's gripper state, which the training hints do not pass: "
                             "a hinted planner's table must have it off")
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
        change = self.change(params, task_ids, cur, memory=memory, holding=self.holding_of(states))
        out = jnp.clip(cur[:, None] + change, -1.0, 1.0)
        rgb_out, depth_out = denormalize_planner_frames(out, self.norm)
        return {"rgb": rgb_out, "depth": depth_out}


def dataset_paths(spec: str) -> list[str]:
    """The dataset paths of a lookup's `retrieval_data`: one path, or several comma-separated (blanks
    around each ignored); an empty spec, an empty entry or a path named twice is a ValueError."""
    parts = [p.strip() for p in str(spec).split(",")]
    if not spec or not any(parts):
        raise ValueError("the retrieval planner needs a dataset path (config: retrieval_data)")
    if not all(parts):
        raise ValueError(f"retrieval_data {spec!r} holds an empty entry: give dataset paths separated by single commas")
    if len(set(parts)) != len(parts):
        raise ValueError(f"retrieval_data {spec!r} names a dataset twice: its clips would count twice in the lookup")
    return parts


def retrieval_planner_from_dataset(path: str, size: int, *, num_frames: int = 8, stride: int = 5,
                                   split: str = "train", require_all_tasks: bool = False,
                                   for_model: dict | None = None, lookup: dict | None = None) -> RetrievalPlanner:
    """A RetrievalPlanner over split `split` of the dataset at `path`, decoded at `size` px (tasks
    the demonstrations lack get copy-frame plans, with a warning, unless require_all_tasks);
    lookup: its options beyond the paper (`check_lookup_options`; default all off). `path` may
    name several datasets, comma-separated (`dataset_paths`): the table is then the union of
    their splits (`FrameTable.concatenate`, which refuses another resolution, look or action
    space), e.g. the demonstrations plus more demonstrations recorded with other seeds.

    for_model: the dataset_stats of a model checkpoint that consumes the plans (a hinted or
    retrieval-initialised diffusion planner): the frames are then normalised with the model's
    own statistics, so that a change is in its units, and frames rendered with another
    appearance than the model's training data are refused."""
    from clover_jax.data.loaders import FrameTable
    from clover_jax.envs import scene

    paths = dataset_paths(path)
    lookup = check_lookup_options(lookup)  # before the table is read
    table = FrameTable.concatenate([FrameTable.load(p, split, height=size, width=size) for p in paths])
    stats = None
    if for_model:  # a checkpoint that records no statistics leaves the table's own
        scene.check_frames_match(table.scene_signature, for_model, "the planner", path)
        stats = for_model.get("dataset") or for_model
    return RetrievalPlanner(table, num_frames=num_frames, stride=stride, require_all_tasks=require_all_tasks,
                            stats=stats, source=",".join(paths), **lookup)


# bump when lookup_goal_index's result for the same inputs changes (invalidates its cache files)
LOOKUP_GOAL_VERSION = 1


LOOKUP_GOAL_FIELDS = ("cond", "fut", "shift", "found")


def lookup_goal_cache_path(table, *, plan_frame: int, num_frames: int, stride: int, pool: int, num_clips: int,
                           norm: dict, lookup: dict) -> str:
    """Where `lookup_goal_index` caches its result for `table` (beside the data): the file name's
    hash covers the table's fingerprint, plan_frame, the clips' shape and count, the features'
    pooling, the depth normalisation and the lookup options that change the result."""
    import hashlib
    import json
    import os

    key = {"version": LOOKUP_GOAL_VERSION, "fingerprint": table.fingerprint, "plan_frame": int(plan_frame),
           "num_frames": int(num_frames), "stride": int(stride), "pool": int(pool),
           "tail_clips": bool(lookup["tail_clips"]), "object_weight": float(lookup["object_weight"]),
           "block_shift": lookup["block_shift"], "num_clips": int(num_clips), "norm": norm}
    if lookup.get("match_holding"):  # absent when off, so the caches made before the option stay valid
        key["match_holding"] = True
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return os.path.join(table.path, f"lookup-goals-{table.split}-{digest}.npz")


def load_lookup_goal_index(path: str, table) -> dict | None:
    """A cached `lookup_goal_index` result for `table`, or None when the file is absent or does not
    hold one entry per table frame (then it is rebuilt)."""
    import os

    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            out = {n: z[n] for n in LOOKUP_GOAL_FIELDS}
    except (OSError, KeyError, ValueError):
        return None
    return out if all(len(out[n]) == table.num_frames for n in LOOKUP_GOAL_FIELDS) else None


def check_single_frame_lookup(fitting_first_steps: int) -> None:
    """Lookup goals are looked up from single frames: refuse fitting_first_steps, which needs the
    steps since a subtask began."""
    if fitting_first_steps:
        raise ValueError("lookup goals are looked up from single frames: fitting_first_steps (which needs the "
                         "steps since a subtask began) must be 0")


def lookup_goal_index(planner: RetrievalPlanner, table, *, plan_frame: int = 1, chunk: int = 256,
                      cache: bool = True, progress: bool = True) -> dict:
    """Which plan frame the lookup shows at every frame of `table`, the planner's own training split
    (for policy training on lookup goals, beyond the paper): for frame t of segment s, the nearest
    clip of s's task outside s (a demonstration never sees its own future), as `RetrievalPlanner.plan`
    looks it up from the frame.

    Returns {"cond": int32 [N], "fut": int32 [N]: the table frames of that clip's conditioning frame
    and of its plan frame `plan_frame` (1..K), "shift": int32 [N, 2] its block_shift in pixels (rows,
    columns; 0 with block_shift off), "found": bool [N]: False where no other demonstration of the
    task exists}. Cached beside the data as ``lookup-goals-<split>-<hash>.npz`` (the hash covers the
    table's fingerprint, the planner's options and plan_frame; a read-only directory skips it)."""
    import os

    from tqdm import tqdm

    k = planner.num_frames
    if isinstance(plan_frame, bool) or int(plan_frame) != plan_frame or not 1 <= plan_frame <= k:
        raise ValueError(f"plan_frame must be an integer in [1, {k}] (the planner's K), got {plan_frame!r}")
    check_single_frame_lookup(planner.fitting_first_steps)
    if int(table.height) != planner.image_size:
        raise ValueError(f"the table holds {table.height} px frames, the planner {planner.image_size} px")
    path = lookup_goal_cache_path(table, plan_frame=plan_frame, num_frames=k, stride=planner.stride,
                                  pool=planner.pool, num_clips=planner.num_clips, norm=planner.norm,
                                  lookup={"tail_clips": planner.tail_clips, "object_weight": planner.object_weight,
                                          "block_shift": planner.block_shift, "match_holding": planner.match_holding})
    if cache:
        out = load_lookup_goal_index(path, table)
        if out is not None:
            return out
    task_of_seg = np.asarray([tasks.task_index(t) for t in table.seg_task], np.int32)
    h, w = planner.image_size, planner.image_size
    frac = plan_frame / k if planner.block_shift == "ramp" else 1.0

    @jax.jit
    def one(params, rgb, depth, task_ids, segs, holding):
        cur = normalize_planner_frames(rgb, depth, planner.norm)
        j, found, offset = planner._nearest(params, task_ids, cur, segs, holding=holding)  # holding: match_holding only
        shift = jnp.round(offset * frac * jnp.asarray([h, w], jnp.float32)).astype(jnp.int32)
        if planner.block_shift == "off":
            shift = jnp.zeros_like(shift)
        return params["cond"][j], params["fut"][j, plan_frame - 1], shift, found

    names = LOOKUP_GOAL_FIELDS
    n = table.num_frames
    parts = {m: [] for m in names}
    for lo in tqdm(range(0, n, chunk), desc="lookup goals", disable=not progress, unit="chunk"):
        t = np.arange(lo, min(lo + chunk, n))
        pad = chunk - len(t)  # one compiled shape: pad the last chunk with its first frame
        tp = np.concatenate([t, np.full(pad, t[0])])
        seg = table.frame_seg[tp]
        res = one(planner.params, jnp.asarray(table.rgb[tp]), jnp.asarray(table.depth[tp], jnp.float32),
                  jnp.asarray(task_of_seg[seg]), jnp.asarray(seg, jnp.int32), jnp.asarray(holding_target(table.robot_obs[tp]) > 0))
        for m, v in zip(names, res):
            parts[m].append(np.asarray(v)[: len(t)])
    out = {m: np.concatenate(parts[m]) for m in names}
    out["cond"], out["fut"] = out["cond"].astype(np.int32), out["fut"].astype(np.int32)
    if cache:
        tmp = f"{path}.tmp-{os.getpid()}.npz"
        try:
            np.savez(tmp, **out)
            os.replace(tmp, path)
        except OSError:
            pass
    return out


def lookup_goal_frames(table, index: dict, t: np.ndarray, norm: dict) -> tuple[np.ndarray, np.ndarray]:
    """The lookup's plan frame at table frames t [P] (numpy): the current frame plus the clip's change
    (`lookup_goal_index`), moved by its block shift, clipped, and rendered to (rgb uint8 [P, H, W, 3],
    depth float32 metres [P, H, W]) as `RetrievalPlanner.plan` renders a plan; norm: the planner's
    depth normalisation (`planner_depth_norm`). Where no clip was found the goal is the frame itself."""
    cur = normalize_planner_frames(table.rgb[t], table.depth[t], norm)
    cond, fut = index["cond"][t], index["fut"][t]
    change = (normalize_planner_frames(table.rgb[fut], table.depth[fut], norm)
              - normalize_planner_frames(table.rgb[cond], table.depth[cond], norm))
    shift = index["shift"][t]
    if shift.any():
        change = np.asarray(shift_frames(jnp.asarray(change)[:, None], jnp.asarray(shift)[:, None]))[:, 0]
    change = np.where(index["found"][t][:, None, None, None], change, 0.0)
    return denormalize_planner_frames(np.clip(cur + change, -1.0, 1.0), norm)


class LookupGoals:
    """Goal frames from the lookup, for training a policy on the goals the lookup shows it in closed
    loop (beyond the paper): `lookup_goal_index` over `table` (the training split; the planner's
    own table) with lookup options `lookup` (`check_lookup_options`) and plan frame `plan_frame`.

    frames(t int [P]) -> (rgb uint8 [P, H, W, 3], depth float32 metres [P, H, W]); found bool [N]
    says which table frames have a clip (the rest would get their own frame); steps: the plan
    frame's offset in the demonstrations (plan_frame * stride)."""

    def __init__(self, table, lookup: dict | None = None, *, plan_frame: int = 1, num_frames: int = 8,
                 stride: int = 5, stats: dict | None = None, progress: bool = True):
        from clover_jax.data.loaders import dataset_statistics, planner_clip_anchors

        self.lookup = check_lookup_options(lookup)
        check_single_frame_lookup(self.lookup["fitting_first_steps"])
        self.norm, self.table = planner_depth_norm(stats if stats is not None else dataset_statistics(table)), table
        self.plan_frame, self.steps = int(plan_frame), int(plan_frame) * int(stride)
        # the cache key needs only the options and the clip count: a hit skips the lookup table's build
        num_clips = len(planner_clip_anchors(table, num_frames, stride, tail=self.lookup["tail_clips"]))
        path = lookup_goal_cache_path(table, plan_frame=plan_frame, num_frames=num_frames, stride=stride,
                                      pool=DEFAULT_POOL, num_clips=num_clips, norm=self.norm, lookup=self.lookup)
        self.index = load_lookup_goal_index(path, table)
        if self.index is None:
            planner = RetrievalPlanner(table, num_frames=num_frames, stride=stride, stats=stats,
                                       require_all_tasks=False, **self.lookup)
            self.index = lookup_goal_index(planner, table, plan_frame=plan_frame, progress=progress)
        self.found = self.index["found"]

    def frames(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return lookup_goal_frames(self.table, self.index, np.asarray(t), self.norm)

    def describe(self) -> dict:
        """JSON-able: what a checkpoint trained on these goals records."""
        return {"plan_frame": self.plan_frame, "steps": self.steps, "lookup": dict(self.lookup),
                "frames_with_a_clip": int(self.found.sum()), "frames": int(len(self.found))}
