"""Reading RLDS episodes from a tensorflow-datasets data directory.

A dataset lives in ``<data_dir>/<name>/<version>/`` (what ``tfds`` writes, what Open
X-Embodiment and DROID ship). Two file formats:

- ``array_record``: random access through ``builder.as_data_source`` (no TensorFlow).
- ``tfrecord``: sequential reads through ``builder.as_dataset`` (needs TensorFlow, imported only
  here, only then: it takes seconds to import). A range of episodes ``[a, b)`` is read as the
  tfds sub-split ``train[a:b]``, which starts at the right file.

Either way, episode ``i`` is the ``i``-th example of the split in file order, and an episode
comes back as a flat dict ``{path: value}`` over the requested ``/``-separated paths:
``steps/...`` values stacked over the steps (``[T, ...]`` arrays; text as a list of ``T``
strings), ``episode_metadata/...`` values as they are (text as ``str``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import tensorflow_datasets as tfds
from etils import epath

from fisjax.data import validation

_VERSION_RE = re.compile(r"^\d+\.\d+\.\d+$")


def find_version_dir(data_dir: epath.PathLike, name: str,
                     version: str | None = None) -> epath.Path | None:
  """``<data_dir>/<name>/<version>`` holding a dataset_info.json, or None.

  Args:
    data_dir: the tfds data directory (local path or any ``etils.epath`` URL such as ``gs://``).
    name: the dataset's folder name; may include a builder config (``"droid/droid_100"``) or a
      version (``"bridge/0.1.0"``).
    version: ``"1.2.0"``; None or ``""`` takes the highest version present.
  """
  root = epath.Path(data_dir) / name
  if (root / "dataset_info.json").exists():
    return root
  if version:
    path = root / version
    return path if (path / "dataset_info.json").exists() else None
  if not root.is_dir():
    return None
  versions = [p for p in root.iterdir()
              if _VERSION_RE.match(p.name) and (p / "dataset_info.json").exists()]
  if not versions:
    return None
  return max(versions, key=lambda p: tuple(int(x) for x in p.name.split(".")))


def entry_version(entry) -> str | None:
  """A config's dataset entry's ``version``: None where it is missing or ``""`` (the highest
  version present, :func:`find_version_dir`)."""
  return entry.get("version", None) or None


def entry_version_dir(entry) -> epath.Path | None:
  """The ``<data_dir>/<name>/<version>`` folder of a config's dataset entry, or None when it is
  not there."""
  return find_version_dir(entry["data_dir"], entry["name"], entry_version(entry))


def read_metadata(data_dir: epath.PathLike, name: str,
                  version: str | None = None) -> dict | None:
  """The ``metadata.json`` (how the dataset was made, :mod:`fisjax.data.rlds_writer`) of the
  dataset ``<data_dir>/<name>/<version>`` (:func:`find_version_dir`), or None when the dataset
  or the file is not there or holds no JSON object."""
  path = find_version_dir(data_dir, name, version)
  if path is None or not (path / "metadata.json").exists():
    return None
  meta = json.loads((path / "metadata.json").read_text())
  return meta if isinstance(meta, dict) else None


class DatasetError(ValueError):
  """A dataset folder that is incomplete or damaged; the message names the folder and files."""


def _open_builder(name: str, version_dir: epath.Path):
  """``tfds.builder_from_directory``, with errors that say what is wrong with the folder (tfds
  blames "an old TFDS version" for a missing ``features.json``)."""
  missing = [f for f in ("dataset_info.json", "features.json") if not (version_dir / f).exists()]
  if missing:
    raise DatasetError(
        f"dataset {name!r}: {version_dir} has no {' and no '.join(missing)}: the dataset folder "
        "is incomplete (a copy that did not finish, or files deleted); copy it again or rebuild "
        "it")
  try:
    return tfds.builder_from_directory(str(version_dir))
  except Exception as e:
    raise DatasetError(f"dataset {name!r}: {version_dir} cannot be opened as a tfds dataset: "
                       f"{type(e).__name__}: {str(e)[:300]}") from e


def _import_tf():
  """TensorFlow, imported on first use, kept off any GPU (JAX owns the accelerators)."""
  import tensorflow as tf  # noqa: PLC0415
  try:
    tf.config.set_visible_devices([], "GPU")
  except RuntimeError:  # already initialised by the user: leave it alone
    pass
  return tf


def _lookup(tree: Any, parts: Sequence[str]) -> Any:
  """``tree[a][b]...`` for ``parts``; a key may itself hold ``/`` (kuka's
  ``clip_function_input/base_pose_tool_reached``): the longest matching join is taken."""
  i = 0
  while i < len(parts):
    for j in range(len(parts), i, -1):
      key = "/".join(parts[i:j])
      if key in tree:
        tree, i = tree[key], j
        break
    else:
      raise KeyError("/".join(parts[i:]))
  return tree


def _text(value) -> str:
  return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _is_text(feature) -> bool:
  return isinstance(feature, tfds.features.Text)


def _image_paths(features, prefix: str = "") -> list[str]:
  """Paths of every Image feature (to skip decoding those we do not read)."""
  out = []
  if isinstance(features, tfds.features.Image):
    return [prefix.rstrip("/")]
  if isinstance(features, tfds.features.Sequence):
    return _image_paths(features.feature, prefix)
  if isinstance(features, tfds.features.FeaturesDict):
    for key, sub in features.items():
      out += _image_paths(sub, f"{prefix}{key}/")
  return out


def _nest(paths: Sequence[str], leaf) -> dict:
  tree: dict = {}
  for path in paths:
    node = tree
    parts = path.split("/")
    for part in parts[:-1]:
      node = node.setdefault(part, {})
    node[parts[-1]] = leaf()
  return tree


class RldsSource:
  """One split of one RLDS dataset, read episode by episode.

  Attributes:
    name: the dataset's name (for messages).
    version_dir: its tfds folder.
    builder: the ``tfds`` read-only builder.
    features: its ``tfds.features.FeaturesDict``.
    num_episodes: episodes in the split.
    file_format: ``"array_record"`` or ``"tfrecord"``.
  """

  def __init__(self, name: str, data_dir: epath.PathLike, version: str | None = None,
               split: str = "train"):
    version_dir = find_version_dir(data_dir, name, version)
    if version_dir is None:
      root = epath.Path(data_dir)
      present = sorted(p.name for p in root.iterdir()) if root.is_dir() else []
      raise FileNotFoundError(
          f"dataset {name!r}: no tfds dataset (a dataset_info.json) under "
          f"{root / name}{'/' + version if version else '/<version>'}; {root} holds {present}")
    self.name = name
    self.version_dir = version_dir
    self.builder = _open_builder(name, version_dir)
    self.features = self.builder.info.features
    if split not in self.builder.info.splits:
      raise ValueError(f"dataset {name!r}: no split {split!r}; it has "
                       f"{sorted(self.builder.info.splits)}")
    self.split = split
    self.num_episodes = int(self.builder.info.splits[split].num_examples)
    self.file_format = self.builder.info.file_format.value
    self._data_sources: dict = {}  # array_record readers, one per set of decoded paths

  def feature(self, path: str):
    """The tfds feature at ``path`` (``steps/observation/image``), or None if absent."""
    node = self.features
    parts = path.split("/")
    i = 0
    while i < len(parts):
      if isinstance(node, tfds.features.Sequence):
        node = node.feature
      if not isinstance(node, tfds.features.FeaturesDict):
        return None
      keys = ["/".join(parts[i:j]) for j in range(len(parts), i, -1)]
      key = next((k for k in keys if k in node), None)  # a key may hold "/" (see _lookup)
      if key is None:
        return None
      node, i = node[key], i + len(key.split("/"))
    return node

  def feature_paths(self) -> list[str]:
    """Every leaf feature path (for error messages)."""
    out = []

    def walk(node, prefix):
      if isinstance(node, tfds.features.Sequence):
        node = node.feature
      if isinstance(node, tfds.features.FeaturesDict):
        for key, sub in node.items():
          walk(sub, f"{prefix}{key}/")
      else:
        out.append(prefix.rstrip("/"))

    walk(self.features, "")
    return sorted(out)

  def per_step(self, path: str) -> bool:
    """True for a ``steps/...`` feature (one value per step), False for an episode's."""
    return path.startswith("steps/")

  def _skip_decoders(self, paths: Sequence[str]) -> dict:
    needed = set(paths)
    return _nest([p for p in _image_paths(self.features) if p not in needed],
                 tfds.decode.SkipDecoding)

  @property
  def random_access(self) -> bool:
    """True where any episode is read without reading those before it (array_record)."""
    return self.file_format == "array_record"

  def read(self, start: int, stop: int, paths: Sequence[str]) -> Iterator[dict[str, Any]]:
    """Yields episodes ``start .. stop-1`` as flat ``{path: value}`` dicts (module docstring)."""
    return self.read_indices(range(start, stop), paths)

  def read_indices(self, indices: Sequence[int], paths: Sequence[str]) -> Iterator[dict]:
    """Yields the episodes ``indices``, in that order (tfrecord: one read per contiguous run)."""
    indices = validation.episode_indices(self.name, indices, self.num_episodes)
    if self.random_access:
      return self._read_array_record(indices, paths)
    return self._read_runs(indices, paths)

  def _read_runs(self, indices, paths):
    run_start = 0
    for k in range(1, len(indices) + 1):
      if k == len(indices) or indices[k] != indices[k - 1] + 1:
        yield from self._read_tf(indices[run_start], indices[k - 1] + 1, paths)
        run_start = k

  def _damaged(self, what: str, error: Exception) -> DatasetError:
    files = sorted(p.name for p in self.version_dir.iterdir()
                   if f"-{self.split}.{self.file_format}" in p.name)
    return DatasetError(
        f"dataset {self.name!r}: {what} cannot be read from {self.version_dir} ({files}): "
        f"{type(error).__name__}: {str(error)[:200] or 'no detail'}. A data file is damaged or "
        "truncated (e.g. a copy that did not finish): copy the dataset again or rebuild it")

  def _read_array_record(self, indices, paths):
    key = tuple(sorted(paths))
    if key not in self._data_sources:
      try:
        self._data_sources[key] = self.builder.as_data_source(
            self.split, decoders=self._skip_decoders(paths) or None)
      except Exception as e:
        raise self._damaged(f"its {self.split!r} split", e) from e
    source = self._data_sources[key]
    step_paths = [p for p in paths if p.startswith("steps/")]
    for i in indices:
      try:
        episode = source[i]
      except Exception as e:
        raise self._damaged(f"episode {i}", e) from e
      steps = episode["steps"]
      step_list = [steps[k] for k in range(len(steps))]
      out = {}
      for path in paths:
        parts = path.split("/")
        if path in step_paths:
          values = [_lookup(step, parts[1:]) for step in step_list]
          if _is_text(self.feature(path)):
            out[path] = [_text(v) for v in values]
          else:
            out[path] = np.stack([np.asarray(v) for v in values]) if values else np.zeros(0)
        else:
          value = _lookup(episode, parts)
          out[path] = _text(value) if _is_text(self.feature(path)) else np.asarray(value)
      yield out

  def _read_tf(self, start, stop, paths):
    tf = _import_tf()
    # One file at a time, in order: episode i of the sub-split is the i-th in file order.
    read_config = tfds.ReadConfig(interleave_cycle_length=1)
    # The steps stay serialised (one tensor per feature, [T, ...]); only the features we read
    # are decoded, all steps at once.
    ds = self.builder.as_dataset(split=f"{self.split}[{start}:{stop}]", shuffle_files=False,
                                 decoders={"steps": tfds.decode.SkipDecoding()},
                                 read_config=read_config)
    features = {p: self.feature(p) for p in paths}

    def select(episode):
      out = {}
      for p in paths:
        value = _lookup(episode, p.split("/"))
        out[p] = features[p].decode_batch_example(value) if p.startswith("steps/") else value
      return out

    ds = ds.map(select, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    for episode in tfds.as_numpy(ds):
      out = {}
      for path in paths:
        value = episode[path]
        if _is_text(features[path]):
          out[path] = [_text(v) for v in value] if path.startswith("steps/") else _text(value)
        else:
          out[path] = np.asarray(value)
      yield out
