"""Writing RLDS datasets that ``tfds.builder_from_directory`` reads back.

    from fisjax.data import rlds_writer
    features = rlds_writer.sim_features(image_size=64, num_points=256)
    rlds_writer.write_rlds_dataset("data", "fisjax_sim", episodes, features,
                                   num_episodes=1000, metadata={"tasks": [...], "seed": 0})

Each episode is a nested dict shaped like ``features``, with the steps STACKED: every
``steps/...`` leaf is an array (or list) with one entry per step, ``[T, ...]``:

    {"steps": {"observation": {"image": uint8 [T, 64, 64, 3], "state": float32 [T, 7], ...},
               "action": float32 [T, 7], "language_instruction": "close the box", ...},
     "episode_metadata": {"task": "close_box", "intrinsics": float32 [3, 3], ...}}

A single string for a per-step text feature is repeated over the steps. The RLDS bookkeeping
fields, where ``features`` has them and the episode does not, default to: ``is_first`` True at
step 0 only, ``is_last`` True at the final step only, ``is_terminal`` equal to ``is_last``,
``discount`` 1 and ``reward`` 0. Shapes and dtypes are checked per episode, with errors naming
the episode, the feature path, what was expected and what came.

Images are PNG-encoded here with Pillow, which keeps TensorFlow out of array_record writes
(tfds would import it to encode NumPy images). ``file_format="tfrecord"`` needs TensorFlow.

Atomic: everything is written into a hidden ``<data_dir>/.incomplete.<name>.<version>.*``
folder and renamed to ``<data_dir>/<name>/<version>`` only once complete, so an interrupted run
never leaves a folder that reads as a dataset (on a local filesystem, where rename is atomic).
"""

from __future__ import annotations

import io
import re
import shutil
import uuid
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import tensorflow_datasets as tfds
from etils import epath
from PIL import Image
from tensorflow_datasets.core import utils as tfds_utils

from fisjax import geometry

_NAME_RE = re.compile(r"^[A-Za-z0-9_]+$")
_DEFAULTS = ("is_first", "is_last", "is_terminal", "discount", "reward")


def sim_features(image_size: int = 64, num_points: int = 256, state_dim: int = 7,
                 action_dim: int = 7, joint_dim: int = 9,
                 cameras=("front",)) -> tfds.features.FeaturesDict:
  """The features of the sim suite's dataset (docs/design.md, "The sim dataset").

  Args:
    image_size: camera images are ``[image_size, image_size, 3]`` uint8 (depth the same size).
    num_points: points in each step's world-frame point cloud.
    state_dim, action_dim, joint_dim: sizes of ``state``, ``action`` and ``joint_pos``.
    cameras: the views stored, the first as ``image`` (its depth and cloud too), each further
      one as ``image_<name>``.
  """
  f = tfds.features
  hw = (image_size, image_size)
  images = {geometry.sim_obs_key("image", i, c): f.Image(shape=(*hw, 3), dtype=np.uint8,
                                                  encoding_format="png", doc=f"{c} camera, RGB")
            for i, c in enumerate(cameras)}
  return f.FeaturesDict({
      "steps": f.Dataset({
          "observation": f.FeaturesDict({
              **images,
              "depth": f.Tensor(shape=hw, dtype=np.float32, doc="z-depth, metres, 0 = none"),
              "point_cloud": f.Tensor(shape=(num_points, 3), dtype=np.float32,
                                      doc="world frame, metres"),
              "state": f.Tensor(shape=(state_dim,), dtype=np.float32,
                                doc="EE xyz (m), rpy relative to top-down (rad), gripper 0..1"),
              "joint_pos": f.Tensor(shape=(joint_dim,), dtype=np.float32, doc="radians, metres"),
          }),
          "action": f.Tensor(shape=(action_dim,), dtype=np.float32,
                             doc="EE delta xyz (m), rpy (rad, world frame), gripper 1 open"),
          "language_instruction": f.Text(),
          "plan": f.Text(doc="sub-task, e.g. 'grasp the phone'"),
          "reward": f.Scalar(dtype=np.float32),
          "discount": f.Scalar(dtype=np.float32),
          "is_first": f.Scalar(dtype=np.bool_),
          "is_last": f.Scalar(dtype=np.bool_),
          "is_terminal": f.Scalar(dtype=np.bool_),
      }),
      "episode_metadata": f.FeaturesDict({
          "task": f.Text(),
          "intrinsics": f.Tensor(shape=(3, 3), dtype=np.float32, doc="pixels"),
          "extrinsics": f.Tensor(shape=(4, 4), dtype=np.float32, doc="camera-to-world"),
      }),
  })


