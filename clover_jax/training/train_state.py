"""Train state, optimizer and EMA shared by the policy and the diffusion planner.

TrainState (a flax.struct pytree): step (int32 scalar, number of optimizer updates done), params,
opt_state, ema_params, rng (raw uint32[2] PRNG key, split once per step).

Optimizer: clip_by_global_norm(grad_clip) -> AdamW(lr schedule, b1, b2, weight_decay).
Schedule: linear warm-up 0 -> lr over `warmup_steps`, then lr, multiplied by `decay_factor` from
step round(decay_at * num_steps) on (step decay; decay_at=0.7, factor 0.1 by default).

EMA, applied after update n (n = the new `step`, 1-based) when n % every == 0:
  m = n // every                               (number of EMA updates so far, this one included)
  d = min(decay, (1 + m) / (10 + m)) if warmup else decay
  ema <- d * ema + (1 - d) * params
ema_params start equal to the initial params.
"""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax


class TrainState(flax.struct.PyTreeNode):
    step: jax.Array
    params: Any
    opt_state: Any
    ema_params: Any
    rng: jax.Array


def create_train_state(params, tx: optax.GradientTransformation, rng: jax.Array) -> TrainState:
    """Fresh state at step 0; params and ema_params are copies of `params`.

    (Copies, because the train step donates its input state: the caller's arrays stay valid.)
    """
    return TrainState(step=jnp.zeros((), jnp.int32), params=jax.tree.map(jnp.copy, params),
                      opt_state=tx.init(params), ema_params=jax.tree.map(jnp.copy, params),
                      rng=jnp.array(rng, copy=True))


def make_schedule(optim_config, num_steps: int) -> optax.Schedule:
    """Learning-rate schedule (see the module docstring); step -> lr."""
    lr = float(optim_config.lr)
    warmup = int(optim_config.warmup_steps)
    boundary = int(round(float(optim_config.decay_at) * num_steps))
    factor = float(optim_config.decay_factor)

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        warm = jnp.minimum(1.0, (step + 1.0) / max(warmup, 1)) if warmup > 0 else 1.0
        decay = jnp.where(step >= boundary, factor, 1.0)
        return lr * warm * decay

    return schedule


def make_optimizer(optim_config, num_steps: int) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """(tx, schedule): global-norm clipping followed by AdamW on the schedule."""
    schedule = make_schedule(optim_config, num_steps)
    parts = []
    if optim_config.grad_clip and optim_config.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(float(optim_config.grad_clip)))
    parts.append(optax.adamw(schedule, b1=float(optim_config.b1), b2=float(optim_config.b2),
                             weight_decay=float(optim_config.weight_decay)))
    return optax.chain(*parts), schedule


def ema_decay_at(step: jax.Array, decay: float, every: int, warmup: bool) -> jax.Array:
    """EMA decay used at update `step` (1-based); 1.0 (keep the EMA) when no EMA update is due."""
    step = jnp.asarray(step)
    m = (step // every).astype(jnp.float32)
    d = jnp.minimum(decay, (1.0 + m) / (10.0 + m)) if warmup else jnp.asarray(decay, jnp.float32)
    return jnp.where(step % every == 0, d, 1.0)


def ema_update(ema_params, params, step: jax.Array, decay: float, every: int = 1, warmup: bool = True):
    """EMA after update `step` (see the module docstring). Leaves unchanged when step % every != 0."""
    d = ema_decay_at(step, decay, every, warmup)
    return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema_params, params)
