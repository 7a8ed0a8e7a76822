"""Reading LeRobot datasets (parquet + mp4, format v3.0) episode by episode.

A LeRobot dataset is a folder (what ``LeRobotDataset`` writes and the Hugging Face hub serves):

    meta/info.json              fps, features {key: {dtype, shape, names}}, path templates
    meta/tasks.parquet          task string (the index) -> task_index
    meta/episodes/chunk-*/file-*.parquet   per episode: length, its rows' [from, to) global
                                index, its data file and, per camera, video file and
                                [from_timestamp, to_timestamp) in that file
    data/chunk-*/file-*.parquet one row per frame: vectors, timestamp, episode_index, index,
                                task_index (and "image" features as PNG bytes)
    videos/<key>/chunk-*/file-*.mp4   many episodes per file, one after the other

:class:`LeRobotSource` gives the training loader what :class:`fisjax.data.rlds.RldsSource`
gives: episode ``i`` (the ``i``-th row of ``meta/episodes``) as a flat ``{key: value}`` dict
over the requested feature keys, every value stacked over the steps (``[T, ...]`` arrays; the
task text as a list of ``T`` strings). Consecutive frames must be ``1/fps`` apart (within
``tolerance_s``). A camera's frames are decoded with PyAV (FFmpeg) for the
episode's span of its video only, and matched to the frames' ``timestamp`` column: frame ``k``
is the decoded frame nearest to ``from_timestamp + timestamp[k]``, which must lie within
``tolerance_s`` (LeRobot's rule and default, 1e-4 s), else a ``ValueError`` names the file,
episode and time.

Feature keys are LeRobot's (``observation.images.top``, ``observation.state``, ``action``), and
``task`` is the episode's task string, the prompt. :func:`make_mapping` maps them onto the
model's cameras from a ``config.data.datasets`` entry (docs/design.md, "Training on your own
data").
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import threading
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from etils import epath

from fisjax.data import validation
from fisjax.data.mappings import FeatureMapping

TASK = "task"  # the pseudo-feature of the task string (from task_index and meta/tasks)
DEFAULT_TOLERANCE_S = 1e-4  # LeRobotDataset's default
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclasses.dataclass(frozen=True)
class LeRobotFeature:
  """One feature of ``meta/info.json``: ``dtype`` (``"video"``, ``"image"``, ``"float32"``,
  ``"string"`` ...) and the per-frame ``shape`` (images as (H, W, C))."""

  key: str
  dtype: str
  shape: tuple[int, ...]


def default_root(repo_id: str) -> epath.Path:
  """Where LeRobot keeps ``repo_id`` locally: ``$HF_LEROBOT_HOME/<repo_id>`` (its default)."""
  home = os.environ.get("HF_LEROBOT_HOME") or os.path.join(
      os.environ.get("HF_HOME", os.path.expanduser("~/.cache/huggingface")), "lerobot")
  return epath.Path(home) / repo_id


def dataset_root(entry: Mapping[str, Any]) -> epath.Path:
  """The folder of a ``config.data.datasets`` entry: ``root``, else ``data_dir/<repo_id>``, else
  LeRobot's cache; ``repo_id`` defaults to the entry's ``name``."""
  if entry.get("root", ""):
    return epath.Path(entry["root"])
  repo_id = entry.get("repo_id", "") or entry["name"]
  if entry.get("data_dir", ""):
    return epath.Path(entry["data_dir"]) / repo_id
  return default_root(repo_id)


def _image_shape(spec: Mapping[str, Any]) -> tuple[int, ...]:
  shape = tuple(int(x) for x in spec["shape"])
  names = list(spec.get("names") or [])
  if len(shape) == 3 and names[:1] == ["channels"]:  # (C, H, W) declared: report (H, W, C)
    shape = (shape[1], shape[2], shape[0])
  return shape


def _to_numpy(column, shape: tuple[int, ...], dtype: str) -> np.ndarray:
  """A pyarrow column of (nested fixed-size) lists or scalars -> [N, *shape] array."""
  import pyarrow as pa  # noqa: PLC0415  (optional dependency, only for LeRobot data)
  if isinstance(column, pa.ChunkedArray):
    column = column.combine_chunks()
  values = column
  while pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type) or \
      pa.types.is_large_list(values.type):
    values = values.flatten()
  flat = values.to_numpy(zero_copy_only=False)
  return flat.reshape(len(column), *shape).astype(np.dtype(dtype))


class LeRobotSource:
  """One LeRobot dataset, read episode by episode (module docstring).

  Attributes:
    name: the dataset's name (for messages).
    version_dir: its folder (the normalisation statistics are cached there).
    info: ``meta/info.json``.
    fps: frames per second.
    num_episodes: episodes in the dataset.
    random_access: True (any episode reads without those before it).
  """

  random_access = True

  def __init__(self, name: str, root: epath.PathLike, tolerance_s: float = DEFAULT_TOLERANCE_S):
    import pyarrow.parquet as pq  # noqa: PLC0415  (optional dependency)
    root = epath.Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
      raise FileNotFoundError(f"dataset {name!r}: no LeRobot dataset at {root} (expected "
                              f"{info_path}; set the entry's root=, or data_dir= and repo_id=)")
    self.name = name
    self.version_dir = root
    self.info = json.loads(info_path.read_text())
    version = str(self.info.get("codebase_version", ""))
    if not version.startswith("v3"):
      raise ValueError(f"dataset {name!r}: LeRobot format {version!r} at {root}; expected "
                       "'v3.0' (convert a v2.1 dataset with LeRobot's "
                       "`python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`)")
    if not tolerance_s > 0:
      raise ValueError(f"dataset {name!r}: tolerance_s must be > 0 seconds, got {tolerance_s!r}")
    self.tolerance_s = float(tolerance_s)
    self.fps = float(self.info["fps"])
    self._features = {}
    for key, spec in self.info["features"].items():
      dtype = str(spec["dtype"])
      shape = _image_shape(spec) if dtype in ("video", "image") else tuple(
          int(x) for x in spec["shape"])
      self._features[key] = LeRobotFeature(key, dtype, shape)
    self._features[TASK] = LeRobotFeature(TASK, "string", ())
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
      raise FileNotFoundError(f"dataset {name!r}: no episode index {root}/meta/episodes/"
                              "chunk-*/file-*.parquet")
    import pyarrow as pa  # noqa: PLC0415
    columns = ["episode_index", "length", "data/chunk_index", "data/file_index",
               "dataset_from_index", "dataset_to_index"]
    for key in self.video_keys:
      columns += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
    table = pa.concat_tables([pq.read_table(str(f), columns=columns) for f in files])
    self._episodes = {c: table.column(c).to_numpy() for c in columns}
    order = np.argsort(self._episodes["episode_index"], kind="stable")
    self._episodes = {c: v[order] for c, v in self._episodes.items()}
    self.num_episodes = len(order)
    tasks = pq.read_table(str(root / "meta" / "tasks.parquet")).to_pandas()
    self._tasks = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"])}
    self._tables: collections.OrderedDict = collections.OrderedDict()  # (file, cols) -> table
    self._videos: collections.OrderedDict = collections.OrderedDict()  # file -> open container
    self._lock = threading.Lock()

  @property
  def video_keys(self) -> list[str]:
    return [k for k, f in self._features.items() if f.dtype == "video"]

  def feature(self, path: str) -> LeRobotFeature | None:
    """The feature ``path`` (a key of ``meta/info.json``, or ``"task"``), or None."""
    return self._features.get(path)

  def per_step(self, path: str) -> bool:
    """True: every LeRobot feature (and the task) has one value per frame."""
    del path
    return True

  def feature_paths(self) -> list[str]:
    """Every feature key but the bookkeeping columns (for error messages)."""
    return sorted(k for k in self._features if k not in _BOOKKEEPING)

  def read(self, start: int, stop: int, paths: Sequence[str]) -> Iterator[dict[str, Any]]:
    """Yields episodes ``start .. stop-1`` as flat ``{key: [T, ...]}`` dicts."""
    return self.read_indices(range(start, stop), paths)

  def read_indices(self, indices: Sequence[int], paths: Sequence[str]) -> Iterator[dict]:
    """Yields the episodes ``indices``, in that order."""
    indices = validation.episode_indices(self.name, indices, self.num_episodes)
    unknown = [p for p in paths if p not in self._features]
    if unknown:
      raise ValueError(f"dataset {self.name!r}: unknown feature(s) {unknown}; it has "
                       f"{self.feature_paths()}")
    return (self._read_episode(i, paths) for i in indices)

  # -- parquet -------------------------------------------------------------------------------

  def _table(self, chunk: int, file: int, columns: tuple[str, ...]):
    import pyarrow.parquet as pq  # noqa: PLC0415
    path = str(self.version_dir / self.info["data_path"].format(chunk_index=chunk,
                                                                  file_index=file))
    key = (path, columns)
    if key not in self._tables:
      self._tables[key] = pq.read_table(path, columns=list(columns))
      while len(self._tables) > 2:  # one data file (~100 MB at most) and the next
        self._tables.popitem(last=False)
    self._tables.move_to_end(key)
    return self._tables[key]

  def _read_episode(self, i: int, paths: Sequence[str]) -> dict[str, Any]:
    with self._lock:
      ep = {c: v[i] for c, v in self._episodes.items()}
      columns = {"index", "timestamp"}
      columns |= {p for p in paths if self._features[p].dtype not in ("video", "string")}
      if TASK in paths:
        columns.add("task_index")
      table = self._table(int(ep["data/chunk_index"]), int(ep["data/file_index"]),
                          tuple(sorted(columns)))
      index = table.column("index").to_numpy()
      lo, hi = np.searchsorted(index, [ep["dataset_from_index"], ep["dataset_to_index"]])
      rows = table.slice(int(lo), int(hi - lo))
      if len(rows) != int(ep["length"]):
        raise ValueError(f"dataset {self.name!r}, episode {i}: {len(rows)} frames in its data "
                         f"file, expected {int(ep['length'])} (meta/episodes)")
      timestamps = rows.column("timestamp").to_numpy().astype(np.float64)
      # Frames on the dataset's fps grid (LeRobot checks the same when it loads a dataset).
      off = np.flatnonzero(np.abs(np.diff(timestamps) - 1.0 / self.fps) > self.tolerance_s)
      if off.size:
        k = int(off[0]) + 1
        raise ValueError(
            f"dataset {self.name!r}, episode {i}, frame {k}: timestamp {timestamps[k]:.6f} s "
            f"follows {timestamps[k - 1]:.6f} s; expected 1/fps = {1.0 / self.fps:.6f} s "
            f"later (fps {self.fps:g}, within tolerance_s={self.tolerance_s})")
      out: dict[str, Any] = {}
      for path in paths:
        feature = self._features[path]
        if path == TASK:
          out[path] = [self._tasks[int(t)] for t in rows.column("task_index").to_numpy()]
        elif feature.dtype == "video":
          out[path] = self._frames(i, ep, path, timestamps)
        elif feature.dtype == "image":
          out[path] = _decode_images(rows.column(path), feature)
        else:
          out[path] = _to_numpy(rows.column(path), feature.shape, feature.dtype)
      return out

  # -- video ---------------------------------------------------------------------------------

  def video_path(self, i: int, key: str) -> epath.Path:
    """The mp4 holding camera ``key`` of episode ``i``."""
    return self.version_dir / self.info["video_path"].format(
        video_key=key, chunk_index=int(self._episodes[f"videos/{key}/chunk_index"][i]),
        file_index=int(self._episodes[f"videos/{key}/file_index"][i]))

  def _container(self, path: str):
    try:
      import av  # noqa: PLC0415  (optional dependency, only for LeRobot video)
    except ImportError as e:
      raise ImportError("LeRobot videos are decoded with PyAV: pip install av "
                        "(or pip install fisjax[lerobot])") from e
    if path not in self._videos:
      container = av.open(path)
      container.streams.video[0].thread_type = "AUTO"  # FFmpeg's frame + slice threads
      self._videos[path] = container
      while len(self._videos) > 4 * max(1, len(self.video_keys)):
        self._videos.popitem(last=False)[1].close()
    self._videos.move_to_end(path)
    return self._videos[path]

  def _frames(self, i: int, ep, key: str, timestamps: np.ndarray) -> np.ndarray:
    """[T, H, W, 3] uint8: the frames of camera ``key`` at the episode's timestamps."""
    path = str(self.video_path(i, key))
    container = self._container(path)
    stream = container.streams.video[0]
    query = float(ep[f"videos/{key}/from_timestamp"]) + timestamps
    first, last = float(query.min()), float(query.max())
    # The keyframe at or before the first wanted frame; decode from there to the last one.
    container.seek(max(0, int((first - self.tolerance_s) / stream.time_base)), stream=stream,
                   backward=True, any_frame=False)
    times, frames = [], []
    for frame in container.decode(stream):
      t = float(frame.pts * stream.time_base)
      if t < first - self.tolerance_s:
        continue
      if t > last + self.tolerance_s:
        break
      times.append(t)
      frames.append(frame.to_ndarray(format="rgb24"))
    if not frames:
      raise ValueError(f"dataset {self.name!r}, episode {i}: no frames of {key!r} between "
                       f"{first:.4f} s and {last:.4f} s in {path}")
    times_arr = np.asarray(times)
    nearest = np.abs(query[:, None] - times_arr[None, :]).argmin(axis=1)
    gap = np.abs(times_arr[nearest] - query)
    if np.any(gap >= self.tolerance_s):
      k = int(np.argmax(gap))
      raise ValueError(
          f"dataset {self.name!r}, episode {i}, frame {k}: {key!r} has no video frame within "
          f"tolerance_s={self.tolerance_s} s of {query[k]:.6f} s in {path} (nearest at "
          f"{times_arr[nearest[k]]:.6f} s); expected timestamps on the {self.fps:g} fps grid")
    return np.stack([frames[n] for n in nearest])

  def close(self) -> None:
    with self._lock:
      for container in self._videos.values():
        container.close()
      self._videos.clear()
      self._tables.clear()


