"""Resumable, deterministic writer of the RLDS-style TFDS demonstration dataset (array_record).

Format decision: TFDS **without TensorFlow**, array_record shards.
  Install sizes, fresh Python 3.12 venvs (``du -sm`` of the venv; an empty venv is 14 MB):
    tensorflow-datasets 4.9.10 + array_record 0.8.6 + importlib_resources      315 MB (+301 MB)
    ... + grain 0.2.18                                                          320 MB (+5 MB)
    ... + tensorflow-cpu 2.21 (instead of grain)                              1758 MB (+1443 MB)
  (The project venv already has numpy/protobuf/etils, so there the first line adds less.)
  Without TF, TFDS serialises examples (``FeaturesDict.serialize_example``: tf.train.Example
  protos from its bundled protobuf code), and reads array_record back with
  ``tfds.builder_from_directory(path).as_data_source(split)`` / ``tfds.data_source(...)``,
  decoding PNG with PIL and tensors with numpy. What needs TF (``as_dataset``, tfrecord,
  ``Image`` from ndarrays) is not used. ``importlib_resources`` must be installed (TFDS imports
  it without declaring it on Python 3.12).

Why our own writer instead of ``GeneratorBasedBuilder.download_and_prepare``: TFDS's writer is
all-or-nothing (it writes to an ``incomplete.*`` folder and shuffles examples by key hash at the
end), so a killed run restarts from zero. This writer produces TFDS's own layout itself:
  * records are ``features.serialize_example(episode)`` bytes written with
    ``ArrayRecordWriter(path, "group_size:1")`` exactly as TFDS's array_record adapter does;
  * shard names follow the split's ``filepathTemplate`` ``{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_INDEX}``
    (no "-of-N", so a shard's name never depends on how many follow);
  * ``dataset_info.json`` / ``features.json`` / ``metadata.json`` come from ``tfds.core.DatasetInfo``
    and are rewritten (atomically, under a file lock) after every completed shard, listing only
    completed shards, so ``tfds.builder_from_directory(path)`` works at any moment and never sees a
    half-written shard.

Resumability: episodes arrive in a fixed order and are cut into shards of ``episodes_per_shard``
(the last may be shorter). A shard is written to ``.tmp-<name>-<pid>``, fsynced and renamed when
complete; then ``progress-<split>.json`` (the manifest: shards with their episode ids, bytes,
sha256, the host that wrote them (``clover_jax.host.host_description``), and ``complete``) is
replaced atomically. A killed run loses at most the shard in progress;
a new writer on the same folder reads the manifest and continues after the last complete shard.
Shard bytes depend only on the episodes and ``episodes_per_shard``, so kill-and-resume gives
byte-identical shards to an uninterrupted run (tested in tests/test_dataset.py). The simulated
episodes themselves are bit-identical only on hosts of the same vector extension and library
versions (``clover_jax.host``): the shards' ``host`` says where each was rendered.

Usage (what the producer passes; one dict per episode, numpy arrays, T steps)::

    writer = RLDSWriter(path, "train", height=64, width=64, episodes_per_shard=64)
    skip = writer.num_episodes_done          # the producer may skip generating these ...
    writer.write(episode_iterator)           # ... or pass them again: known ids are skipped

    episode = dict(
        rgb=uint8[T, H, W, 3], depth=float32[T, H, W] (metres), robot_obs=float32[T, 15],
        scene_obs=float32[T, 24], action=float32[T, 7] (action[:, 6] in {-1, +1}),
        task=str,                       # one of the 34 TASK_NAMES (first task of a sequence)
        tasks=[str, ...],               # optional: one per segment of a multi-task sequence
        task_boundaries=[0, t1, ...],   # optional: start index of every segment (with `tasks`)
        instruction=str or [str, ...],  # one per segment
        scene="A".."D", seed=int, episode_id=str (unique, deterministic))
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import time
from typing import Any, Iterable, Sequence

import numpy as np

from clover_jax.data.rlds_format import (
    ACTION_DIM,
    DATASET_NAME,
    DATASET_VERSION,
    FILE_TEMPLATE,
    FORMAT_VERSION,
    LANG_DIM,
    ROBOT_OBS_DIM,
    SCENE_OBS_DIM,
    SCENES,
    DatasetFormatError,
    make_features,
    progress_path,
    read_json,
    shard_filename,
    write_json_atomic,
)
from clover_jax.host import host_description


class EpisodeError(ValueError):
    """An episode dict that does not follow the producer interface (message names the episode)."""


def default_encoder():
    """The project's frozen MiniLM (JAX), behind a sentence cache; `.encode(list[str])` -> dict."""
    from clover_jax.language import CachedInstructionEncoder, SentenceEncoder

    return CachedInstructionEncoder(SentenceEncoder.load(), precompute=False)


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def _task_names() -> tuple[str, ...]:
    from clover_jax.language import all_tasks

    return all_tasks()


