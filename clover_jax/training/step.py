"""Jit-compiled train/eval steps, generic over a loss function, data-parallel over a Mesh.

loss_fn(params, batch, rng) -> (loss scalar, metrics dict of scalars).

`make_train_fn` returns train(state, batches) -> (state, metrics): `batches` is a *stacked*
batch, every leaf [S, B, ...]; the S optimizer steps run inside one call with `lax.scan` and
metrics come back stacked, each [S]. Give S = 1 for a single step.

With more than one local device, `make_mesh()` gives a 1-D Mesh with axis 'data': the batch is
sharded over 'data' on its B axis and the state is replicated; XLA inserts the gradient
all-reduce (the loss is the mean over the global batch, so the numbers equal one device's).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from clover_jax.training.checkpoint import leaf_name
from clover_jax.training.train_state import TrainState, ema_update

LossFn = Callable[[Any, dict, jax.Array], tuple]


def make_mesh(devices=None) -> Mesh | None:
    """1-D Mesh over the local devices with axis 'data'; None when there is only one device."""
    devices = list(devices if devices is not None else jax.local_devices())
    if len(devices) <= 1:
        return None
    return Mesh(np.array(devices), ("data",))


def replicate(tree, mesh: Mesh | None):
    """Place every leaf on all mesh devices (no-op without a mesh)."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, P()))


def shard_batch(batch: dict, mesh: Mesh | None, stacked: bool = True):
    """Put a numpy batch on device; with a mesh, shard the B axis ([S, B, ...] if stacked, else [B, ...])."""
    if mesh is None:
        return jax.device_put(batch)
    n = mesh.devices.size
    axis = 1 if stacked else 0
    for k, v in batch.items():
        if v.shape[axis] % n:
            raise ValueError(f"batch size {v.shape[axis]} of {k!r} is not divisible by {n} devices")
    spec = P(None, "data") if stacked else P("data")
    return jax.device_put(batch, NamedSharding(mesh, spec))


def trainable_mask(params, prefixes) -> Any:
    """bool tree like `params`: True where the leaf's path ("params/heads/gripper_fc0/kernel")
    starts with one of `prefixes`; a prefix that matches no leaf raises ValueError."""
    prefixes = tuple(prefixes)
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    names = [leaf_name(path) for path, _ in flat]
    unused = [p for p in prefixes if not any(n.startswith(p) for n in names)]
    if unused:
        raise ValueError(f"train.trainable prefixes {unused} match no parameter (paths look like {names[0]!r})")
    return jax.tree_util.tree_unflatten(treedef, [any(n.startswith(p) for p in prefixes) for n in names])


def make_train_fn(loss_fn: LossFn, tx: optax.GradientTransformation, *, ema_decay: float, ema_every: int = 1,
                  ema_warmup: bool = True, schedule: optax.Schedule | None = None, mesh: Mesh | None = None,
                  trainable: Any = None):
    """train(state, stacked_batch) -> (state, metrics stacked [S]); see the module docstring.

    Metrics add grad_norm and, when `schedule` is given, lr (the rate used for that step).
    trainable (optional, a bool tree like the params, `trainable_mask`): only those leaves are
    updated; the others are held fixed (stop_gradient, so no backward pass runs through them).
    """

    def frozen_apart(params):
        if trainable is None:
            return params
        return jax.tree.map(lambda p, t: p if t else jax.lax.stop_gradient(p), params, trainable)

    def one_step(state: TrainState, batch):
        rng, step_rng = jax.random.split(state.rng)
        (loss, metrics), grads = jax.value_and_grad(lambda p, b, r: loss_fn(frozen_apart(p), b, r), has_aux=True)(
            state.params, batch, step_rng)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        if trainable is not None:  # weight decay would still move frozen leaves
            updates = jax.tree.map(lambda u, t: u if t else jnp.zeros_like(u), updates, trainable)
        params = optax.apply_updates(state.params, updates)
        step = state.step + 1
        ema = ema_update(state.ema_params, params, step, ema_decay, ema_every, ema_warmup)
        if trainable is not None:  # d * p + (1 - d) * p is p only up to rounding: frozen leaves keep theirs
            ema = jax.tree.map(lambda e, old, t: e if t else old, ema, state.ema_params, trainable)
        metrics = dict(metrics)
        metrics["loss"] = loss
        metrics["grad_norm"] = optax.tree.norm(grads)
        if schedule is not None:
            metrics["lr"] = jnp.asarray(schedule(state.step), jnp.float32)
        return TrainState(step=step, params=params, opt_state=opt_state, ema_params=ema, rng=rng), metrics

    def train(state, batches):
        return jax.lax.scan(one_step, state, batches)

    if mesh is None:
        return jax.jit(train, donate_argnums=(0,))
    rep = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P(None, "data"))
    return jax.jit(train, in_shardings=(rep, data), out_shardings=(rep, rep), donate_argnums=(0,))


def make_eval_fn(loss_fn: LossFn, mesh: Mesh | None = None):
    """evaluate(params, batch [B, ...], rng) -> metrics dict of scalars (the loss_fn's, no gradients)."""

    def evaluate(params, batch, rng):
        loss, metrics = loss_fn(params, batch, rng)
        return dict(metrics, loss=loss)

    if mesh is None:
        return jax.jit(evaluate)
    rep = NamedSharding(mesh, P())
    return jax.jit(evaluate, in_shardings=(rep, NamedSharding(mesh, P("data")), rep), out_shardings=rep)
