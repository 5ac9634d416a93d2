"""Self-describing orbax checkpoints: save, resume a killed run exactly, rebuild a model from a folder.

Layout: `<dir>/<step>/` per saved step (orbax CheckpointManager), items
  params, ema_params          model parameters (StandardSave)
  train                       {"opt_state", "step", "rng"} (StandardSave)
  meta                        JSON: format, builder ("module:function" that turns the config into a
                              model with .init(rng)), config (ConfigDict as a dict), param_shapes
                              ({"path/to/leaf": shape}), dataset_stats (any JSON dict)

`Checkpointer(dir, config, builder=..., dataset_stats=...)` saves and restores a TrainState;
restoring checks that the checkpoint's `model` config section and parameter shapes equal the
current ones and raises CheckpointMismatchError naming each difference.
`load_model_from_checkpoint(dir)` needs nothing but the folder.
`write_exported(dst, params, meta)` writes a model folder (what `export_model` and the IDM ensemble
export produce).
`warm_start_params(dir, config, builder, params)` reads another run's EMA parameters into a new
run of the same architecture (fine-tuning: fresh optimiser, step 0).
"""
from __future__ import annotations

import importlib
import json
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from clover_jax.training.train_state import TrainState

FORMAT = "clover_jax.checkpoint/1"
ARCH_SECTION = "model"


class CheckpointMismatchError(ValueError):
    """A checkpoint was written for another config or architecture."""


def _jsonable(tree):
    return json.loads(json.dumps(tree, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def config_to_dict(config) -> dict:
    """ConfigDict (or dict) -> plain JSON-compatible dict (tuples become lists)."""
    if isinstance(config, ml_collections.ConfigDict):
        config = config.to_dict()
    return _jsonable(config)


def leaf_name(path) -> str:
    """A pytree key path -> "a/b/kernel", the name param_shapes, warm starts and train.trainable use."""
    return "/".join(str(getattr(k, "key", k)) for k in path)


def param_shapes(params) -> dict:
    """{"a/b/kernel": [shape...]} for every leaf of a parameter tree."""
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    return {leaf_name(path): list(leaf.shape) for path, leaf in flat}


def _diff(a: Any, b: Any, prefix: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            key = f"{prefix}.{k}" if prefix else str(k)
            if k not in a:
                if not b[k] and prefix == ARCH_SECTION:
                    continue  # a switch added after the checkpoint, off here (parameter shapes are compared next)
                out.append(f"{key}: absent in checkpoint, {b[k]!r} in this run")
            elif k not in b:
                out.append(f"{key}: {a[k]!r} in checkpoint, absent in this run")
            else:
                out.extend(_diff(a[k], b[k], key))
        return out
    return [] if a == b else [f"{prefix}: checkpoint {a!r} vs this run {b!r}"]


def _architecture_problems(meta: dict, config: dict, builder: str, params) -> list[str]:
    """Differences between a checkpoint's metadata and a run (builder, `model` config section,
    then parameter shapes), one string each; empty when they match."""
    problems = []
    if meta.get("builder") != builder:
        problems.append(f"builder: checkpoint {meta.get('builder')!r} vs this run {builder!r}")
    problems += _diff(meta.get("config", {}).get(ARCH_SECTION), config.get(ARCH_SECTION), ARCH_SECTION)
    if not problems:
        problems += _diff(meta.get("param_shapes"), param_shapes(params), "params")
    return problems


def _abstract(tree):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), tree)


def _single_device_uncommitted(tree):
    """Leaves restored onto one device, re-placed *uncommitted* (as a fresh state and every jit output
    of a single-device run are). jit keys its executables, in memory and in the persistent compile
    cache, on whether each argument is committed, so committed restored params made every resumed
    or warm-started run, and every sampler loop fed fresh noise beside them, compile again.
    Mesh-sharded leaves are returned as they are."""
    def place(x):
        typed_key = jax.dtypes.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key)
        if isinstance(getattr(x, "sharding", None), jax.sharding.SingleDeviceSharding) and not typed_key:
            return jax.device_put(np.asarray(x))
        return x
    return jax.tree.map(place, tree)