def check_episode(ep: dict, height: int, width: int) -> dict:
    """Validate one producer episode; returns normalised fields (tasks, boundaries, instructions, T).

    Raises EpisodeError naming the episode and the offending field.
    """
    eid = ep.get("episode_id")
    name = f"episode {eid!r}"
    if not isinstance(eid, str) or not eid:
        raise EpisodeError(f"episode_id must be a non-empty str, got {eid!r}")
    shapes = {"rgb": (height, width, 3), "depth": (height, width), "robot_obs": (ROBOT_OBS_DIM,),
              "scene_obs": (SCENE_OBS_DIM,), "action": (ACTION_DIM,)}
    dtypes = {"rgb": np.uint8}
    T = None
    for key, shape in shapes.items():
        if key not in ep:
            raise EpisodeError(f"{name}: missing field {key!r}")
        a = np.asarray(ep[key])
        if T is None:
            T = a.shape[0] if a.ndim else 0
        if a.shape != (T, *shape):
            raise EpisodeError(f"{name}: {key} has shape {a.shape}, expected {(T, *shape)} (T={T}, HxW={height}x{width})")
        want = dtypes.get(key)
        if want is not None and a.dtype != want:
            raise EpisodeError(f"{name}: {key} has dtype {a.dtype}, expected {np.dtype(want)}")
        if want is None and not np.all(np.isfinite(a)):
            raise EpisodeError(f"{name}: {key} contains non-finite values")
    if T < 1:
        raise EpisodeError(f"{name}: has no steps")
    grip = np.asarray(ep["action"])[:, 6]
    if not np.all(np.isin(grip, (-1.0, 1.0))):
        raise EpisodeError(f"{name}: action[:, 6] (gripper) must be -1 or +1, got values {np.unique(grip)[:5]}")
    valid = _task_names()
    task = ep.get("task")
    tasks = list(ep.get("tasks") or [task])
    for t in tasks:
        if t not in valid:
            raise EpisodeError(f"{name}: unknown task {t!r} (expected one of clover_jax.envs.tasks.TASK_NAMES)")
    if task != tasks[0]:
        raise EpisodeError(f"{name}: task {task!r} is not tasks[0] ({tasks[0]!r})")
    bounds = [int(b) for b in ep.get("task_boundaries", [0])]
    if len(bounds) != len(tasks) or bounds[0] != 0 or any(b1 <= b0 for b0, b1 in zip(bounds, bounds[1:])) \
            or bounds[-1] >= T:
        raise EpisodeError(f"{name}: task_boundaries {bounds} must start at 0, increase strictly, stay below "
                           f"T={T}, and give one start per task ({len(tasks)} tasks)")
    instr = ep.get("instruction")
    instructions = [instr] if isinstance(instr, str) else list(instr or [])
    if len(instructions) != len(tasks) or not all(isinstance(s, str) and s.strip() for s in instructions):
        raise EpisodeError(f"{name}: instruction must be one non-empty str per task segment "
                           f"({len(tasks)} segments), got {instr!r}")
    if ep.get("scene") not in SCENES:
        raise EpisodeError(f"{name}: scene must be one of {SCENES}, got {ep.get('scene')!r}")
    if not isinstance(ep.get("seed"), (int, np.integer)):
        raise EpisodeError(f"{name}: seed must be an int, got {ep.get('seed')!r}")
    return {"T": T, "tasks": tasks, "bounds": bounds, "instructions": instructions}


