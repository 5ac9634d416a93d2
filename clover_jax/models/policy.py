"""Feedback-driven policy (inverse dynamics) and its behaviour-cloning baseline (Flax linen).

State encoder (shared by current and goal frames):
  RGB ViT [B,H,W,3] -> [B,g,g,d_rgb];  depth ViT [B,H,W,1] -> [B,g,g,d_depth]  (same token grid g)
  concat on channels -> 3x3 conv to d_rgb -> squeeze-and-excitation channel gate -> tokens [B,g*g,d_rgb]
  token aggregator: multi-head attention pooling with a learned query (one for "cur", one for
  "goal"; every other weight shared) -> 2-layer MLP -> state embedding [B,E]
Feedback policy (IDM): error = e_goal - e_cur -> MLP heads: action [B,6] (tanh) and gripper
  logit [B] (logit of "gripper open"). With motion_offset d > 0 (beyond the paper's recipe, 0 =
  off) the heads also read the motion e_cur - e_prev, e_prev the "cur" embedding of the frame d
  steps earlier (the first frame of the subtask when there are fewer): the env's relative actions
  move a target pose that the arm trails, and the recent motion says how far it trails.
  With gripper_state_input (beyond the paper, off) the gripper head alone also reads e_cur: from
  the error alone "holding a block, nothing changes" and "empty hand, nothing changes" look alike
  (the fingers are nearly invisible from the static camera), and so do a lift and an empty hand
  moving up. hold_probe (training only, off) adds one linear read-out of e_cur and e_goal onto
  "the hand holds an object" (loaders.holding_target), so that the embedding carries it.
  With gripper_opening_input (beyond the paper's image-only IDM, off) the gripper head also reads
  the current gripper opening (proprioception, robot_obs width / 0.08 m in [0, 1]): the fingers
  that the static camera barely shows.
BC baseline: the same backbone on the current frame only ("cur" query); its embedding is
  concatenated with a projection of the 384-d instruction embedding before the same heads.

Inputs: rgb float32 in [-1, 1] [B,S,S,3]; depth float32 (normalised) [B,S,S,1]; S = image_size.
Images of another shape raise ValueError stating the expected shape.

Entry points: `build_policy(config) -> Policy`, `Policy.init / apply / embed / predict_action`,
`cosine_distance(a, b)`, `make_policy_loss(policy, loss_config)`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from clover_jax.data.loaders import POSE_TARGET_DIM, POSE_YAW, POSE_YAW_SCALE, check_motion_offset
from clover_jax.envs.layout import GRIPPER_MAX_WIDTH
from clover_jax.models.vit import Conv3x3, MlpBlock, ViT

QUERIES = ("cur", "goal")
BUILDER = "clover_jax.models.policy:build_policy"  # what a policy checkpoint's metadata names as its builder


def cosine_distance(a: jax.Array, b: jax.Array, eps: float = 1e-8) -> jax.Array:
    """1 - cos(a, b) along the last axis. a, b: [..., E] -> [...]; 0 for identical vectors."""
    a = a.astype(jnp.float32)
    b = b.astype(jnp.float32)
    num = jnp.sum(a * b, axis=-1)
    den = jnp.sqrt(jnp.sum(a * a, axis=-1) * jnp.sum(b * b, axis=-1))
    return 1.0 - num / jnp.maximum(den, eps)


def _check_image(name: str, x: jax.Array, size: int, channels: int) -> None:
    expected = (size, size, channels)
    if x.ndim != 4 or tuple(x.shape[1:]) != expected:
        raise ValueError(f"{name} must have shape [B, {size}, {size}, {channels}], got {tuple(x.shape)}")


class SqueezeExcite(nn.Module):
    """Channel gate: x * sigmoid(W2 relu(W1 mean_tokens(x))). x: [B, h, w, C] -> same shape."""

    reduction: int = 4

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        s = jnp.mean(x, axis=(1, 2))
        s = nn.relu(nn.Dense(max(c // self.reduction, 1), name="squeeze")(s))
        g = nn.sigmoid(nn.Dense(c, name="excite")(s))
        return x * g[:, None, None, :]


class AttentionPool(nn.Module):
    """Multi-head attention pooling with `num_queries` learned queries, then a 2-layer MLP.

    tokens [B, L, D], query index q (static int) -> embedding [B, out_dim].
    All weights except the query vectors are shared between queries.
    """

    num_heads: int
    mlp_ratio: float
    out_dim: int
    num_queries: int = 2

    @nn.compact
    def __call__(self, tokens, query_index: int):
        b, _, d = tokens.shape
        queries = self.param("query_vectors", nn.initializers.normal(0.02), (self.num_queries, d))
        q = jnp.broadcast_to(queries[query_index][None, None, :], (b, 1, d))
        kv = nn.LayerNorm(name="ln_kv")(tokens)
        pooled = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, name="attn")(q, kv)[:, 0]
        pooled = nn.LayerNorm(name="ln_mlp")(pooled)
        return MlpBlock(int(d * self.mlp_ratio), self.out_dim, name="mlp")(pooled)


class BackboneFields(nn.Module):
    """The backbone hyper-parameters shared by the encoder and both policies (config.model names)."""

    image_size: int
    patch_size: int
    rgb_dim: int
    rgb_layers: int
    rgb_heads: int
    depth_dim: int
    depth_layers: int
    depth_heads: int
    mlp_ratio: float
    se_reduction: int
    agg_heads: int
    agg_mlp_ratio: float
    embed_dim: int
    rgb_stem: tuple  # conv-stem channels before each patchify (clover_jax.models.vit.ConvStem); () = none
    depth_stem: tuple


class StateEncoder(BackboneFields):
    """RGB-D frames -> state embedding for query "cur" or "goal". See the module docstring."""

    num_queries: int = 2

    def setup(self):
        self.rgb_vit = ViT(self.patch_size, self.rgb_dim, self.rgb_layers, self.rgb_heads, self.mlp_ratio,
                           tuple(self.rgb_stem))
        self.depth_vit = ViT(self.patch_size, self.depth_dim, self.depth_layers, self.depth_heads, self.mlp_ratio,
                             tuple(self.depth_stem))
        self.fuse = Conv3x3(self.rgb_dim)
        self.se = SqueezeExcite(self.se_reduction)
        self.pool = AttentionPool(self.agg_heads, self.agg_mlp_ratio, self.embed_dim, self.num_queries)

    def tokens(self, rgb, depth):
        """rgb [B,S,S,3], depth [B,S,S,1] -> fused tokens [B, g*g, rgb_dim]."""
        f_rgb = self.rgb_vit(rgb)
        f_depth = self.depth_vit(depth)
        x = self.se(self.fuse(jnp.concatenate([f_rgb, f_depth], axis=-1)))
        b, gh, gw, c = x.shape
        return x.reshape(b, gh * gw, c)

    def aggregate(self, tokens, which: str):
        """tokens [B, L, D] -> embedding [B, embed_dim] with the `which` query."""
        return self.pool(tokens, QUERIES.index(which))

    def __call__(self, rgb, depth, which: str):
        return self.aggregate(self.tokens(rgb, depth), which)


class ActionHeads(nn.Module):
    """x [B, F] -> (action [B, 6] in (-1, 1), gripper logit [B]); ReLU MLPs of widths `hidden`."""

    hidden: tuple

    @nn.compact
    def __call__(self, x, gripper_x=None):
        """gripper_x [B, F'] (optional): what the gripper head reads instead of x."""
        def mlp(h, out, name):
            for i, w in enumerate(self.hidden):
                h = nn.relu(nn.Dense(w, name=f"{name}_fc{i}")(h))
            return nn.Dense(out, name=f"{name}_out")(h)

        action = jnp.tanh(mlp(x, 6, "action"))
        gripper = mlp(x if gripper_x is None else gripper_x, 1, "gripper")[:, 0]
        return action, gripper


def _encoder_kwargs(m) -> dict:
    names = [f.name for f in dataclasses.fields(BackboneFields) if f.name not in ("parent", "name")]
    return {k: getattr(m, k) for k in names}


class FeedbackPolicy(BackboneFields):
    """Inverse-dynamics policy pi(a | O_cur, O_goal) acting on the embedding error e_goal - e_cur.

    __call__(rgb_cur, depth_cur, rgb_goal, depth_goal[, rgb_prev, depth_prev]) -> dict
      (the previous frame with motion_offset > 0 only)
      action [B,6], gripper_logit [B], e_cur [B,E], e_goal [B,E], e_prev [B,E] (motion_offset > 0),
      and e_goal_self [B,E] (the
      goal query on the current frame: the embedding of "already at the goal", used only by
      the optional distance loss; unused outputs cost nothing under jit); with gripper_probe,
      also gripper_open_cur_pred / gripper_open_goal_pred [B]: linear probes of e_cur / e_goal
      regressed onto the recorded gripper opening (training-only auxiliary target: it makes the
      embeddings carry the finger state, which the action heads never read directly); with
      pose_probe, also tool_pose_cur_pred / tool_pose_goal_pred [B, POSE_TARGET_DIM]: one linear
      read-out, shared by e_cur and e_goal, regressed onto the frame's tool pose (clover_jax.data.
      loaders.tool_pose_target; training only: the same read-out of the error e_goal - e_cur is
      then the pose change, yaw included); with hold_probe, also holding_cur_logit /
      holding_goal_logit [B]: one linear read-out, shared by both queries, of "the hand holds an
      object" (training only; loaders.holding_target)
    embed(rgb, depth, which) -> [B,E], which in {"cur", "goal"}
    embed_both(rgb, depth) -> (cur [B,E], goal [B,E]) from one backbone pass
    """

    head_hidden: tuple
    gripper_probe: bool = False
    motion_offset: int = 0
    pose_probe: bool = False
    gripper_state_input: bool = False
    hold_probe: bool = False
    gripper_opening_input: bool = False

    def setup(self):
        self.encoder = StateEncoder(**_encoder_kwargs(self), num_queries=2)
        self.heads = ActionHeads(tuple(self.head_hidden))
        if self.gripper_probe:
            self.probe_cur = nn.Dense(1)
            self.probe_goal = nn.Dense(1)
        if self.pose_probe:
            # one read-out for both queries: then probe(e_goal - e_cur) = pose change, linearly,
            # and the queries are not pulled apart (separate gripper probes did that)
            self.pose_readout = nn.Dense(POSE_TARGET_DIM)
        if self.hold_probe:
            self.hold_readout = nn.Dense(1)  # shared by both queries, like the pose read-out

    def _check(self, rgb, depth, suffix=""):
        _check_image("rgb" + suffix, rgb, self.image_size, 3)
        _check_image("depth" + suffix, depth, self.image_size, 1)

    def embed(self, rgb, depth, which: str):
        if which not in QUERIES:
            raise ValueError(f"which must be one of {QUERIES}, got {which!r}")
        self._check(rgb, depth)
        return self.encoder(rgb, depth, which)

    def embed_both(self, rgb, depth):
        """(cur-query, goal-query) embeddings [B,E] each, from one backbone pass."""
        self._check(rgb, depth)
        tokens = self.encoder.tokens(rgb, depth)
        return self.encoder.aggregate(tokens, "cur"), self.encoder.aggregate(tokens, "goal")

    def __call__(self, rgb_cur, depth_cur, rgb_goal, depth_goal, rgb_prev=None, depth_prev=None, opening=None):
        self._check(rgb_cur, depth_cur, "_cur")
        self._check(rgb_goal, depth_goal, "_goal")
        if rgb_cur.shape[0] != rgb_goal.shape[0]:
            raise ValueError(f"current and goal batches differ: {rgb_cur.shape[0]} vs {rgb_goal.shape[0]}")
        b = rgb_cur.shape[0]
        rgbs, depths = [rgb_cur, rgb_goal], [depth_cur, depth_goal]
        if self.motion_offset:
            if rgb_prev is None or depth_prev is None:
                raise ValueError(f"this IDM reads the motion since the frame {self.motion_offset} steps earlier "
                                 "(model.motion_offset): the batch needs rgb_prev and depth_prev")
            self._check(rgb_prev, depth_prev, "_prev")
            if rgb_prev.shape[0] != b:
                raise ValueError(f"current and previous batches differ: {b} vs {rgb_prev.shape[0]}")
            rgbs, depths = rgbs + [rgb_prev], depths + [depth_prev]
        # one backbone pass over all frames together, then the queries
        tokens = self.encoder.tokens(jnp.concatenate(rgbs), jnp.concatenate(depths))
        e_cur = self.encoder.aggregate(tokens[:b], "cur")
        e_goal = self.encoder.aggregate(tokens[b:2 * b], "goal")
        e_prev = self.encoder.aggregate(tokens[2 * b:], "cur") if self.motion_offset else None
        action, gripper = self._heads(e_cur, e_goal, e_prev, opening)
        out = {"action": action, "gripper_logit": gripper, "e_cur": e_cur, "e_goal": e_goal,
               "e_goal_self": self.encoder.aggregate(tokens[:b], "goal")}
        if self.motion_offset:
            out["e_prev"] = e_prev
        if self.gripper_probe:
            out["gripper_open_cur_pred"] = self.probe_cur(e_cur)[:, 0]
            out["gripper_open_goal_pred"] = self.probe_goal(e_goal)[:, 0]
        if self.pose_probe:
            out["tool_pose_cur_pred"] = self.pose_readout(e_cur)
            out["tool_pose_goal_pred"] = self.pose_readout(e_goal)
        if self.hold_probe:
            out["holding_cur_logit"] = self.hold_readout(e_cur)[:, 0]
            out["holding_goal_logit"] = self.hold_readout(e_goal)[:, 0]
        return out

    def _heads(self, e_cur, e_goal, e_prev, opening=None):
        """(action [B,6], gripper logit [B]): both heads read _head_input; with gripper_state_input
        the gripper head also reads e_cur, with gripper_opening_input also 2 * opening - 1
        (opening [B]: the current gripper opening in [0, 1], proprioception)."""
        x = self._head_input(e_cur, e_goal, e_prev)
        extra = [e_cur] if self.gripper_state_input else []
        if self.gripper_opening_input:
            if opening is None:
                raise ValueError("this IDM's gripper head reads the current gripper opening "
                                 "(model.gripper_opening_input): pass opening [B] in [0, 1] (robot_obs width / "
                                 f"{GRIPPER_MAX_WIDTH} m; the batch key gripper_open_cur)")
            if opening.shape != x.shape[:1]:
                raise ValueError(f"opening must have shape {x.shape[:1]} (one per row), got {opening.shape}")
            extra.append(2.0 * opening.astype(x.dtype)[:, None] - 1.0)
        return self.heads(x, jnp.concatenate([x] + extra, axis=-1) if extra else None)

    def _head_input(self, e_cur, e_goal, e_prev):
        """[B, E] (the error e_goal - e_cur), or [B, 2E] with the motion e_cur - e_prev."""
        if not self.motion_offset:
            return e_goal - e_cur
        if e_prev is None:
            raise ValueError(f"this IDM reads the motion since the frame {self.motion_offset} steps earlier "
                             "(model.motion_offset): e_prev, that frame's 'cur' embedding, is needed")
        return jnp.concatenate([e_goal - e_cur, e_cur - e_prev], axis=-1)

    def from_embeddings(self, e_cur, e_goal, e_prev=None, opening=None):
        """The heads alone on precomputed embeddings [B,E] (cur query, goal query, and with
        motion_offset the earlier frame's cur query; with gripper_opening_input the opening [B])."""
        action, gripper = self._heads(e_cur, e_goal, e_prev, opening)
        return {"action": action, "gripper_logit": gripper}


class BCPolicy(BackboneFields):
    """Behaviour-cloning baseline pi(a | O_cur, instruction) on the same backbone (no goal frame).

    __call__(rgb_cur, depth_cur, lang_emb [B, lang_dim]) -> dict action [B,6], gripper_logit [B], e_cur [B,E]
    embed(rgb, depth, which="cur") -> [B,E] (only the "cur" query exists)
    """

    head_hidden: tuple
    lang_dim: int = 384

    def setup(self):
        self.encoder = StateEncoder(**_encoder_kwargs(self), num_queries=1)
        self.lang_proj = nn.Dense(self.embed_dim)
        self.heads = ActionHeads(tuple(self.head_hidden))

    def embed(self, rgb, depth, which: str = "cur"):
        if which != "cur":
            raise ValueError(f"the BC policy has only the 'cur' query, got {which!r}")
        _check_image("rgb", rgb, self.image_size, 3)
        _check_image("depth", depth, self.image_size, 1)
        return self.encoder(rgb, depth, "cur")

    def __call__(self, rgb_cur, depth_cur, lang_emb):
        e_cur = self.embed(rgb_cur, depth_cur, "cur")
        if lang_emb.ndim != 2 or lang_emb.shape != (rgb_cur.shape[0], self.lang_dim):
            raise ValueError(f"lang_emb must have shape [B, {self.lang_dim}], got {tuple(lang_emb.shape)}")
        x = jnp.concatenate([e_cur, self.lang_proj(lang_emb)], axis=-1)
        action, gripper = self.heads(x)
        return {"action": action, "gripper_logit": gripper, "e_cur": e_cur}


@dataclasses.dataclass(frozen=True)
class Policy:
    """A built policy: the linen module plus the pure functions a trainer/controller needs.

    kind "idm": apply(params, batch) reads rgb_cur, depth_cur, rgb_goal, depth_goal (and with
                motion_offset > 0 rgb_prev, depth_prev: the frame motion_offset steps earlier).
    kind "bc" : apply(params, batch) reads rgb_cur, depth_cur, lang_emb.
    """

    module: nn.Module
    kind: str
    image_size: int
    lang_dim: int
    motion_offset: int = 0
    reads_opening: bool = False  # model.gripper_opening_input: the gripper head reads the gripper opening

    def init(self, rng: jax.Array):
        """Parameters for this architecture (traced on a batch of 1 dummy frames, one jit compile)."""
        s = self.image_size
        rgb = jnp.zeros((1, s, s, 3), jnp.float32)
        depth = jnp.zeros((1, s, s, 1), jnp.float32)
        if self.kind == "idm":
            prev = (rgb, depth) if self.motion_offset else (None, None)
            opening = jnp.ones((1,), jnp.float32) if self.reads_opening else None
            return jax.jit(self.module.init)(rng, rgb, depth, rgb, depth, *prev, opening)
        return jax.jit(self.module.init)(rng, rgb, depth, jnp.zeros((1, self.lang_dim), jnp.float32))

    def apply(self, params, batch: dict) -> dict:
        """batch (see clover_jax.data.synthetic) -> outputs dict (action [B,6], gripper_logit [B], ...).

        An IDM with reads_opening also reads batch["gripper_open_cur"] [B], the current frame's
        gripper opening in [0, 1] (`clover_jax.data.loaders.gripper_opening`)."""
        if self.kind == "idm":
            prev = (batch.get("rgb_prev"), batch.get("depth_prev")) if self.motion_offset else (None, None)
            opening = None
            if self.reads_opening:
                if "gripper_open_cur" not in batch:
                    raise ValueError("this IDM's gripper head reads the current gripper opening "
                                     "(model.gripper_opening_input): the batch needs gripper_open_cur [B]")
                opening = batch["gripper_open_cur"]
            return self.module.apply(params, batch["rgb_cur"], batch["depth_cur"], batch["rgb_goal"], batch["depth_goal"],
                                     *prev, opening)
        return self.module.apply(params, batch["rgb_cur"], batch["depth_cur"], batch["lang_emb"])

    def embed(self, params, rgb: jax.Array, depth: jax.Array, which: str) -> jax.Array:
        """State embedding [B,E] of frames rgb [B,S,S,3], depth [B,S,S,1] with query `which`.

        Jit it with `which` static: jax.jit(policy.embed, static_argnums=3).
        """
        return self.module.apply(params, rgb, depth, which, method="embed")

    def embed_both(self, params, rgb: jax.Array, depth: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The IDM's "cur" and "goal" embeddings [B,E] of the same frames, one backbone pass."""
        if self.kind != "idm":
            raise ValueError(f"embed_both needs the IDM (two queries), this policy is {self.kind!r}")
        return self.module.apply(params, rgb, depth, method="embed_both")

    def distance(self, a: jax.Array, b: jax.Array) -> jax.Array:
        """The state distance between embeddings a, b [..., E] -> [...]: `cosine_distance` (an IDM
        ensemble, clover_jax.models.ensemble, averages its members')."""
        return cosine_distance(a, b)

    def predict_action(self, params, batch: dict, gripper_close_threshold: float = 0.4) -> jax.Array:
        """7-D action [B,7]: 6-D relative action, then gripper +1 (open) / -1 (close).

        The gripper closes when 1 - sigmoid(gripper_logit) > gripper_close_threshold.
        """
        return _to_action(self.apply(params, batch), gripper_close_threshold)

    def predict_action_from_embeddings(self, params, e_cur: jax.Array, e_goal: jax.Array,
                                       gripper_close_threshold: float = 0.4,
                                       gripper_closed: jax.Array | None = None,
                                       gripper_open_threshold: float | None = None,
                                       e_prev: jax.Array | None = None,
                                       opening: jax.Array | None = None) -> jax.Array:
        """predict_action of the IDM from embeddings already computed with `embed` (e_cur with the
        "cur" query, e_goal with the "goal" query, [B,E]; with motion_offset > 0 also e_prev, the
        "cur" embedding of the frame motion_offset steps earlier): the controller embeds every
        frame once.

        Gripper hysteresis (optional): with gripper_closed bool [B] (the last command) and
        gripper_open_threshold <= gripper_close_threshold, a closed gripper opens only when
        P(close) < gripper_open_threshold; an open one closes when P(close) > the close threshold.
        opening [B] (reads_opening only): the current gripper opening in [0, 1]."""
        if self.kind != "idm":
            raise ValueError(f"predict_action_from_embeddings needs the IDM, this policy is {self.kind!r}")
        out = self.module.apply(params, e_cur, e_goal, e_prev, opening if self.reads_opening else None,
                                method="from_embeddings")
        return _to_action(out, gripper_close_threshold, gripper_closed, gripper_open_threshold)


def gripper_closes(p_close, close_threshold: float, closed=None, open_threshold: float | None = None):
    """The controller's gripper rule, bool [B] (True: command "close"), for numpy or jax arrays.

    Without memory (closed or open_threshold None): close when p_close > close_threshold. With
    hysteresis (closed bool [B]: the last command was "close"): a closed gripper stays closed while
    p_close >= open_threshold, an open one closes when p_close > close_threshold."""
    if closed is None or open_threshold is None:
        return p_close > close_threshold
    where = np.where if isinstance(p_close, np.ndarray) else jnp.where
    return where(closed, p_close >= open_threshold, p_close > close_threshold)


def _to_action(out: dict, gripper_close_threshold: float, gripper_closed=None,
               gripper_open_threshold: float | None = None) -> jax.Array:
    """Heads' outputs -> 7-D action: 6-D relative action, gripper -1 (close) where
    `gripper_closes(1 - sigmoid(gripper_logit), ...)`, else +1."""
    p_close = 1.0 - jax.nn.sigmoid(out["gripper_logit"])
    close = gripper_closes(p_close, gripper_close_threshold, gripper_closed, gripper_open_threshold)
    return jnp.concatenate([out["action"], jnp.where(close, -1.0, 1.0)[:, None]], axis=-1)


def build_policy(config) -> Policy:
    """Build the policy described by `config.model` (a ConfigDict from clover_jax.configs.policy)."""
    m = config.model
    kwargs = dict(image_size=m.image_size, patch_size=m.patch_size, rgb_dim=m.rgb_dim, rgb_layers=m.rgb_layers,
                  rgb_heads=m.rgb_heads, depth_dim=m.depth_dim, depth_layers=m.depth_layers,
                  depth_heads=m.depth_heads, mlp_ratio=float(m.mlp_ratio), se_reduction=m.se_reduction,
                  agg_heads=m.agg_heads, agg_mlp_ratio=float(m.agg_mlp_ratio), embed_dim=m.embed_dim,
                  head_hidden=tuple(m.head_hidden), rgb_stem=tuple(m.get("rgb_stem", ())),
                  depth_stem=tuple(m.get("depth_stem", ())))
    probe = bool(m.get("gripper_probe", False))
    pose_probe = bool(m.get("pose_probe", False))
    state_input = bool(m.get("gripper_state_input", False))
    hold_probe = bool(m.get("hold_probe", False))
    opening_input = bool(m.get("gripper_opening_input", False))
    motion = check_motion_offset(m.get("motion_offset", 0), "model.motion_offset")
    if m.kind == "idm":
        module = FeedbackPolicy(**kwargs, gripper_probe=probe, motion_offset=motion, pose_probe=pose_probe,
                                gripper_state_input=state_input, hold_probe=hold_probe,
                                gripper_opening_input=opening_input)
    elif m.kind == "bc":
        for name, on in (("gripper_probe", probe), ("pose_probe", pose_probe), ("hold_probe", hold_probe)):
            if on:
                raise ValueError(f"model.{name} needs the IDM (it probes the current and goal embeddings)")
        if state_input:
            raise ValueError("model.gripper_state_input needs the IDM (the BC heads read the current embedding already)")
        if opening_input:
            raise ValueError("model.gripper_opening_input needs the IDM (a switch of its gripper head)")
        if motion:
            raise ValueError("model.motion_offset needs the IDM (its heads read the motion beside the error)")
        module = BCPolicy(**kwargs, lang_dim=m.lang_dim)
    else:
        raise ValueError(f"unknown policy kind {m.kind!r}; expected 'idm' or 'bc'")
    return Policy(module=module, kind=m.kind, image_size=m.image_size, lang_dim=m.lang_dim, motion_offset=motion,
                  reads_opening=opening_input)




def _loss_weight(loss_config, key: str) -> float:
    """loss_config[key] (0.0 when absent) as a float, else a ValueError unless finite and >= 0."""
    w = float(loss_config.get(key, 0.0))
    if not (w >= 0.0 and np.isfinite(w)):
        raise ValueError(f"loss.{key} must be a finite number >= 0, got {w}")
    return w


def _require_targets(batch: dict, key: str, weight_name: str, what: str) -> None:
    """A clear error unless the batch holds the training targets {key}_cur and {key}_goal."""
    missing = [k for k in (f"{key}_cur", f"{key}_goal") if k not in batch]
    if missing:
        raise ValueError(f"{weight_name} > 0 needs batch keys {missing} ({what}); this data source does not provide them")


def _probe_loss(out: dict, batch: dict, key: str, weight_name: str, what: str) -> tuple:
    """(mean sq. error of the current frame's probe + the same of the goal frame's, the goal
    frame's errors) for the probe outputs out[key_cur_pred] / out[key_goal_pred] against
    batch[key_cur] / batch[key_goal]; a clear error when the batch lacks the targets."""
    _require_targets(batch, key, weight_name, what)
    err_cur = out[f"{key}_cur_pred"] - batch[f"{key}_cur"]
    err_goal = out[f"{key}_goal_pred"] - batch[f"{key}_goal"]
    return jnp.mean(err_cur ** 2) + jnp.mean(err_goal ** 2), err_goal


def make_policy_loss(policy: Policy, loss_config, augment_config=None) -> Callable[[Any, dict, jax.Array], tuple]:
    """loss_fn(params, batch, rng) -> (loss, metrics) for the trainer.

    augment_config (training only; None for evaluation): `shift` pixels and `color_jitter`, applied
    with `rng` identically to the current and goal frames (clover_jax.data.augment).

    loss = Huber(delta) (or MSE) on action[:, :6]  +  gripper_weight * BCE-with-logits, where the
    gripper target is 1 when batch["action"][:, 6] > 0 (open)
      +  distance_weight * distance loss (IDM only; 0 = off, the paper's recipe)
      +  gripper_probe_weight * gripper-state probe loss (IDM with model.gripper_probe; 0 = off)
      +  pose_probe_weight * tool-pose probe loss (IDM with model.pose_probe; 0 = off)
      +  hold_probe_weight * holding read-out loss (IDM with model.hold_probe; 0 = off)
      +  self_distance_weight * query-consistency loss (IDM only; 0 = off, the paper's recipe).

    The query-consistency loss (beyond the paper): the controller's D_S test compares the "cur"
    embedding of the current frame with the "goal" embedding of the sub-goal, and the two queries
    need not agree on one frame, so D is not 0 even at the sub-goal itself. This term regresses
    that floor, the cosine distance between the current frame's "cur" and "goal" embeddings, onto
    0 with a Huber penalty measured in units of distance_per_step (delta 1), alone: the distance
    loss below carries the same term together with its steps-to-goal calibration. Metric:
    self_distance (mean floor, in units of distance_per_step).

    The tool-pose probe loss (beyond the paper; training only): MSE, averaged over the
    POSE_TARGET_DIM dims, of the one linear read-out shared by e_cur and e_goal against the tool pose of the
    current and goal frames (batch["tool_pose_cur"], ["tool_pose_goal"], [B, POSE_TARGET_DIM],
    clover_jax.data.loaders.tool_pose_target).

    The gripper-state probe loss (beyond the paper; training only, no proprioception at test
    time): MSE of the linear probes of e_cur and e_goal against the recorded gripper opening of
    the current and goal frames (batch["gripper_open_cur"], ["gripper_open_goal"], 0..1).

    The distance loss (beyond the paper) calibrates the controller's feedback signal: the cosine
    distance d_k between the current frame's "cur" embedding and the "goal" embedding of the frame
    k steps later (batch["goal_steps"] = k) is regressed onto k * distance_per_step, and the
    distance to the goal query on the current frame itself onto 0, both with a Huber penalty
    measured in steps (delta 1 step). With distance_per_step = D_S, "reached" (d < D_S) then
    means "less than one step away". Metrics (scalars): loss, action_loss, gripper_bce,
    action_mse, gripper_acc, and with the distance loss distance_loss, distance_err_steps (mean
    |d_k / distance_per_step - k|), and with the probe loss probe_loss, probe_mae_goal (mean
    |predicted - recorded| opening of the goal frame, 0..1), and with the pose probe loss
    pose_probe_loss and pose_probe_yaw_mae (mean |predicted - true| yaw of the goal frame,
    rad).
    """
    kind = loss_config.action_loss
    if kind not in ("huber", "mse"):
        raise ValueError(f"loss.action_loss must be 'huber' or 'mse', got {kind!r}")
    delta = float(loss_config.huber_delta)
    w_grip = float(loss_config.gripper_weight)
    w_dist = _loss_weight(loss_config, "distance_weight")
    w_self = _loss_weight(loss_config, "self_distance_weight")
    per_step = float(loss_config.get("distance_per_step", 0.02))
    if (w_dist > 0 or w_self > 0) and not (per_step > 0.0 and np.isfinite(per_step)):
        raise ValueError(f"loss.distance_per_step must be a finite number > 0, got {per_step}")
    w_probe = _loss_weight(loss_config, "gripper_probe_weight")
    if w_probe > 0 and not getattr(policy.module, "gripper_probe", False):
        raise ValueError("loss.gripper_probe_weight > 0 needs model.gripper_probe = True (the IDM's probes)")
    w_pose = _loss_weight(loss_config, "pose_probe_weight")
    if w_pose > 0 and not getattr(policy.module, "pose_probe", False):
        raise ValueError("loss.pose_probe_weight > 0 needs model.pose_probe = True (the IDM's pose probes)")
    w_hold = _loss_weight(loss_config, "hold_probe_weight")
    if w_hold > 0 and not getattr(policy.module, "hold_probe", False):
        raise ValueError("loss.hold_probe_weight > 0 needs model.hold_probe = True (the IDM's holding read-out)")
    for name, w in (("distance_weight", w_dist), ("self_distance_weight", w_self)):
        if w > 0 and policy.kind != "idm":
            raise ValueError(f"loss.{name} > 0 needs the IDM (current and goal embeddings); "
                             f"this policy is {policy.kind!r}")

    shift = int(augment_config.shift) if augment_config is not None else 0
    jitter = float(augment_config.color_jitter) if augment_config is not None else 0.0

    def loss_fn(params, batch, rng):
        if shift or jitter:
            from clover_jax.data.augment import augment_policy_batch

            batch = augment_policy_batch(batch, rng, shift=shift, color_jitter=jitter)
        out = policy.apply(params, batch)
        target = batch["action"][:, :6]
        err = out["action"] - target
        if kind == "huber":
            a_loss = jnp.mean(optax.huber_loss(out["action"], target, delta=delta))
        else:
            a_loss = jnp.mean(err ** 2)
        g_target = (batch["action"][:, 6] > 0).astype(jnp.float32)
        bce = jnp.mean(optax.sigmoid_binary_cross_entropy(out["gripper_logit"], g_target))
        loss = a_loss + w_grip * bce
        metrics = {
            "action_loss": a_loss,
            "gripper_bce": bce,
            "action_mse": jnp.mean(err ** 2),
            "gripper_acc": jnp.mean(((out["gripper_logit"] > 0).astype(jnp.float32) == g_target).astype(jnp.float32)),
        }
        if w_dist > 0 or w_self > 0:  # D(e_cur(O), e_goal(O)) in steps: the reach test's value at the goal itself
            floor = cosine_distance(out["e_cur"], out["e_goal_self"]) / per_step
            floor_loss = jnp.mean(optax.huber_loss(floor, 0.0, delta=1.0))
        if w_dist > 0:
            if "goal_steps" not in batch:
                raise ValueError("loss.distance_weight > 0 needs batch['goal_steps'] (steps from the "
                                 "current to the goal frame); this data source does not provide it")
            steps = batch["goal_steps"].astype(jnp.float32)
            d_k = cosine_distance(out["e_cur"], out["e_goal"]) / per_step
            d_loss = jnp.mean(optax.huber_loss(d_k, steps, delta=1.0)) + floor_loss
            loss = loss + w_dist * d_loss
            metrics["distance_loss"] = d_loss
            metrics["distance_err_steps"] = jnp.mean(jnp.abs(d_k - steps))
        if w_self > 0:
            loss = loss + w_self * floor_loss
            metrics["self_distance"] = jnp.mean(floor)
        if w_probe > 0:
            p_loss, err_goal = _probe_loss(out, batch, "gripper_open", "loss.gripper_probe_weight",
                                           "the recorded gripper opening")
            loss = loss + w_probe * p_loss
            metrics["probe_loss"] = p_loss
            metrics["probe_mae_goal"] = jnp.mean(jnp.abs(err_goal))
        if w_pose > 0:
            pose_loss, err_goal = _probe_loss(out, batch, "tool_pose", "loss.pose_probe_weight", "the recorded tool pose")
            loss = loss + w_pose * pose_loss
            metrics["pose_probe_loss"] = pose_loss
            metrics["pose_probe_yaw_mae"] = jnp.mean(jnp.abs(err_goal[:, POSE_YAW])) * POSE_YAW_SCALE
        if w_hold > 0:
            _require_targets(batch, "holding", "loss.hold_probe_weight", "whether the hand holds an object")
            h_loss = sum(jnp.mean(optax.sigmoid_binary_cross_entropy(out[f"holding_{q}_logit"], batch[f"holding_{q}"]))
                         for q in ("cur", "goal"))
            loss = loss + w_hold * h_loss
            metrics["hold_probe_loss"] = h_loss
            metrics["holding_acc"] = jnp.mean(((out["holding_goal_logit"] > 0) == (batch["holding_goal"] > 0.5))
                                              .astype(jnp.float32))
        metrics["loss"] = loss
        return loss, metrics

    return loss_fn