def _manager(directory: str, create: bool, max_to_keep: int | None = None) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
    return ocp.CheckpointManager(os.path.abspath(directory), options=opts)


def _require_dir(directory: str) -> None:
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"no checkpoint directory at {os.path.abspath(directory)}")


def resolve_checkpoint_dir(path: str, flag: str) -> str:
    """A training workdir (with checkpoints/) or the checkpoints folder itself -> the folder."""
    if not path or not os.path.isdir(path):
        raise FileNotFoundError(f"{flag}: no checkpoint directory at {os.path.abspath(path or '.')} (pass a "
                                "training workdir, e.g. runs/policy, or its checkpoints/ folder)")
    sub = os.path.join(path, "checkpoints")
    return sub if os.path.isdir(sub) else path


def read_meta(directory: str, step: int | None = None) -> dict:
    """The JSON metadata of the checkpoint at `step` (latest when None)."""
    _require_dir(directory)
    mngr = _manager(directory, create=False)
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint steps in {os.path.abspath(directory)}")
    held = mngr.all_steps()
    if step not in held:
        raise FileNotFoundError(f"no checkpoint of step {step} in {os.path.abspath(directory)}; it holds steps "
                                f"{sorted(held)}")
    return mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]


class Checkpointer:
    """Saves/restores TrainStates of one run under `directory` (see the module docstring).

    builder: "module:function" with function(config) -> model having .init(rng) -> params.
    """

    def __init__(self, directory: str, config, *, builder: str, dataset_stats: dict | None = None,
                 max_to_keep: int = 3):
        self.directory = os.path.abspath(directory)
        self.config = config_to_dict(config)
        self.builder = builder
        self.dataset_stats = _jsonable(dataset_stats or {})
        self._mngr = _manager(self.directory, create=True, max_to_keep=max_to_keep)

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def save(self, state: TrainState, wait: bool = True) -> int:
        step = int(jax.device_get(state.step))
        meta = {"format": FORMAT, "builder": self.builder, "config": self.config,
                "param_shapes": param_shapes(state.params), "dataset_stats": self.dataset_stats, "step": step}
        train = {"opt_state": state.opt_state, "step": state.step, "rng": state.rng}
        self._mngr.save(step, args=ocp.args.Composite(
            params=ocp.args.StandardSave(state.params), ema_params=ocp.args.StandardSave(state.ema_params),
            train=ocp.args.StandardSave(train), meta=ocp.args.JsonSave(meta)), force=True)
        if wait:
            self._mngr.wait_until_finished()
        return step

    def check_compatible(self, meta: dict, params) -> None:
        """Raise CheckpointMismatchError unless `meta` describes this run's architecture."""
        problems = []
        if meta.get("format") != FORMAT:
            problems.append(f"format: checkpoint {meta.get('format')!r} vs this run {FORMAT!r}")
        problems += _architecture_problems(meta, self.config, self.builder, params)
        if problems:
            raise CheckpointMismatchError(
                f"checkpoint in {self.directory} was written for another architecture: " + "; ".join(problems))

    def restore(self, template: TrainState, step: int | None = None) -> TrainState:
        """Restore into the structure/shardings of `template` (a freshly created state of this run)."""
        _require_dir(self.directory)
        step = self._mngr.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint steps in {self.directory}")
        meta = read_meta(self.directory, step)
        self.check_compatible(meta, template.params)
        train_t = {"opt_state": template.opt_state, "step": template.step, "rng": template.rng}
        out = self._mngr.restore(step, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(_abstract(template.params)),
            ema_params=ocp.args.StandardRestore(_abstract(template.ema_params)),
            train=ocp.args.StandardRestore(_abstract(train_t))))
        out = _single_device_uncommitted({k: out[k] for k in ("params", "ema_params", "train")})
        t = out["train"]
        return TrainState(step=t["step"], params=out["params"], opt_state=t["opt_state"],
                          ema_params=out["ema_params"], rng=t["rng"])

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()


