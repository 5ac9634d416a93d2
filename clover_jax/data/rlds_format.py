"""The on-disk format of the demonstration dataset: an RLDS-style TFDS dataset in array_record.

Writing lives in ``data_pipelines/rlds_dataset.py``; this module holds what writer and readers
share (feature spec, names, the progress manifest) and the checked way to open a split.

Format decision (measured install sizes in ``data_pipelines/rlds_dataset.py``'s docstring):
TFDS without TensorFlow. ``tensorflow-datasets`` + ``array_record`` + ``importlib_resources``
encode (``FeaturesDict.serialize_example``), and decode (``tfds.builder_from_directory(path)
.as_data_source(split)``, ``tfds.data_source(name, data_dir=...)``) with numpy/PIL only;
TensorFlow would add well over a gigabyte for nothing this project needs.

Directory layout (``path`` is the TFDS builder directory; put it at
``<data_dir>/clover_rlds/1.0.0`` to also open it with ``tfds.data_source("clover_rlds",
data_dir=<data_dir>)``)::

    path/
      dataset_info.json  features.json        TFDS metadata (rewritten after every shard)
      clover_rlds-<split>.array_record-00000  shard files, one record = one episode
      progress-<split>.json                   the writer's manifest (shards, episode ids, complete)
      stats-<split>.json                      loader statistics cache (written by the loaders)

Records: **one record per episode** (RLDS convention: ``steps`` is a nested
``tfds.features.Dataset``; episode metadata stored once). Loaders do not decode an episode per
sample: they decode every episode of a split once, sequentially, into a frame table (see
``clover_jax/data/loaders.py``) and gather frames from it, so per-episode records cost nothing
at training time and keep the dataset a plain RLDS dataset for other consumers.

Per step (``steps``)::

    observation/rgb        uint8   [H, W, 3]   PNG-encoded
    observation/depth      float32 [H, W]      metres, zlib-compressed raw bytes
    observation/robot_obs  float32 [15]
    observation/scene_obs  float32 [24]
    action                 float32 [7]         last element gripper in {-1, +1}
    language_instruction   string              the instruction of the step's task segment
    language_embedding     float32 [384]       pooled sentence embedding of that instruction
    segment_index          int32               index of the step's task segment
    reward                 float32             1 on the last step of each task segment, else 0
    discount               float32             1
    is_first / is_last / is_terminal  bool     first step / last step / last step (success)

Per episode (``episode_metadata``): ``episode_id``, ``task`` (first task), ``tasks`` (one per
segment), ``instructions`` (one per segment), ``task_boundaries`` (int64 start index of every
segment, first = 0), ``scene`` (A-D), ``seed``, ``num_steps``.
Dataset metadata (TFDS ``MetadataDict``, in ``metadata.json``): ``height``, ``width``,
``lang_dim``, ``format_version``.
"""
from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

DATASET_NAME = "clover_rlds"
DATASET_VERSION = "1.0.0"
FORMAT_VERSION = 1
FILE_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_INDEX}"
LANG_DIM = 384
ROBOT_OBS_DIM = 15
SCENE_OBS_DIM = 24
ACTION_DIM = 7
SCENES = ("A", "B", "C", "D")
# metadata "pair_goal": how the policy loader pairs frames with goals (absent: frame t with t + k)
PAIR_GOALS = ("last_frame",)  # every frame with its episode's last frame


class DatasetFormatError(ValueError):
    """A dataset directory that is missing, incomplete, or not what the caller expects."""


def shard_filename(split: str, index: int) -> str:
    """File name of shard `index` of `split` (matches FILE_TEMPLATE as TFDS expands it)."""
    return f"{DATASET_NAME}-{split}.array_record-{index:05d}"


def progress_path(path: str, split: str) -> str:
    return os.path.join(path, f"progress-{split}.json")


