"""CALVIN-like language annotations for the 34 tasks, and cached sentence embeddings for them.

The sentences live in ``instructions.json`` beside this module (written for this project). For
every task there are 8-14 training paraphrases and exactly one held-out validation sentence that
occurs in no task's training set. Task order is the order of the JSON keys, which is the project's
canonical task order.

    train_instructions("open_drawer")     -> ("open the drawer", "pull the drawer open", ...)
    validation_instruction("open_drawer") -> "yank the drawer outwards by its handle"

Embeddings of the fixed sets may be cached (:func:`embed_instruction_set`,
:class:`CachedInstructionEncoder`), but any sentence not in the cache goes through the encoder.
"""
from __future__ import annotations

import functools
import importlib.resources
import json
from typing import Any, Iterable, Sequence

import numpy as np

DATA_FILE = "instructions.json"
MIN_TRAIN, MAX_TRAIN = 8, 14


class UnknownTaskError(KeyError):
    """An unknown task name; the message lists the valid names."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


def _normalise(s: str) -> str:
    return " ".join(s.lower().split())


@functools.cache
def _data() -> dict[str, dict[str, Any]]:
    res = importlib.resources.files(__package__).joinpath(DATA_FILE)
    try:
        raw = json.loads(res.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"language annotation file {res} is missing") from None
    tasks = raw.get("tasks") if isinstance(raw, dict) else None
    if not isinstance(tasks, dict) or not tasks:
        raise ValueError(f"{res}: expected a top-level object with a non-empty 'tasks' mapping")
    seen_train: dict[str, str] = {}
    for task, entry in tasks.items():
        train, val = entry.get("train"), entry.get("validation")
        if not (isinstance(train, list) and all(isinstance(s, str) and s.strip() for s in train)):
            raise ValueError(f"{res}: task {task!r}: 'train' must be a list of non-empty strings")
        if not MIN_TRAIN <= len(train) <= MAX_TRAIN:
            raise ValueError(f"{res}: task {task!r} has {len(train)} training sentences, expected {MIN_TRAIN}-{MAX_TRAIN}")
        if not (isinstance(val, str) and val.strip()):
            raise ValueError(f"{res}: task {task!r}: 'validation' must be one non-empty string")
        for s in train:
            other = seen_train.setdefault(_normalise(s), task)
            if other != task or train.count(s) > 1:
                raise ValueError(f"{res}: training sentence {s!r} appears more than once ({other!r}, {task!r})")
    for task, entry in tasks.items():
        owner = seen_train.get(_normalise(entry["validation"]))
        if owner is not None:
            raise ValueError(
                f"{res}: validation sentence of {task!r} ({entry['validation']!r}) is also a training sentence of {owner!r}"
            )
    return {t: {"train": tuple(e["train"]), "validation": e["validation"]} for t, e in tasks.items()}


def all_tasks() -> tuple[str, ...]:
    """The 34 task names in the project's canonical order."""
    return tuple(_data())


def _entry(task: str) -> dict[str, Any]:
    data = _data()
    if not isinstance(task, str) or task not in data:
        raise UnknownTaskError(f"unknown task {task!r}; valid tasks are: {', '.join(data)}")
    return data[task]


def train_instructions(task: str) -> tuple[str, ...]:
    """Training paraphrases of ``task`` (8-14 strings). Raises UnknownTaskError (a KeyError)."""
    return _entry(task)["train"]


def validation_instruction(task: str) -> str:
    """The single held-out validation sentence of ``task``. Raises UnknownTaskError (a KeyError)."""
    return _entry(task)["validation"]


def all_sentences(split: str = "all", tasks: Iterable[str] | None = None) -> list[str]:
    """Sentences of ``split`` ('train', 'validation' or 'all') for ``tasks`` (default: all), in task order."""
    if split not in ("train", "validation", "all"):
        raise ValueError(f"split must be 'train', 'validation' or 'all', got {split!r}")
    out: list[str] = []
    for t in all_tasks() if tasks is None else tasks:
        if split in ("train", "all"):
            out.extend(train_instructions(t))
        if split in ("validation", "all"):
            out.append(validation_instruction(t))
    return out


def embed_instruction_set(
    encoder: Any, split: str = "all", tasks: Iterable[str] | None = None, batch_size: int = 64
) -> dict[str, dict[str, np.ndarray]]:
    """Encode the fixed instruction sentences once.

    Args:
        encoder: a :class:`clover_jax.language.minilm.SentenceEncoder` (anything with ``encode``).
        split, tasks: which sentences (see :func:`all_sentences`).
        batch_size: sentences per encoder call.
    Returns:
        ``{sentence: {"tokens": float32 [L, 384], "mask": bool [L], "pooled": float32 [384]}}`` (numpy).
    """
    sentences = list(dict.fromkeys(all_sentences(split, tasks)))
    return _encode_to_numpy(encoder, sentences, batch_size)


def _encode_to_numpy(encoder: Any, sentences: Sequence[str], batch_size: int) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    for i in range(0, len(sentences), batch_size):
        chunk = list(sentences[i : i + batch_size])
        enc = {k: np.asarray(v) for k, v in encoder.encode(chunk).items()}
        for j, s in enumerate(chunk):
            out[s] = {k: enc[k][j] for k in ("tokens", "mask", "pooled")}
    return out


class CachedInstructionEncoder:
    """Encoder front-end with a cache pre-filled with the fixed instruction sets.

    ``encode(sentences)`` returns the same dict as ``SentenceEncoder.encode`` (numpy arrays:
    tokens [B, L, 384], mask [B, L], pooled [B, 384]); sentences not cached yet are run through
    the encoder (and then cached), so new instructions always work.
    """

    def __init__(self, encoder: Any, precompute: bool = True, tasks: Iterable[str] | None = None, batch_size: int = 64):
        self.encoder = encoder
        self.batch_size = batch_size
        self.cache: dict[str, dict[str, np.ndarray]] = (
            embed_instruction_set(encoder, "all", tasks, batch_size) if precompute else {}
        )

    def encode(self, sentences: str | Sequence[str]) -> dict[str, np.ndarray]:
        if isinstance(sentences, str):
            sentences = [sentences]
        sentences = list(sentences)
        if not sentences:
            raise ValueError("encode() got an empty list of sentences; pass at least one instruction")
        for i, s in enumerate(sentences):
            if not isinstance(s, str):
                raise TypeError(f"encode(): sentence {i} is {type(s).__name__} ({s!r}), expected str")
        missing = [s for s in dict.fromkeys(sentences) if s not in self.cache]
        if missing:
            self.cache.update(_encode_to_numpy(self.encoder, missing, self.batch_size))
        rows = [self.cache[s] for s in sentences]
        return {k: np.stack([r[k] for r in rows]) for k in ("tokens", "mask", "pooled")}