def _import_builder(spec: str):
    module, _, fn = spec.partition(":")
    return getattr(importlib.import_module(module), fn)


def load_model_from_checkpoint(directory: str, step: int | None = None, use_ema: bool = True):
    """Rebuild the model from a checkpoint folder alone.

    Returns (model, params, meta): model = builder(config) (e.g. a clover_jax.models.policy.Policy),
    params = EMA params (or raw params with use_ema=False), meta = the checkpoint's JSON metadata
    (config dict, dataset_stats, step, ...). Missing folder -> FileNotFoundError.
    """
    meta = read_meta(directory, step)
    config = ml_collections.ConfigDict(meta["config"])
    model = _import_builder(meta["builder"])(config)
    abstract = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    if param_shapes(abstract) != meta["param_shapes"]:
        raise CheckpointMismatchError(f"checkpoint in {os.path.abspath(directory)}: the rebuilt model's parameter "
                                      f"shapes differ from the saved ones (code changed since it was written?)")
    mngr = _manager(directory, create=False)
    step = meta["step"]
    item = "ema_params" if use_ema else "params"
    if meta.get("exported") and item != "ema_params":
        mngr.close()
        raise ValueError(f"{os.path.abspath(directory)} is an exported checkpoint holding only the EMA parameters "
                         "(use_ema=True); the raw parameters are in the training run it was exported from "
                         f"({meta.get('exported_from')})")
    sharding = jax.sharding.make_single_device_sharding(jax.local_devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract)
    params = mngr.restore(step, args=ocp.args.Composite(**{item: ocp.args.StandardRestore(target)}))[item]
    mngr.close()
    return model, _single_device_uncommitted(params), meta


def warm_start_params(directory: str, config, builder: str, params_template):
    """EMA parameters of the checkpoint in `directory` (a run or an exported model), restored
    into the structure of `params_template`, for a new run that fine-tunes them.

    The checkpoint must hold the same builder, the same `model` config section and the same
    parameter shapes as the new run (CheckpointMismatchError naming each difference otherwise);
    a missing folder raises FileNotFoundError. Optimiser state, step and rng are not taken."""
    directory = resolve_checkpoint_dir(directory, "warm start")
    meta = read_meta(directory)
    problems = _architecture_problems(meta, config_to_dict(config), builder, params_template)
    if problems:
        raise CheckpointMismatchError(f"cannot warm-start from {directory}: " + "; ".join(problems))
    mngr = _manager(directory, create=False)
    out = mngr.restore(meta["step"], args=ocp.args.Composite(
        ema_params=ocp.args.StandardRestore(_abstract(params_template))))
    mngr.close()
    return _single_device_uncommitted(out["ema_params"])