def make_features(height: int, width: int, lang_dim: int = LANG_DIM):
    """The TFDS FeaturesDict of one episode record (see module docstring)."""
    import tensorflow_datasets as tfds

    tf = tfds.features
    steps = tf.Dataset({
        "observation": tf.FeaturesDict({
            "rgb": tf.Image(shape=(height, width, 3), dtype=np.uint8, encoding_format="png"),
            "depth": tf.Tensor(shape=(height, width), dtype=np.float32, encoding="zlib"),
            "robot_obs": tf.Tensor(shape=(ROBOT_OBS_DIM,), dtype=np.float32),
            "scene_obs": tf.Tensor(shape=(SCENE_OBS_DIM,), dtype=np.float32),
        }),
        "action": tf.Tensor(shape=(ACTION_DIM,), dtype=np.float32),
        "language_instruction": tf.Text(),
        "language_embedding": tf.Tensor(shape=(lang_dim,), dtype=np.float32),
        "segment_index": tf.Scalar(dtype=np.int32),
        "reward": tf.Scalar(dtype=np.float32),
        "discount": tf.Scalar(dtype=np.float32),
        "is_first": tf.Scalar(dtype=np.bool_),
        "is_last": tf.Scalar(dtype=np.bool_),
        "is_terminal": tf.Scalar(dtype=np.bool_),
    })
    meta = tf.FeaturesDict({
        "episode_id": tf.Text(),
        "task": tf.Text(),
        "tasks": tf.Sequence(tf.Text()),
        "instructions": tf.Sequence(tf.Text()),
        "task_boundaries": tf.Sequence(tf.Scalar(dtype=np.int64)),
        "scene": tf.Text(),
        "seed": tf.Scalar(dtype=np.int64),
        "num_steps": tf.Scalar(dtype=np.int64),
    })
    return tf.FeaturesDict({"steps": steps, "episode_metadata": meta})


def read_json(path: str) -> dict | None:
    """The JSON object in `path`, or None when the file does not exist."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        return None


def write_json_atomic(path: str, obj: Any) -> None:
    """Write JSON to `path` via a temporary file + os.replace (readers never see half a file)."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def dataset_metadata(path: str) -> dict:
    """Check `path` is a dataset directory written by this project; returns its metadata dict.

    Returns dict(height, width, lang_dim, format_version, splits={split: progress manifest}).
    Raises DatasetFormatError naming the path when the directory or its metadata is missing.
    """
    if not os.path.isdir(path):
        raise DatasetFormatError(f"dataset directory {path!r} does not exist (expected a folder written by "
                                 "data_pipelines.rlds_dataset with dataset_info.json and shard files)")
    info = os.path.join(path, "dataset_info.json")
    meta = read_json(os.path.join(path, "metadata.json"))
    if not os.path.exists(info) or meta is None:
        raise DatasetFormatError(f"{path!r} has no TFDS metadata (dataset_info.json / metadata.json): not a dataset "
                                 "directory, or no shard was completed yet")
    splits = {}
    for name in sorted(os.listdir(path)):
        if name.startswith("progress-") and name.endswith(".json"):
            split = name[len("progress-"):-len(".json")]
            splits[split] = read_json(os.path.join(path, name))
    return {**meta, "splits": splits}


def open_split(path: str, split: str, *, height: int | None = None, width: int | None = None,
               require_complete: bool = True):
    """Open one split for random access; checks completeness and resolution first.

    Args:
        path: the dataset (TFDS builder) directory.
        split: e.g. "train" or "validation".
        height, width: the resolution the caller's config expects (None: accept any).
        require_complete: refuse a split whose writer has not finished.
    Returns:
        (source, metadata): a TFDS ``ArrayRecordDataSource`` (``len``, ``source[i]`` -> decoded
        episode dict with ``steps`` (a sequence of step dicts) and ``episode_metadata``) and the
        dict from :func:`dataset_metadata`.
    """
    meta = dataset_metadata(path)
    prog = meta["splits"].get(split)
    if prog is None:
        have = ", ".join(sorted(meta["splits"])) or "none"
        raise DatasetFormatError(f"dataset {path!r} has no split {split!r} (splits present: {have})")
    if require_complete and not prog.get("complete"):
        raise DatasetFormatError(
            f"split {split!r} of {path!r} is partially written ({len(prog.get('shards', []))} complete shards, "
            f"{sum(s['num_episodes'] for s in prog.get('shards', []))} episodes; the writer has not finished): "
            "resume the writer, or pass require_complete=False to read the complete shards only")
    for key, want in (("height", height), ("width", width)):
        if want is not None and int(meta[key]) != int(want):
            raise DatasetFormatError(
                f"dataset {path!r} was written at {meta['height']}x{meta['width']} (HxW) but {want} was expected for "
                f"{key} ({height}x{width} asked); regenerate the data or change the config's image size")
    if not prog.get("shards"):
        raise DatasetFormatError(f"split {split!r} of {path!r} has no complete shard")
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(path)
    if split not in builder.info.splits:
        raise DatasetFormatError(f"dataset_info.json in {path!r} does not list split {split!r}")
    return builder.as_data_source(split), meta
