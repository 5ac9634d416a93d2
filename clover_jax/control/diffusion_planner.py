"""The learned visual planner behind the closed-loop controller's planner interface.

    plan(params, task_ids int32 [B], states State [B], rng [B, 2] per-episode keys)
        -> {"rgb": uint8 [B, K, H, W, 3], "depth": float32 [B, K, H, W] (metres)}

the same interface as `OraclePlanner`; `params` are the UNet's (EMA) parameters, by default
`planner.params` (the checkpoint's). Each task id maps to an instruction (by default the task's
held-out validation sentence, never seen in training; any sentence per task can be given), whose
frozen MiniLM token states are computed once at construction. A plan is a guided DDIM sample of
K future RGB-D frames from the episode's current observation; depth is mapped back to metres
with the planner checkpoint's fixed depth range, so a plan feeds the policy directly. A planner
trained with a retrieval hint (model.hint, beyond the paper) needs the RetrievalPlanner over its
training split: the hint is computed from the current frame inside `plan`, and `params` are then
{"net": planner parameters, "retrieval": the retrieval table}.
With init_strength s < 1 (beyond the paper, any residual planner) the same lookup's change also
starts the sampler: it runs from time s * T of the schedule, starting at the retrieved change
noised to that time (SDEdit, Meng et al., arXiv 2108.01073), instead of from pure noise; this too
needs the retrieval table.
`plan` is traceable: the controller calls it inside its jitted step (sampler loop "unroll" or
"scan"; "python" is for sampling outside jit).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from clover_jax.data.loaders import denormalize_planner_frames, normalize_planner_frames, planner_depth_norm
from clover_jax.envs import scene, tasks
from clover_jax.models.planner import check_change_threshold, check_chunk


def task_sentences(which: str = "validation", overrides: Mapping[str, str] | None = None) -> list[str]:
    """One instruction per task in TASK_NAMES order: "validation" (held-out) or "train" (first
    paraphrase) sentences, with per-task `overrides` {task: sentence}."""
    from clover_jax.language import instructions

    if which not in ("validation", "train"):
        raise ValueError(f"sentence set must be 'validation' or 'train', got {which!r}")
    overrides = dict(overrides or {})
    unknown = [t for t in overrides if t not in tasks.TASK_NAMES]
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; valid tasks: {', '.join(tasks.TASK_NAMES)}")
    out = []
    for t in tasks.TASK_NAMES:
        s = overrides.get(t)
        if s is None:
            s = instructions.validation_instruction(t) if which == "validation" else instructions.train_instructions(t)[0]
        if not isinstance(s, str) or not s.strip():
            raise ValueError(f"instruction for task {t!r} is empty")
        out.append(s)
    return out


class DiffusionPlanner:
    """See the module docstring.

    planner/params: a VisualPlanner (clover_jax.models.planner) and its (EMA) parameters;
    depth_norm: its checkpoint's dataset statistics (depth range); chunk: episodes sampled per
    micro-batch (0: the whole batch at once; `VisualPlanner.sample`); sentences: one per task
    (TASK_NAMES order; default task_sentences()); encoder: `.encode(list[str])` -> dict(tokens,
    mask) (default: the project's MiniLM); retrieval: the RetrievalPlanner over the planner's
    training split, for (and only for) a planner with model.hint or an init_strength < 1;
    init_strength: the fraction of the schedule the sampler runs, starting from the retrieved
    change (1: from pure noise, the paper's sampler); change_threshold: plan pixels whose change
    against the current frame is at most this (normalised units) in every channel are reset to it
    (beyond the paper, `keep_large_changes`; 0: off).
    """

    def __init__(self, planner: Any, params: Any, depth_norm: dict, *, num_steps: int = 10, guidance: float = 4.0,
                 loop: str = "unroll", chunk: int = 0, sentences: Sequence[str] | None = None, encoder: Any = None,
                 retrieval: Any = None, init_strength: float = 1.0, change_threshold: float = 0.0):
        self.planner, self.params = planner, params
        self.dataset_stats = dict(depth_norm or {})  # the checkpoint's, with its appearance signature
        self.norm = planner_depth_norm(depth_norm)
        uses_hint = bool(getattr(planner, "uses_hint", False))
        self.init_strength = float(init_strength)
        self.uses_init = planner.check_init_strength(self.init_strength)
        self.change_threshold = check_change_threshold(change_threshold)
        if (uses_hint or self.uses_init) and retrieval is None:
            why = "was trained with a retrieval hint (model.hint)" if uses_hint else \
                f"starts its sampler from the retrieved change (init_strength {init_strength})"
            raise ValueError(f"this planner {why}: it needs the retrieval table of its training data "
                             "(retrieval=, config retrieval_data)")
        if retrieval is not None and not (uses_hint or self.uses_init):
            raise ValueError("retrieval= is for a planner trained with a retrieval hint (model.hint) or sampled with "
                             "init_strength < 1; this one is neither")
        self.retrieval = retrieval
        if retrieval is not None:
            theirs = planner_depth_norm(retrieval.dataset_stats)
            if any(abs(float(theirs[k]) - float(self.norm[k])) > 1e-6 for k in ("depth_lo", "depth_hi")):
                raise ValueError(f"the retrieval table's depth range {theirs} is not the planner's {self.norm}: "
                                 "give the dataset the planner was trained on")
            if retrieval.num_frames != planner.num_frames or retrieval.image_size != planner.image_size:
                raise ValueError(f"the retrieval table holds {retrieval.num_frames}-frame clips of "
                                 f"{retrieval.image_size} px; the planner makes {planner.num_frames} frames of "
                                 f"{planner.image_size} px")
            self.params = {"net": params, "retrieval": retrieval.params}
        # the lookup's memory (its fitting_first_steps), kept by the controller through this planner
        self.has_memory = bool(getattr(retrieval, "has_memory", False))
        planner.diffusion.timesteps(int(num_steps), planner.diffusion.start_time(init_strength))
        if not np.isfinite(guidance) or guidance < 0:
            raise ValueError(f"guidance weight must be finite and >= 0, got {guidance}")
        if loop not in ("unroll", "scan"):
            raise ValueError(f"the controller traces the planner: loop must be 'unroll' or 'scan', got {loop!r}")
        self.num_steps, self.guidance, self.loop = int(num_steps), float(guidance), loop
        self.chunk = check_chunk(chunk)
        self.num_frames, self.image_size = planner.num_frames, planner.image_size
        sentences = list(task_sentences() if sentences is None else sentences)
        if len(sentences) != len(tasks.TASK_NAMES):
            raise ValueError(f"need one sentence per task ({len(tasks.TASK_NAMES)}), got {len(sentences)}")
        for t, s in zip(tasks.TASK_NAMES, sentences):
            if not isinstance(s, str) or not s.strip():
                raise ValueError(f"instruction for task {t!r} is empty")
        self.sentences = sentences
        if encoder is None:
            from data_pipelines.rlds_dataset import default_encoder

            encoder = default_encoder()
        enc = encoder.encode(sentences)
        tok = np.asarray(enc["tokens"], np.float32)
        if tok.ndim != 3 or tok.shape[-1] != planner.lang_dim:
            raise ValueError(f"text embeddings must be [num_tasks, L, {planner.lang_dim}] (the planner's text width), "
                             f"got {tok.shape}")
        self.text_tokens = jnp.asarray(tok)
        self.text_mask = jnp.asarray(np.asarray(enc["mask"], bool))

    def check_observation(self, rgb, depth) -> None:
        s = self.image_size
        if rgb.ndim != 4 or tuple(rgb.shape[1:]) != (s, s, 3) or tuple(depth.shape) != tuple(rgb.shape[:3]):
            raise ValueError(f"observations must be rgb [B, {s}, {s}, 3] and depth [B, {s}, {s}] (the planner's image "
                             f"size), got {tuple(rgb.shape)} and {tuple(depth.shape)}")

    def init_memory(self, task_ids, states):
        return self.retrieval.init_memory(task_ids, states)

    def update_memory(self, memory, states):
        return self.retrieval.update_memory(memory, states)

    def plan_from_frames(self, params, task_ids: jax.Array, rgb: jax.Array, depth: jax.Array, rng: jax.Array,
                         memory=None, holding=None) -> dict:
        """rgb uint8 [B, H, W, 3], depth metres [B, H, W] -> plan dict (see the module docstring);
        memory: the retrieval table's (RetrievalPlanner.fitting_only); holding bool [B]: whether each
        hand holds an object, for a retrieval table with match_holding (RetrievalPlanner.holding_of)."""
        self.check_observation(rgb, depth)
        task_ids = jnp.asarray(task_ids, jnp.int32)
        if not isinstance(task_ids, jax.core.Tracer):
            bad = np.asarray(task_ids)[(np.asarray(task_ids) < 0) | (np.asarray(task_ids) >= len(tasks.TASK_NAMES))]
            if bad.size:
                raise ValueError(f"unknown task id(s) {bad.tolist()}; valid ids are 0..{len(tasks.TASK_NAMES) - 1}")
        cond = normalize_planner_frames(rgb, depth, self.norm)
        change = None
        if self.retrieval is not None:
            params, table = params["net"], params["retrieval"]
            change = self.retrieval.change(table, task_ids, cond, memory=memory, holding=holding)
        frames = self.planner.sample(params, rng, cond, self.text_tokens[task_ids], self.text_mask[task_ids],
                                     num_steps=self.num_steps, guidance=self.guidance, loop=self.loop,
                                     chunk=self.chunk, hint=change if self.planner.uses_hint else None,
                                     init=change if self.uses_init else None, init_strength=self.init_strength,
                                     change_threshold=self.change_threshold)
        out_rgb, out_depth = denormalize_planner_frames(frames, self.norm)
        return {"rgb": out_rgb, "depth": out_depth}

    def plan(self, params, task_ids: jax.Array, states, rng: jax.Array, memory=None) -> dict:
        """Batched: task_ids [B], states [B], rng [B, 2] -> rgb [B, K, H, W, 3], depth [B, K, H, W]."""
        obs = states.obs
        if "rgb" not in obs or "depth" not in obs:
            raise ValueError("the diffusion planner needs RGB-D observations: build the env with EnvConfig(image_size=...)")
        holding = self.retrieval.holding_of(states) if self.retrieval is not None else None
        return self.plan_from_frames(params, task_ids, obs["rgb"], obs["depth"], rng, memory=memory, holding=holding)


def planner_from_checkpoint(path: str, retrieval_data: str = "", lookup: dict | None = None,
                            **kwargs) -> DiffusionPlanner:
    """A DiffusionPlanner around the planner checkpoint at `path` (a training workdir, its
    checkpoints/ folder, or an exported model folder); kwargs go to DiffusionPlanner (defaults for
    num_steps / guidance from the checkpoint's sample config). retrieval_data: the dataset of a
    planner trained with a retrieval hint or sampled with init_strength < 1 (its train split is the
    table; ignored otherwise); lookup: that table's options beyond the paper
    (`clover_jax.control.retrieval_planner.check_lookup_options`)."""
    from clover_jax.training.checkpoint import load_model_from_checkpoint, resolve_checkpoint_dir

    d = resolve_checkpoint_dir(path, "planner checkpoint")
    planner, params, meta = load_model_from_checkpoint(d)
    scene.check_appearance(meta.get("dataset_stats"), f"planner checkpoint {d!r}")
    sample = meta["config"].get("sample", {})
    kwargs.setdefault("num_steps", int(sample.get("num_steps", 10)))
    kwargs.setdefault("guidance", float(sample.get("guidance", 4.0)))
    uses_init = float(kwargs.get("init_strength", 1.0)) < 1.0
    if (getattr(planner, "uses_hint", False) or uses_init) and "retrieval" not in kwargs:
        from clover_jax.control.retrieval_planner import retrieval_planner_from_dataset

        if not retrieval_data:
            why = ("was trained with a retrieval hint (model.hint)" if getattr(planner, "uses_hint", False)
                   else "is sampled from the retrieved change (init_strength < 1)")
            raise ValueError(f"planner checkpoint {d!r} {why}: give retrieval_data, the dataset it was "
                             "trained on")
        kwargs["retrieval"] = retrieval_planner_from_dataset(retrieval_data, planner.image_size,
                                                             num_frames=planner.num_frames,
                                                             stride=int(meta["config"]["data"]["stride"]),
                                                             for_model=meta.get("dataset_stats") or {},
                                                             lookup=lookup)
    return DiffusionPlanner(planner, params, meta.get("dataset_stats") or {}, **kwargs)


def check_planner_matches_policy(planner: DiffusionPlanner, policy_image_size: int,
                                 look: scene.Appearance | None = None) -> None:
    """A plan must feed the policy directly: same image size, and (with `look`, the env's
    `config.appearance()`) trained on frames that look like the env's it is conditioned on, else a
    clear error."""
    if planner.image_size != policy_image_size:
        raise ValueError(f"the planner generates {planner.image_size} px frames but the policy takes "
                         f"{policy_image_size} px: train or pick a planner at the policy's image size")
    if look is not None:  # planner_from_checkpoint already checked the scene itself
        scene.check_appearance(planner.dataset_stats, "the planner", look)