def _decode_images(column, feature: LeRobotFeature) -> np.ndarray:
  """``image`` features: PNG/JPEG bytes in a struct column -> [T, H, W, C] uint8."""
  import io  # noqa: PLC0415

  from PIL import Image  # noqa: PLC0415
  out = []
  for item in column.to_pylist():
    data = item["bytes"] if isinstance(item, dict) else item
    out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
  return np.stack(out) if out else np.zeros((0, *feature.shape), np.uint8)


# -- mapping ---------------------------------------------------------------------------------

MAPPING_FIELDS = ("images", "state", "action", "language", "point_cloud", "depth",
                  "intrinsics", "extrinsics", "depth_scale")


def make_mapping(entry: Mapping[str, Any], cameras: Sequence[str]) -> FeatureMapping:
  """The :class:`FeatureMapping` of a LeRobot dataset entry of ``config.data.datasets``.

  Args:
    entry: may give ``images`` (camera -> key, e.g. ``{"front": "observation.images.top"}``),
      ``state`` (default ``"observation.state"``), ``action`` (default ``"action"``),
      ``language`` (default ``"task"``), ``point_cloud`` (a key of [N, 3] points, metres),
      ``depth`` / ``intrinsics`` / ``extrinsics`` (camera -> key) and ``depth_scale``.
    cameras: ``config.model.cameras``; a camera missing from ``images`` reads
      ``observation.images.<camera>``.
  """
  images = {c: f"observation.images.{c}" for c in cameras}
  images.update(dict(entry.get("images", None) or {}))
  fields = dict(images=images, state=entry.get("state", "") or "observation.state",
                action=entry.get("action", "") or "action",
                language=entry.get("language", "") or TASK)
  for name in ("point_cloud", "depth", "intrinsics", "extrinsics"):
    value = entry.get(name, None)
    if value:
      fields[name] = dict(value) if name != "point_cloud" else str(value)
  if entry.get("depth_scale", None):
    fields["depth_scale"] = float(entry["depth_scale"])
  return FeatureMapping(**fields)