def transfer_params(source, params_template) -> tuple[Any, list[str], list[str]]:
    """The parameter tree of `params_template` with every leaf that `source` (a parameter tree of
    a related architecture) holds at the same path and shape taken from `source`; a dense kernel
    [n + m, k] where `source` holds [n, k] (m inputs appended) takes the source rows and zeros for
    the m new ones, so the layer computes what it computed before until training moves them; every
    other leaf keeps the template's (fresh) value. Returns (params, paths left fresh, paths widened).
    What `partial_warm_start_params` applies to a checkpoint's EMA parameters."""
    flat_source = {leaf_name(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(source)[0]}
    fresh: list[str] = []
    widened: list[str] = []

    def take(path, leaf):
        name = leaf_name(path)
        got = flat_source.get(name)
        if (got is not None and got.ndim == 2 and leaf.ndim == 2 and got.shape[1] == leaf.shape[1]
                and got.shape[0] < leaf.shape[0] and name.endswith("kernel")):
            widened.append(name)
            return jnp.zeros(leaf.shape, leaf.dtype).at[:got.shape[0]].set(jnp.asarray(got, leaf.dtype))
        if got is None or tuple(got.shape) != tuple(leaf.shape):
            fresh.append(name)
            return leaf
        return jnp.asarray(got, leaf.dtype)

    return jax.tree_util.tree_map_with_path(take, params_template), fresh, widened


def partial_warm_start_params(directory: str, builder: str, params_template) -> tuple[Any, list[str], list[str]]:
    """Like `warm_start_params`, for a run whose architecture differs from the checkpoint's in a
    few parameters (a switch that widens one layer, say): `transfer_params` from its EMA parameters
    into `params_template`. Returns (params, paths left fresh, paths widened).
    The builder must match; a checkpoint that shares no leaf, or a missing folder, is refused."""
    directory = resolve_checkpoint_dir(directory, "warm start")
    meta = read_meta(directory)
    if meta.get("builder") != builder:
        raise CheckpointMismatchError(f"cannot warm-start from {directory}: builder: checkpoint "
                                      f"{meta.get('builder')!r} vs this run {builder!r}")
    stored = meta.get("param_shapes") or {}
    abstract: dict = {}
    for path, shape in stored.items():
        node = abstract
        *parents, leaf = path.split("/")
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = jax.ShapeDtypeStruct(tuple(shape), np.float32)
    mngr = _manager(directory, create=False)
    out = mngr.restore(meta["step"], args=ocp.args.Composite(ema_params=ocp.args.StandardRestore(abstract)))
    mngr.close()
    params, fresh, widened = transfer_params(out["ema_params"], params_template)
    if len(fresh) == len(jax.tree_util.tree_leaves(params_template)):
        raise CheckpointMismatchError(f"cannot warm-start from {directory}: it shares no parameter with this run")
    return _single_device_uncommitted(params), fresh, widened


def warm_start_from_config(config, builder: str, params_template):
    """The parameters a new run starts from: `params_template` itself, or, with train.init_from, the
    EMA parameters of that checkpoint (`warm_start_params`; with train.init_partial,
    `partial_warm_start_params`, the parameters left fresh and widened listed on stderr)."""
    src = config.train.get("init_from") or ""
    if config.train.get("init_partial") and not src:
        raise ValueError("train.init_partial needs train.init_from (the checkpoint to take parameters from)")
    if not src:
        return params_template
    if config.train.get("init_partial"):
        params, fresh, widened = partial_warm_start_params(src, builder, params_template)
        print(f"left freshly initialised (not in {src} with this shape): {fresh}; "
              f"widened with zero rows for new inputs: {widened}", file=sys.stderr)
    else:
        params = warm_start_params(src, config, builder, params_template)
    print(f"fine-tuning from the EMA parameters in {src}", file=sys.stderr)
    return params


def export_model(src: str, dst: str, step: int | None = None) -> str:
    """Write a compact, self-describing copy of a training checkpoint for inference and the demo:
    the EMA parameters and the metadata (config, builder, param shapes, dataset statistics) of step
    `step` (latest when None), without raw parameters or optimizer state (about 1/4 of the size).
    `load_model_from_checkpoint(dst)` rebuilds the model from it. Returns the step exported."""
    meta = read_meta(src, step)
    model, params, _ = load_model_from_checkpoint(src, meta["step"], use_ema=True)
    del model
    write_exported(dst, params, {**meta, "exported": True, "exported_from": os.path.abspath(src)})
    return int(meta["step"])


def write_exported(dst: str, params, meta: dict) -> None:
    """Write an exported model folder: `params` as its EMA parameters and `meta` (which must hold
    format, builder, config, param_shapes, dataset_stats, step) as its metadata. `dst` must be new
    or empty (FileExistsError otherwise)."""
    missing = [k for k in ("format", "builder", "config", "param_shapes", "dataset_stats", "step") if k not in meta]
    if missing:
        raise ValueError(f"exported metadata lacks {missing}")
    if os.path.exists(dst) and os.listdir(dst):
        raise FileExistsError(f"export target {os.path.abspath(dst)} exists and is not empty")
    mngr = _manager(dst, create=True, max_to_keep=1)
    mngr.save(int(meta["step"]), args=ocp.args.Composite(ema_params=ocp.args.StandardSave(params),
                                                         meta=ocp.args.JsonSave(meta)), force=True)
    mngr.wait_until_finished()
    mngr.close()