def _png(image: np.ndarray) -> bytes:
  buf = io.BytesIO()
  Image.fromarray(image[..., 0] if image.shape[-1] == 1 else image).save(
      buf, format="png", compress_level=1)  # fast; PNG stays lossless at any level
  return buf.getvalue()


def _check_array(value, feature, where: str, leading: tuple[int, ...]) -> np.ndarray:
  expected = tuple(leading) + tuple(feature.shape)
  dtype = np.dtype(feature.np_dtype)
  array = np.asarray(value)
  ok = array.ndim == len(expected) and all(e is None or e == g
                                           for e, g in zip(expected, array.shape))
  if not ok:
    raise ValueError(f"{where}: expected shape {expected} ({dtype}), got {array.shape} "
                     f"({array.dtype})")
  if array.dtype != dtype:
    if not np.can_cast(array.dtype, dtype, casting="same_kind"):
      raise ValueError(f"{where}: expected dtype {dtype}, got {array.dtype}")
    array = array.astype(dtype)
  return array


def _encode_steps(steps: Mapping[str, Any], features, where: str, num_steps: int) -> dict:
  out = {}
  extra = set(steps) - set(features.keys())
  if extra:
    raise ValueError(f"{where}: keys {sorted(extra)} are not in the features "
                     f"(expected keys {sorted(features.keys())})")
  for key, feature in features.items():
    path = f"{where}/{key}"
    if isinstance(feature, tfds.features.FeaturesDict):
      out[key] = _encode_steps(steps.get(key, {}), feature, path, num_steps)
      continue
    if key not in steps:
      if key in _DEFAULTS:
        first = np.arange(num_steps) == 0
        last = np.arange(num_steps) == num_steps - 1
        out[key] = {"is_first": first, "is_last": last, "is_terminal": last,
                    "discount": np.ones(num_steps), "reward": np.zeros(num_steps)}[key].astype(
                        np.dtype(feature.np_dtype))
        continue
      raise ValueError(f"{path}: missing; expected a value per step for feature {feature!r}")
    value = steps[key]
    if isinstance(feature, tfds.features.Text):
      values = [value] * num_steps if isinstance(value, str) else list(value)
      if len(values) != num_steps:
        raise ValueError(f"{path}: expected {num_steps} strings (one per step), got "
                         f"{len(values)}")
      out[key] = [str(v) for v in values]
    elif isinstance(feature, tfds.features.Image):
      array = _check_array(value, feature, path, (num_steps,))
      out[key] = [_png(image) for image in array]
    else:
      out[key] = _check_array(value, feature, path, (num_steps,))
  return out


def _encode_flat(values: Mapping[str, Any], features, where: str) -> dict:
  out = {}
  extra = set(values) - set(features.keys())
  missing = set(features.keys()) - set(values)
  if extra or missing:
    raise ValueError(f"{where}: expected keys {sorted(features.keys())}, got "
                     f"{sorted(values)}")
  for key, feature in features.items():
    path = f"{where}/{key}"
    if isinstance(feature, tfds.features.FeaturesDict):
      out[key] = _encode_flat(values[key], feature, path)
    elif isinstance(feature, tfds.features.Text):
      out[key] = str(values[key])
    elif isinstance(feature, tfds.features.Image):
      out[key] = _png(_check_array(values[key], feature, path, ()))
    else:
      out[key] = _check_array(values[key], feature, path, ())
  return out


def _num_steps(steps: Mapping[str, Any], features) -> int:
  for key, feature in features.items():
    if key not in steps:
      continue
    if isinstance(feature, tfds.features.FeaturesDict):
      n = _num_steps(steps[key], feature)
      if n >= 0:
        return n
    elif not (isinstance(feature, tfds.features.Text) and isinstance(steps[key], str)):
      return len(steps[key])
  return -1


