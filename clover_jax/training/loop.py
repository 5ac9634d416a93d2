"""The generic training loop: metric logging (JSON lines + TensorBoard), tqdm, eval hook, checkpoints.

Data interface: `batches_from(start_step) -> iterator` of numpy batch dicts (leaves [B, ...]); the
batch for optimizer step n (0-based) must be the n-th item of batches_from(0), so that a run
resumed at step n sees the same data as an uninterrupted one.
"""
from __future__ import annotations

import json
import os
import queue
import threading
import time
from typing import Callable, Iterator

import jax
import numpy as np
from tqdm import tqdm

from clover_jax.training.step import shard_batch
from clover_jax.training.train_state import TrainState


class MetricLogger:
    """Writes {"step", "split", "time", **metrics} lines to <workdir>/metrics.jsonl and TensorBoard
    scalars "<split>/<name>" under <workdir>/tb (tensorboardX; TensorBoard itself not required)."""

    def __init__(self, workdir: str, tensorboard: bool = True):
        os.makedirs(workdir, exist_ok=True)
        self.path = os.path.join(workdir, "metrics.jsonl")
        self._file = open(self.path, "a", buffering=1)
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter
            self._tb = SummaryWriter(os.path.join(workdir, "tb"))

    def write(self, step: int, metrics: dict, split: str = "train") -> None:
        scalars = {k: float(v) for k, v in metrics.items()}
        self._file.write(json.dumps({"step": int(step), "split": split, "time": time.time(), **scalars}) + "\n")
        if self._tb is not None:
            for k, v in scalars.items():
                self._tb.add_scalar(f"{split}/{k}", v, int(step))

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def prefetch(iterator: Iterator, size: int = 2) -> Iterator:
    """Run `iterator` in a daemon thread, keeping up to `size` items ready (exceptions re-raised)."""
    q: queue.Queue = queue.Queue(maxsize=size)
    done = object()

    def worker():
        try:
            for item in iterator:
                q.put(item)
        except BaseException as err:  # noqa: BLE001 - handed to the consumer
            q.put(err)
        q.put(done)

    threading.Thread(target=worker, daemon=True).start()
    while True:
        item = q.get()
        if item is done:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


def _stack(batches: list[dict]) -> dict:
    return {k: np.stack([b[k] for b in batches]) for k in batches[0]}


def fit(state: TrainState, train_fn: Callable, batches_from: Callable[[int], Iterator[dict]], *, num_steps: int,
        steps_per_call: int = 1, mesh=None, logger: MetricLogger | None = None, log_every: int = 100,
        checkpointer=None, ckpt_every: int = 0, eval_hook: Callable[[TrainState], dict] | None = None,
        eval_every: int = 0, progress: bool = True) -> TrainState:
    """Train from state.step to num_steps and return the final state.

    Each call of train_fn runs up to `steps_per_call` steps (a stacked batch), cut short so that
    log/eval/checkpoint steps and num_steps fall on call boundaries. Logged train metrics are means
    over the steps since the last log, plus steps_per_sec. eval_hook(state) -> metrics dict is
    logged with split "eval" every `eval_every` steps and at the end; a checkpoint is saved every
    `ckpt_every` steps and at the end.
    """
    step = int(jax.device_get(state.step))
    data = prefetch(batches_from(step), size=2 * steps_per_call)
    intervals = [i for i in (log_every, ckpt_every if checkpointer else 0, eval_every if eval_hook else 0) if i]
    acc: dict[str, list] = {}
    t_last, n_last = time.perf_counter(), step
    bar = tqdm(total=num_steps, initial=step, disable=not progress, unit="step", dynamic_ncols=True)
    try:
        while step < num_steps:
            n = min(steps_per_call, num_steps - step, *[i - step % i for i in intervals])
            batch = shard_batch(_stack([next(data) for _ in range(n)]), mesh)
            state, metrics = train_fn(state, batch)
            step += n
            bar.update(n)
            for k, v in metrics.items():
                acc.setdefault(k, []).append(v)
            if log_every and (step % log_every == 0 or step == num_steps):
                now = time.perf_counter()
                means = {k: float(np.mean(np.concatenate([np.asarray(x) for x in v]))) for k, v in acc.items()}
                means["steps_per_sec"] = (step - n_last) / max(now - t_last, 1e-9)
                t_last, n_last, acc = now, step, {}
                bar.set_postfix(loss=f"{means['loss']:.4f}", sps=f"{means['steps_per_sec']:.2f}")
                if logger:
                    logger.write(step, means, "train")
            t_pause = time.perf_counter()  # eval and checkpoint time is left out of steps_per_sec
            if eval_hook and ((eval_every and step % eval_every == 0) or step == num_steps):
                ev = eval_hook(state)
                if logger:
                    logger.write(step, ev, "eval")
            if checkpointer and ((ckpt_every and step % ckpt_every == 0) or step == num_steps):
                checkpointer.save(state)
            t_last += time.perf_counter() - t_pause
    finally:
        bar.close()
    return state