def episode_to_example(ep: dict, norm: dict, embeddings: dict[str, np.ndarray]) -> dict:
    """Producer episode (checked by check_episode -> `norm`) -> the TFDS example dict.

    `embeddings` maps every instruction to its pooled float32 [LANG_DIM] vector.
    """
    T, bounds, instructions = norm["T"], norm["bounds"], norm["instructions"]
    seg = np.searchsorted(np.asarray(bounds), np.arange(T), side="right") - 1
    seg_last = set(b - 1 for b in bounds[1:]) | {T - 1}
    rgb = np.asarray(ep["rgb"], np.uint8)
    depth = np.asarray(ep["depth"], np.float32)
    robot = np.asarray(ep["robot_obs"], np.float32)
    scene = np.asarray(ep["scene_obs"], np.float32)
    action = np.asarray(ep["action"], np.float32)
    steps = []
    for t in range(T):
        s = int(seg[t])
        steps.append({
            "observation": {"rgb": _png(rgb[t]), "depth": depth[t], "robot_obs": robot[t], "scene_obs": scene[t]},
            "action": action[t],
            "language_instruction": instructions[s],
            "language_embedding": embeddings[instructions[s]],
            "segment_index": np.int32(s),
            "reward": np.float32(t in seg_last),
            "discount": np.float32(1.0),
            "is_first": t == 0,
            "is_last": t == T - 1,
            "is_terminal": t == T - 1,
        })
    meta = {"episode_id": ep["episode_id"], "task": norm["tasks"][0], "tasks": norm["tasks"],
            "instructions": instructions, "task_boundaries": np.asarray(bounds, np.int64),
            "scene": ep["scene"], "seed": int(ep["seed"]), "num_steps": T}
    return {"steps": steps, "episode_metadata": meta}


def serialize_deterministic(features, example: dict) -> bytes:
    """`features.serialize_example(example)` with deterministic proto serialisation.

    TFDS serialises the tf.train.Example with plain ``SerializeToString()``, whose map-entry order
    (the Example's feature map) varies between processes; byte-identical resumes need
    ``deterministic=True``. The bytes parse exactly like TFDS's own.
    """
    encoded = features.encode_example(example)
    proto = features._example_serializer.get_tf_example(encoded)  # same proto TFDS builds
    return proto.SerializeToString(deterministic=True)


