"""The behaviour-cloning baseline as a batched controller: pi(a | O_now, instruction), no planner.

Same batched protocol as `FeedbackController` (clover_jax.envs.rollout):
  init(task_ids int32 [B], states State [B], rng) -> BCState
  act(bc_state, states, active bool [B] = all) -> (actions float32 [B, 7], bc_state)
Each task id maps to the pooled MiniLM embedding of one instruction (by default the task's
held-out validation sentence), computed once at construction.
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from clover_jax.data.loaders import normalize_policy_frames, policy_depth_norm
from clover_jax.envs import scene, tasks
from clover_jax.models.policy import Policy


@struct.dataclass
class BCState:
    """task_id int32 [B]: each episode's task; steps int32 [B]: actions taken."""

    task_id: jax.Array
    steps: jax.Array


class BCController:
    """See the module docstring. policy/params: a trained BC policy (kind "bc"); depth_norm: its
    checkpoint's dataset statistics; sentences: one per task (TASK_NAMES order); encoder:
    `.encode(list[str])` -> dict with "pooled" [N, lang_dim] (default: the project's MiniLM)."""

    batched = True

    def __init__(self, policy: Policy, params: Any, depth_norm: dict, *, sentences: Sequence[str] | None = None,
                 encoder: Any = None, gripper_close_threshold: float = 0.4):
        from clover_jax.control.diffusion_planner import task_sentences

        if policy.kind != "bc":
            raise ValueError(f"BCController needs a behaviour-cloning policy (kind 'bc'), got kind {policy.kind!r}")
        self.policy, self.params = policy, params
        self.norm = policy_depth_norm(depth_norm)
        self.gripper_close_threshold = float(gripper_close_threshold)
        sentences = list(task_sentences() if sentences is None else sentences)
        if len(sentences) != len(tasks.TASK_NAMES):
            raise ValueError(f"need one sentence per task ({len(tasks.TASK_NAMES)}), got {len(sentences)}")
        if encoder is None:
            from data_pipelines.rlds_dataset import default_encoder

            encoder = default_encoder()
        pooled = np.asarray(encoder.encode(sentences)["pooled"], np.float32)
        if pooled.shape != (len(sentences), policy.lang_dim):
            raise ValueError(f"sentence embeddings must be [{len(sentences)}, {policy.lang_dim}], got {pooled.shape}")
        self.lang = jnp.asarray(pooled)

    def init(self, params, task_ids: jax.Array, states, rng: jax.Array | None = None) -> BCState:
        del params, rng  # nothing to precompute; deterministic
        b = states.obs["rgb"].shape[0]
        tid = jnp.broadcast_to(jnp.asarray(task_ids, jnp.int32), (b,))
        return BCState(task_id=tid, steps=jnp.zeros((b,), jnp.int32))

    def act(self, params, cs: BCState, states, active: jax.Array | None = None) -> tuple[jax.Array, BCState]:
        """params: the BC policy's parameters (self.params for the checkpoint's)."""
        obs = states.obs
        s = self.policy.image_size
        if obs["rgb"].ndim != 4 or obs["rgb"].shape[1:] != (s, s, 3):
            raise ValueError(f"observations must be batched rgb [B, {s}, {s}, 3] (the policy's image size), "
                             f"got {tuple(obs['rgb'].shape)}")
        rgb, depth = normalize_policy_frames(obs["rgb"], obs["depth"], self.norm)
        action = self.policy.predict_action(params, {"rgb_cur": rgb, "depth_cur": depth,
                                                          "lang_emb": self.lang[cs.task_id]},
                                            self.gripper_close_threshold)
        return action, cs.replace(steps=cs.steps + 1)


def bc_controller_from_checkpoint(path: str, look: scene.Appearance | None = None, **kwargs) -> BCController:
    """A BCController around the BC checkpoint at `path`; kwargs go to BCController. With `look`
    (the env's `config.appearance()`), a checkpoint trained on frames that look otherwise is refused."""
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir

    d = resolve_checkpoint_dir(path, "BC checkpoint")
    policy, params, meta = load_model_from_checkpoint(d)
    scene.check_appearance(meta.get("dataset_stats"), f"BC checkpoint {d!r}", look)
    kwargs.setdefault("gripper_close_threshold", float(meta["config"]["control"]["gripper_close_threshold"]))
    return BCController(policy, params, meta.get("dataset_stats") or {}, **kwargs)