def encode_episode(episode: Mapping[str, Any], features: tfds.features.FeaturesDict,
                   index: int = 0) -> dict:
  """One episode (stacked steps, module docstring) -> the example tfds encodes."""
  where = f"episode {index}"
  if not isinstance(features, tfds.features.FeaturesDict) or "steps" not in features:
    raise ValueError("features must be a FeaturesDict with a 'steps' Dataset feature")
  if "steps" not in episode:
    raise ValueError(f"{where}: missing 'steps'; got keys {sorted(episode)}")
  step_features = features["steps"].feature
  num_steps = _num_steps(episode["steps"], step_features)
  if num_steps <= 0:
    raise ValueError(f"{where}: an episode needs at least one step; got {num_steps}")
  out = {"steps": _encode_steps(episode["steps"], step_features, f"{where}: steps", num_steps)}
  for key in features.keys():
    if key == "steps":
      continue
    if key not in episode:
      raise ValueError(f"{where}: missing {key!r} (expected keys {sorted(features.keys())})")
    feature = features[key]
    if isinstance(feature, tfds.features.FeaturesDict):
      out[key] = _encode_flat(episode[key], feature, f"{where}: {key}")
    else:
      out[key] = _encode_flat({key: episode[key]}, tfds.features.FeaturesDict({key: feature}),
                              where)[key]
  extra = set(episode) - set(features.keys())
  if extra:
    raise ValueError(f"{where}: keys {sorted(extra)} are not in the features")
  return out


class _EpisodeBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """A tfds builder over an iterable of prepared examples (no download, no registration)."""

  # tfds 4.9 looks for a checksums file beside the builder's code through
  # `importlib_resources`, which it does not install on Python >= 3.9; there is no code or
  # download here, so there is nothing to look for.
  @tfds_utils.classproperty
  @classmethod
  def code_path(cls):
    return None

  def __init__(self, *, name: str, version: str, features, examples, split: str,
               description: str, metadata: Mapping[str, Any] | None, **kwargs):
    self.name = name
    self.VERSION = tfds.core.Version(version)
    self._features = features
    self._examples = examples
    self._split = split
    self._description = description
    self._metadata = metadata
    super().__init__(version=version, **kwargs)

  def _info(self):
    return tfds.core.DatasetInfo(
        builder=self, description=self._description, features=self._features,
        metadata=tfds.core.MetadataDict(self._metadata) if self._metadata else None)

  def _split_generators(self, dl_manager):
    del dl_manager
    return {self._split: self._examples}

  def _generate_examples(self):  # the examples come through _split_generators
    raise NotImplementedError


def write_rlds_dataset(
    data_dir: epath.PathLike,
    name: str,
    episodes: Iterable[Mapping[str, Any]],
    features: tfds.features.FeaturesDict,
    *,
    file_format: str = "array_record",
    version: str = "1.0.0",
    split: str = "train",
    description: str = "",
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> epath.Path:
  """Writes ``episodes`` as the tfds dataset ``<data_dir>/<name>/<version>``, atomically.

  Args:
    data_dir: the tfds data directory (created if needed).
    name: the dataset's name (letters, digits, underscores), e.g. ``"fisjax_sim"``.
    episodes: an iterable (a generator is fine: episodes are encoded one at a time) of episode
      dicts as in the module docstring.
    features: a ``tfds.features.FeaturesDict`` with ``steps`` (a ``tfds.features.Dataset``)
      and optionally ``episode_metadata``; :func:`sim_features` gives the sim suite's.
    file_format: ``"array_record"`` (random access, no TensorFlow) or ``"tfrecord"``.
    version: the dataset version, ``"1.0.0"``.
    split: the split name.
    description: stored in dataset_info.json.
    metadata: a JSON-able dict stored as the dataset's metadata.json (e.g. how it was made).
    overwrite: replace an existing ``<name>/<version>``; otherwise that is an error.

  Returns:
    The path of the finished dataset (what ``tfds.builder_from_directory`` takes).
  """
  if not _NAME_RE.match(name):
    raise ValueError(f"dataset name {name!r}: expected letters, digits and underscores")
  if file_format not in ("array_record", "tfrecord"):
    raise ValueError(f"file_format {file_format!r}: expected 'array_record' or 'tfrecord'")
  data_dir = epath.Path(data_dir)
  final = data_dir / name / version
  if final.exists() and not overwrite:
    raise FileExistsError(f"dataset {name!r} version {version} already exists at {final}; "
                          "pass overwrite=True to replace it")
  data_dir.mkdir(parents=True, exist_ok=True)
  tmp = data_dir / f".incomplete.{name}.{version}.{uuid.uuid4().hex[:8]}"

  def examples():
    for i, episode in enumerate(episodes):
      yield i, encode_episode(episode, features, i)

  try:
    builder = _EpisodeBuilder(name=name, version=version, features=features,
                              examples=examples(), split=split, description=description,
                              metadata=metadata, data_dir=str(tmp), file_format=file_format)
    builder.download_and_prepare()
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():  # move the old one aside first: `final` is never half-written
      (final).rename(tmp / "replaced")
    (tmp / name / version).rename(final)
  finally:
    if tmp.exists():
      shutil.rmtree(tmp, ignore_errors=True)
  return final