@contextlib.contextmanager
def _locked(path: str):
    fd = os.open(os.path.join(path, ".lock"), os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def write_tfds_metadata(path: str, height: int, width: int, lang_dim: int = LANG_DIM,
                        description: str = "", scene_signature: str | None = None,
                        action_space: dict | None = None, pair_goal: str | None = None) -> None:
    """(Re)write dataset_info.json, features.json, metadata.json for every split's completed shards.

    scene_signature: `clover_jax.envs.scene.appearance_signature()` of the scenes the frames were
    rendered from (None: not rendered from them, e.g. synthetic test data; the key is left out).
    action_space: `clover_jax.envs.env.action_space(config)` of the env the actions were taken in
    (None: left out; readers then assume the legacy target frame).
    pair_goal: how the policy loader pairs frames with goals (None: left out, frame t with t + k;
    "last_frame": every frame with its episode's last frame, e.g. data_pipelines.held_goal_dagger's).

    Call under the directory lock. Files are produced in a staging folder and renamed into place
    (dataset_info.json last), so a reader sees either the old or the new metadata.
    """
    import tensorflow_datasets as tfds
    from tensorflow_datasets.core import dataset_info as dsi, naming, splits as splits_lib

    split_infos = []
    for name in sorted(os.listdir(path)):
        if not (name.startswith("progress-") and name.endswith(".json")):
            continue
        prog = read_json(os.path.join(path, name))
        if not prog or not prog["shards"]:
            continue
        split = prog["split"]
        tmpl = naming.ShardedFileTemplate(data_dir=path, template=FILE_TEMPLATE, dataset_name=DATASET_NAME,
                                          split=split, filetype_suffix="array_record")
        split_infos.append(splits_lib.SplitInfo(
            name=split, shard_lengths=[s["num_episodes"] for s in prog["shards"]],
            num_bytes=sum(s["num_bytes"] for s in prog["shards"]), filename_template=tmpl))
    identity = dsi.DatasetIdentity(name=DATASET_NAME, version=tfds.core.Version(DATASET_VERSION), data_dir=path,
                                   module_name="data_pipelines.rlds_dataset")
    info = tfds.core.DatasetInfo(
        builder=identity, description=description or "CLOVER-JAX scripted-expert demonstrations (RLDS episodes).",
        features=make_features(height, width, lang_dim),
        metadata=tfds.core.MetadataDict(height=int(height), width=int(width), lang_dim=int(lang_dim),
                                        format_version=FORMAT_VERSION,
                                        **({"scene_signature": scene_signature} if scene_signature else {}),
                                        **({"action_space": dict(action_space)} if action_space else {}),
                                        **({"pair_goal": pair_goal} if pair_goal else {})),
        split_dict=splits_lib.SplitDict(split_infos), disable_shuffling=True)
    info.set_file_format("array_record")
    stage = os.path.join(path, f".meta-tmp-{os.getpid()}")
    os.makedirs(stage, exist_ok=True)
    info.write_to_directory(stage)
    names = sorted(os.listdir(stage), key=lambda n: n == "dataset_info.json")
    for n in names:
        os.replace(os.path.join(stage, n), os.path.join(path, n))
    os.rmdir(stage)


class RLDSWriter:
    """Writes one split of the dataset in `path`, resumably (see module docstring).

    Args:
        path: the dataset directory (created if needed). Several splits share one directory.
        split: split name ("train", "validation", ...).
        height, width: image resolution; every episode must match.
        episodes_per_shard: episodes per shard file (fixed for a split: resuming with another value
            is an error, since it would change the shard bytes).
        encoder: anything with `.encode(list[str]) -> {"pooled": [N, 384], ...}`; default: the
            project's MiniLM (:func:`default_encoder`, loaded on first use).
        progress: show a tqdm bar (episodes/s).
        scene_signature: the appearance signature of the scenes the frames come from
            (`clover_jax.envs.scene.appearance_signature()`), recorded in metadata.json; a split
            of another signature cannot join the directory or resume it.
        action_space: the env's action space (`clover_jax.envs.env.action_space`), recorded the
            same way and guarded the same way.
        pair_goal: None, or "last_frame" (clover_jax.data.rlds_format.PAIR_GOALS): every frame's
            policy goal is its episode's last frame; recorded and guarded the same way.
    """

    def __init__(self, path: str, split: str, *, height: int, width: int, episodes_per_shard: int = 64,
                 encoder: Any = None, progress: bool = True, description: str = "",
                 scene_signature: str | None = None, action_space: dict | None = None,
                 pair_goal: str | None = None):
        from clover_jax.data.rlds_format import PAIR_GOALS

        if pair_goal is not None and pair_goal not in PAIR_GOALS:
            raise ValueError(f"pair_goal must be None or one of {PAIR_GOALS}, got {pair_goal!r}")
        if not split or not split.replace("_", "").isalnum():
            raise ValueError(f"split name must be alphanumeric/underscore, got {split!r}")
        if episodes_per_shard < 1:
            raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
        self.path, self.split = os.fspath(path), split
        self.height, self.width = int(height), int(width)
        self.episodes_per_shard = int(episodes_per_shard)
        self.progress, self.description = progress, description
        self._encoder = encoder
        self._emb_cache: dict[str, np.ndarray] = {}
        # each shard names the host that rendered it: simulated episodes differ between hosts of
        # another vector extension (clover_jax.host), so a split resumed elsewhere says so
        self._host = host_description()
        self._features = make_features(self.height, self.width)
        os.makedirs(self.path, exist_ok=True)
        self.config = {"height": self.height, "width": self.width, "episodes_per_shard": self.episodes_per_shard,
                       "lang_dim": LANG_DIM, "format_version": FORMAT_VERSION,
                       "features_sha256": hashlib.sha256(json.dumps(self._features.to_json(), sort_keys=True)
                                                         .encode()).hexdigest()}
        self.scene_signature = scene_signature or None
        if self.scene_signature:
            self.config["scene_signature"] = self.scene_signature
        self.action_space = dict(action_space) if action_space else None
        if self.action_space:
            self.config["action_space"] = self.action_space
        self.pair_goal = pair_goal
        if self.pair_goal:
            self.config["pair_goal"] = self.pair_goal
        with _locked(self.path):
            self._check_other_splits()
            prog = read_json(progress_path(self.path, split))
            if prog is None:
                prog = {"split": split, "config": self.config, "shards": [], "complete": False}
            elif prog.get("config") != self.config:
                raise DatasetFormatError(
                    f"{progress_path(self.path, split)} was written with config {prog.get('config')}, "
                    f"this writer has {self.config}: resume with the same settings or use a new directory")
            self._prog = prog
            self._verify_shards()
            for n in os.listdir(self.path):  # leftovers of a killed run (never listed anywhere)
                if n.startswith(f".tmp-{shard_filename(split, 0)[:-5]}"):
                    os.remove(os.path.join(self.path, n))

    def _check_other_splits(self):
        meta = read_json(os.path.join(self.path, "metadata.json"))
        if meta and (meta.get("height"), meta.get("width")) != (self.height, self.width):
            raise DatasetFormatError(f"{self.path!r} holds a dataset at {meta.get('height')}x{meta.get('width')}; "
                                     f"cannot add split {self.split!r} at {self.height}x{self.width}")
        if meta and meta.get("scene_signature") != self.scene_signature:
            raise DatasetFormatError(f"{self.path!r} holds frames of scene appearance {meta.get('scene_signature')}; "
                                     f"cannot add split {self.split!r} rendered with {self.scene_signature}")
        if meta and meta.get("action_space") != self.action_space:
            raise DatasetFormatError(f"{self.path!r} holds actions in the action space {meta.get('action_space')}; "
                                     f"cannot add split {self.split!r} with actions in {self.action_space}")
        if meta and meta.get("pair_goal") != self.pair_goal:
            raise DatasetFormatError(f"{self.path!r} pairs frames with goals as {meta.get('pair_goal') or 'frame t + k'}; "
                                     f"cannot add split {self.split!r} paired as {self.pair_goal or 'frame t + k'}")

    def _verify_shards(self):
        for s in self._prog["shards"]:
            f = os.path.join(self.path, s["file"])
            if not os.path.exists(f) or os.path.getsize(f) != s["num_bytes"]:
                raise DatasetFormatError(f"shard {f!r} listed in {progress_path(self.path, self.split)} is missing or "
                                         f"has the wrong size (expected {s['num_bytes']} bytes)")

    @property
    def complete(self) -> bool:
        return bool(self._prog["complete"])

    @property
    def done_episode_ids(self) -> list[str]:
        """Episode ids in completed shards, in write order."""
        return [e for s in self._prog["shards"] for e in s["episode_ids"]]

    @property
    def num_episodes_done(self) -> int:
        return sum(s["num_episodes"] for s in self._prog["shards"])

    def _embed(self, sentences: Sequence[str]) -> dict[str, np.ndarray]:
        missing = [s for s in dict.fromkeys(sentences) if s not in self._emb_cache]
        if missing:
            if self._encoder is None:
                self._encoder = default_encoder()
            pooled = np.asarray(self._encoder.encode(list(missing))["pooled"], np.float32)
            if pooled.shape != (len(missing), LANG_DIM):
                raise ValueError(f"encoder returned pooled {pooled.shape}, expected {(len(missing), LANG_DIM)}")
            self._emb_cache.update(zip(missing, pooled))
        return {s: self._emb_cache[s] for s in sentences}

    def _commit_shard(self, records: list[tuple[str, bytes, int]]) -> None:
        from array_record.python.array_record_module import ArrayRecordWriter

        index = len(self._prog["shards"])
        name = shard_filename(self.split, index)
        final = os.path.join(self.path, name)
        tmp = os.path.join(self.path, f".tmp-{name}-{os.getpid()}")
        w = ArrayRecordWriter(tmp, "group_size:1")
        for _, rec, _ in records:
            w.write(rec)
        w.close()
        with open(tmp, "rb") as f:
            sha = hashlib.sha256(f.read()).hexdigest()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        entry = {"index": index, "file": name, "num_episodes": len(records), "num_steps": sum(r[2] for r in records),
                 "num_bytes": os.path.getsize(final), "sha256": sha, "episode_ids": [r[0] for r in records],
                 "host": self._host}
        with _locked(self.path):
            self._prog["shards"].append(entry)
            write_json_atomic(progress_path(self.path, self.split), self._prog)
            write_tfds_metadata(self.path, self.height, self.width, description=self.description,
                                scene_signature=self.scene_signature, action_space=self.action_space,
                                pair_goal=self.pair_goal)

    def write(self, episodes: Iterable[dict], total: int | None = None) -> dict:
        """Write all `episodes` (fixed order) and mark the split complete; returns a summary dict.

        Episodes whose id is already in a completed shard must come first and in manifest order;
        they are skipped without being encoded. The producer may leave any of them out (a resumed
        generator restarts at a batch boundary, so it re-yields only the last few), but not
        re-yield one after a later one.
        `total`: number of episodes expected in all (for the progress bar only).
        """
        if self.complete:
            raise DatasetFormatError(f"split {self.split!r} in {self.path!r} is already complete "
                                     f"({self.num_episodes_done} episodes); write to a new directory")
        done = self.done_episode_ids
        pos = 0
        done_pos = {e: i for i, e in enumerate(done)}
        seen: set[str] = set(done)
        buffer: list[tuple[str, bytes, int]] = []
        n_new = steps_new = 0
        t0 = time.perf_counter()
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=total, initial=len(done), unit="ep", desc=f"write {self.split}", smoothing=0.1)
        try:
            for ep in episodes:
                eid = ep.get("episode_id")
                if eid in done_pos:
                    if done_pos[eid] < pos:
                        raise DatasetFormatError(
                            f"episode {eid!r} is already in a completed shard but arrived out of manifest order "
                            f"(after {done[pos - 1]!r}): the producer's order changed")
                    pos = done_pos[eid] + 1
                    continue
                if 0 < pos < len(done):
                    raise DatasetFormatError(f"the iterator repeated only {pos} of the {len(done)} completed episodes "
                                             f"before new episode {eid!r}: the producer's order changed")
                pos = len(done)
                if eid in seen:
                    raise EpisodeError(f"duplicate episode_id {eid!r}")
                norm = check_episode(ep, self.height, self.width)
                seen.add(eid)
                ex = episode_to_example(ep, norm, self._embed(norm["instructions"]))
                buffer.append((eid, serialize_deterministic(self._features, ex), norm["T"]))
                n_new += 1
                steps_new += norm["T"]
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(steps_s=f"{steps_new / max(time.perf_counter() - t0, 1e-9):.0f}")
                if len(buffer) == self.episodes_per_shard:
                    self._commit_shard(buffer)
                    buffer = []
            if buffer:
                self._commit_shard(buffer)
            if not self._prog["shards"]:
                raise DatasetFormatError(f"no episodes were given for split {self.split!r}")
            with _locked(self.path):
                self._prog["complete"] = True
                write_json_atomic(progress_path(self.path, self.split), self._prog)
                write_tfds_metadata(self.path, self.height, self.width, description=self.description,
                                    scene_signature=self.scene_signature, action_space=self.action_space,
                                    pair_goal=self.pair_goal)
        finally:
            if bar is not None:
                bar.close()
        dt = time.perf_counter() - t0
        return {"split": self.split, "path": self.path, "episodes_total": self.num_episodes_done,
                "episodes_written": n_new, "steps_written": steps_new, "shards": len(self._prog["shards"]),
                "bytes": sum(s["num_bytes"] for s in self._prog["shards"]), "seconds": dt,
                "episodes_per_s": n_new / dt if dt > 0 else float("nan")}


def write_split(path: str, split: str, episodes: Iterable[dict], *, height: int, width: int,
                episodes_per_shard: int = 64, encoder: Any = None, progress: bool = True,
                total: int | None = None, scene_signature: str | None = None,
                action_space: dict | None = None, pair_goal: str | None = None) -> dict:
    """Convenience: RLDSWriter(...).write(episodes); resumes when `path` holds a partial split."""
    w = RLDSWriter(path, split, height=height, width=width, episodes_per_shard=episodes_per_shard,
                   encoder=encoder, progress=progress, scene_signature=scene_signature, action_space=action_space,
                   pair_goal=pair_goal)
    return w.write(episodes, total=total)
