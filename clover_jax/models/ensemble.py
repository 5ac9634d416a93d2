"""An ensemble of IDMs of one architecture, behind the IDM's interface (beyond the paper's recipe).

Trainings of one IDM recipe with different seeds spread widely in closed loop, so an ensemble
averages N of them: every member embeds the frames with its own weights, the heads' outputs are
averaged (the arm action, and the gripper's P(open) before the controller's threshold), and the
state distance is the members' mean cosine distance. The controller sees one policy.

Shapes: a member's embedding is [B,E]; the ensemble's is the N member embeddings side by side,
[B,N*E] (member i in columns i*E..(i+1)*E), so the controller can store and index it as any
embedding. `distance(a, b)` [..., N*E] -> [...] is the mean over members of `cosine_distance`
(an ensemble of one is its member exactly). Parameters: the members' parameter trees stacked on
a leading axis [N, ...] (the members are vmapped).

Build it from a config whose `model` section is the members' shared one plus `ensemble_size`
(`build_policy_ensemble`, the builder a checkpoint names), or write a model folder from trained
runs with `export_ensemble(members, dst)` (`python -m experiments.export_ensemble`); that folder
loads with `load_model_from_checkpoint` as any checkpoint.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from clover_jax.models.policy import BUILDER as POLICY_BUILDER
from clover_jax.models.policy import Policy, _to_action, build_policy, cosine_distance

BUILDER = "clover_jax.models.ensemble:build_policy_ensemble"
# dataset statistics that may differ between members trained on the same data (the loader seed)
PER_RUN_STATS = ("seed",)


@dataclasses.dataclass(frozen=True)
class PolicyEnsemble:
    """N IDMs of one architecture (`member`, the shared built Policy) acting as one IDM."""

    member: Policy
    size: int
    kind: str = "idm"

    def __post_init__(self):
        if self.member.kind != "idm":
            raise ValueError(f"an ensemble needs IDM members, got kind {self.member.kind!r}")
        if self.member.motion_offset:
            raise ValueError("an ensemble of IDMs with motion input (model.motion_offset > 0) is not supported")
        if int(self.size) < 1:
            raise ValueError(f"model.ensemble_size must be >= 1, got {self.size}")

    @property
    def image_size(self) -> int:
        return self.member.image_size

    @property
    def lang_dim(self) -> int:
        return self.member.lang_dim

    @property
    def motion_offset(self) -> int:
        return 0

    @property
    def reads_opening(self) -> bool:
        return self.member.reads_opening

    # ------------------------------------------------------------------ parameters
    def init(self, rng: jax.Array):
        """Stacked parameters [N, ...] of N independently initialised members."""
        trees = [self.member.init(jax.random.fold_in(rng, i)) for i in range(self.size)]
        return stack_params(trees)

    def _check_params(self, params):
        n = jax.tree.leaves(params)[0].shape[0]
        if n != self.size:
            raise ValueError(f"ensemble parameters hold {n} members, the ensemble was built for {self.size}")

    # ------------------------------------------------------------------ embeddings
    def _join(self, e: jax.Array) -> jax.Array:
        """[N,B,E] -> [B,N*E]."""
        n, b, d = e.shape
        return jnp.transpose(e, (1, 0, 2)).reshape(b, n * d)

    def _split(self, e: jax.Array) -> jax.Array:
        """[..., N*E] -> [N, ..., E]."""
        if e.shape[-1] % self.size:
            raise ValueError(f"ensemble embeddings must have N*E columns (N = {self.size}), got {e.shape[-1]}")
        parts = e.reshape(e.shape[:-1] + (self.size, e.shape[-1] // self.size))
        return jnp.moveaxis(parts, -2, 0)

    def embed(self, params, rgb: jax.Array, depth: jax.Array, which: str) -> jax.Array:
        """[B,N*E]: every member's embedding of frames rgb [B,S,S,3], depth [B,S,S,1] with query `which`."""
        self._check_params(params)
        return self._join(jax.vmap(lambda p: self.member.embed(p, rgb, depth, which))(params))

    def embed_both(self, params, rgb: jax.Array, depth: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The "cur" and "goal" embeddings [B,N*E] of the same frames."""
        self._check_params(params)
        cur, goal = jax.vmap(lambda p: self.member.embed_both(p, rgb, depth))(params)
        return self._join(cur), self._join(goal)

    def distance(self, a: jax.Array, b: jax.Array) -> jax.Array:
        """Mean over members of the cosine distance, a, b [..., N*E] -> [...]."""
        return jnp.mean(cosine_distance(self._split(a), self._split(b)), axis=0)

    # ------------------------------------------------------------------ actions
    def _average(self, outs: dict) -> dict:
        """Members' head outputs (leading axis N) -> the ensemble's: mean action [B,6], and the
        gripper logit of the mean P(open) [B]."""
        p_open = jnp.mean(jax.nn.sigmoid(outs["gripper_logit"]), axis=0)
        p_open = jnp.clip(p_open, 1e-6, 1.0 - 1e-6)
        return {"action": jnp.mean(outs["action"], axis=0), "gripper_logit": jnp.log(p_open) - jnp.log1p(-p_open)}

    def apply(self, params, batch: dict) -> dict:
        """batch (rgb_cur, depth_cur, rgb_goal, depth_goal) -> {"action" [B,6], "gripper_logit" [B]}, averaged."""
        self._check_params(params)
        outs = jax.vmap(lambda p: self.member.apply(p, batch))(params)
        return self._average({k: outs[k] for k in ("action", "gripper_logit")})

    def predict_action(self, params, batch: dict, gripper_close_threshold: float = 0.4) -> jax.Array:
        """7-D action [B,7] of the averaged heads (see Policy.predict_action)."""
        return _to_action(self.apply(params, batch), gripper_close_threshold)

    def predict_action_from_embeddings(self, params, e_cur: jax.Array, e_goal: jax.Array,
                                       gripper_close_threshold: float = 0.4,
                                       gripper_closed: jax.Array | None = None,
                                       gripper_open_threshold: float | None = None,
                                       e_prev: jax.Array | None = None,
                                       opening: jax.Array | None = None) -> jax.Array:
        """Policy.predict_action_from_embeddings with ensemble embeddings e_cur, e_goal [B,N*E]
        (opening [B]: members with reads_opening only, the same for every member)."""
        if e_prev is not None:
            raise ValueError("an IDM ensemble takes no motion input (e_prev)")
        self._check_params(params)
        opening = opening if self.reads_opening else None
        outs = jax.vmap(lambda p, c, g: self.member.module.apply(p, c, g, None, opening, method="from_embeddings"))(
            params, self._split(e_cur), self._split(e_goal))
        return _to_action(self._average(outs), gripper_close_threshold, gripper_closed, gripper_open_threshold)


def stack_params(trees: list) -> Any:
    """Member parameter trees of one structure -> one tree with a leading axis [N, ...]."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def build_policy_ensemble(config) -> PolicyEnsemble:
    """The ensemble described by `config.model`: the members' model section plus `ensemble_size`."""
    model = config.model.to_dict() if isinstance(config.model, ml_collections.ConfigDict) else dict(config.model)
    size = model.pop("ensemble_size", None)
    if size is None:
        raise ValueError("an ensemble config needs model.ensemble_size")
    return PolicyEnsemble(member=build_policy(ml_collections.ConfigDict({"model": model})), size=int(size))


def _without(d: dict, keys) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def check_members(metas: list[dict], names: list[str]) -> None:
    """The members (checkpoint metadata `metas`, named `names` in errors) must be IDMs sharing the
    model section, the control section and the dataset statistics bar PER_RUN_STATS: one
    architecture, trained on the same data, acting in one action space. ValueError otherwise."""
    if not metas:
        raise ValueError("an ensemble needs at least one member")
    first = metas[0]
    for m, name in zip(metas, names):
        if m.get("builder") != POLICY_BUILDER or m["config"]["model"].get("kind") != "idm":
            raise ValueError(f"ensemble member {name} is not an IDM checkpoint (builder {m.get('builder')!r})")
        for section in ("model", "control"):
            if m["config"][section] != first["config"][section]:
                diff = sorted(k for k in set(m["config"][section]) | set(first["config"][section])
                              if m["config"][section].get(k) != first["config"][section].get(k))
                raise ValueError(f"ensemble member {name} differs from {names[0]} in config.{section}: {diff}")
        a, b = _without(m.get("dataset_stats") or {}, PER_RUN_STATS), _without(first.get("dataset_stats") or {}, PER_RUN_STATS)
        if a != b:
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            raise ValueError(f"ensemble member {name} was trained on other data than {names[0]} "
                             f"(dataset_stats differ in {diff})")


def ensemble_metadata(metas: list[dict], member_ids: list[dict], params) -> dict:
    """The exported metadata of an ensemble of the members whose checkpoint metadata are `metas`
    (checked by `check_members`) and whose stacked parameters are `params`. The config is the first
    member's with model.ensemble_size = N; each PER_RUN_STATS entry becomes the list of the members'
    values; `ensemble_members` names them."""
    from clover_jax.training.checkpoint import FORMAT, param_shapes

    check_members(metas, [m["path"] for m in member_ids])
    first = metas[0]
    config = dict(first["config"])
    config["model"] = {**first["config"]["model"], "ensemble_size": len(metas)}
    stats = dict(first.get("dataset_stats") or {})
    for key in PER_RUN_STATS:
        stats[key] = [(m.get("dataset_stats") or {}).get(key) for m in metas]
    return {"format": FORMAT, "builder": BUILDER, "config": config, "param_shapes": param_shapes(params),
            "dataset_stats": stats, "step": 0, "exported": True, "ensemble_members": member_ids}


def export_ensemble(members: list[str], dst: str) -> dict:
    """Write the ensemble of the IDM checkpoints `members` (training runs or model folders; each
    at its latest step, EMA parameters) as a model folder `dst`. Returns its metadata."""
    from clover_jax.training.checkpoint import (load_model_from_checkpoint, read_meta, resolve_checkpoint_dir,
                                                write_exported)

    if len(members) < 2:
        raise ValueError(f"an ensemble needs at least two members, got {len(members)}")
    if len(set(os.path.abspath(m) for m in members)) != len(members):
        raise ValueError(f"ensemble members repeat: {members}")
    dirs = [resolve_checkpoint_dir(path, "ensemble member") for path in members]
    metas = [read_meta(d) for d in dirs]
    check_members(metas, [os.path.abspath(d) for d in dirs])  # before loading any weights
    ids = [{"path": os.path.abspath(d), "step": int(m["step"]), "exported_from": m.get("exported_from")}
           for d, m in zip(dirs, metas)]
    trees = [load_model_from_checkpoint(d, use_ema=True)[1] for d in dirs]
    stacked = jax.tree.map(np.asarray, stack_params(trees))
    meta = ensemble_metadata(metas, ids, stacked)
    write_exported(dst, stacked, meta)
    return meta


def export_member(src: str, index: int, dst: str) -> dict:
    """Write member `index` of the exported ensemble folder `src` as a model folder of its own
    (`dst`, new or empty): its parameters, the members' shared config without ensemble_size, and
    its own PER_RUN_STATS values. Returns its metadata. A folder that is no ensemble, or an index
    outside it, is refused."""
    from clover_jax.training.checkpoint import (load_model_from_checkpoint, param_shapes, read_meta,
                                                resolve_checkpoint_dir, write_exported)

    src = resolve_checkpoint_dir(src, "ensemble")
    meta = read_meta(src)
    if meta.get("builder") != BUILDER:
        raise ValueError(f"{os.path.abspath(src)} is not an IDM ensemble (builder {meta.get('builder')!r})")
    size = int(meta["config"]["model"]["ensemble_size"])
    if not 0 <= int(index) < size:
        raise ValueError(f"member index {index} is outside the ensemble of {size} in {os.path.abspath(src)}")
    _, params, _ = load_model_from_checkpoint(src)
    member = jax.tree.map(lambda x: np.asarray(x[int(index)]), params)
    config = dict(meta["config"])
    config["model"] = _without(meta["config"]["model"], ("ensemble_size",))
    stats = dict(meta.get("dataset_stats") or {})
    for key in PER_RUN_STATS:
        stats[key] = stats[key][int(index)] if isinstance(stats.get(key), list) else stats.get(key)
    origin = (meta.get("ensemble_members") or [{}] * size)[int(index)]
    out = {"format": meta["format"], "builder": POLICY_BUILDER, "config": config, "param_shapes": param_shapes(member),
           "dataset_stats": stats, "step": int(origin.get("step", 0)), "exported": True,
           "exported_from": f"{os.path.abspath(src)} (ensemble member {int(index)}: {origin.get('path', '?')})"}
    write_exported(dst, member, out)
    return out
