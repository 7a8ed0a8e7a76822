"""The training loader: a weighted mixture of RLDS / LeRobot datasets -> FiS training batches.

    loader = make_train_loader(config, jax.process_index(), jax.process_count())
    batch = next(loader)          # host-local NumPy, docs/design.md "Training batch"
    loader.norm_stats             # {dataset name: {"action": {...}, "state": {...}}}: checkpoint it
    position = loader.state()     # small JSON-able dict: checkpoint it
    loader.restore(position)      # the next batches are exactly those an unbroken run would give

How data flows:
- Each host reads a disjoint shard of every dataset: episodes
  ``[n p / P, n (p+1) / P)`` of the dataset's ``n`` for process ``p`` of ``P``.
- A shard is read in blocks of at most ``config.data.cache_episodes`` episodes, decoded once
  into memory (images resized to the model's size, actions and states normalised). A small
  dataset (the sim suite) is one block that stays in memory for the whole run. A large one
  streams: the next block is decoded by a background thread while the current one is used, so
  memory holds about two blocks per dataset (size ``cache_episodes`` to that: e.g. a few hundred
  DROID episodes at 224 px). array_record (random access) deals the shard's episodes into blocks
  anew every epoch, so a block is a random sample of episodes; tfrecord (sequential reads) keeps
  fixed contiguous blocks, visits them in a new order every epoch, and reads each as the
  sub-split ``train[a:b]`` (from the right file on; no pass over earlier data).
- Within a block, every step of every episode is one window start ``t``; an epoch of a block
  takes them all in a random permutation. Windows (System 2 at ``t-j``, System 1 at ``t``,
  the action chunk) are built by NumPy indexing (fisjax/data/windows.py).
- Each sample of a batch picks its dataset at random with the config's weights.
- Each dataset is normalised with its own statistics, or with an earlier dataset's when its
  entry names one in ``stats_from`` (a DAgger round beside its demonstrations: one set of
  statistics then un-normalises the policy's actions).
- Randomness is a pure function of ``config.data.shuffle_seed`` and positions: permutations of
  (seed, dataset, process, epoch, block), per-batch draws (dataset choice, ``j``, augmentation,
  point sampling) of (seed, process, batch index). So the data position is a few integers per
  dataset, and ``restore`` reproduces the uninterrupted sequence exactly.
- A background thread prepares ``config.data.prefetch`` batches ahead; ``state()`` is the
  position after the last batch handed out, not the thread's.
"""

from __future__ import annotations

import concurrent.futures
import copy
import math
import queue
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from fisjax import actions as actions_lib
from fisjax import spec
from fisjax.data import images as image_ops
from fisjax.data import lerobot, normalization, oxe, rlds, transforms, validation
from fisjax.data import mappings as mappings_lib
from fisjax.data.windows import EpisodeBlock, PromptFn, latent_age_stride, sample_offsets

STATE_VERSION = 1
# Separate random streams for separate purposes (entropy prefixes of np.random.SeedSequence).
_BLOCK_ORDER, _WINDOW_ORDER, _BATCH, _EPISODE_ORDER = 1, 2, 3, 4
_DEFAULT_AUGMENT = {"shift": 4, "brightness": 0.2, "contrast": 0.2, "saturation": 0.2}


def make_prompt_fn(model_config) -> PromptFn:
  """System 2's text for a window: the observation chain's prompt (fisjax/data/transforms.py),
  the one :meth:`fisjax.inference.PolicyFn.tokenize` makes without the targets."""
  return transforms.observation_chain(model_config).prompt


def _rng(*entropy: int) -> np.random.Generator:
  return np.random.default_rng(np.random.SeedSequence([int(e) for e in entropy]))


def _per_step(value, num_steps: int, per_step: bool, kind: str = "array"):
  """A per-episode value repeated over the steps, or a per-step value as it is."""
  if per_step:
    return value
  if kind == "text":
    return [value] * num_steps
  return np.broadcast_to(value, (num_steps, *np.shape(value)))


def open_source(entry, model_config):
  """``(source, FeatureMapping, mapping name)`` of a ``config.data.datasets`` entry.

  ``entry.format``: ``"rlds"`` (default; a tfds folder under ``data_dir``, mapping by name) or
  ``"lerobot"`` (fisjax/data/lerobot.py; the mapping from the entry's fields, or a registered
  one where ``mapping`` names it).
  """
  kind = entry.get("format", "") or "rlds"
  name = entry["name"]
  if kind == "rlds":
    mapping_name = entry.get("mapping", "") or name
    source = rlds.RldsSource(name, entry["data_dir"], rlds.entry_version(entry),
                             entry.get("split", "train"))
    return source, mappings_lib.get_mapping(mapping_name), mapping_name
  if kind == "lerobot":
    source = lerobot.LeRobotSource(name, lerobot.dataset_root(entry),
                                   entry.get("tolerance_s", None) or lerobot.DEFAULT_TOLERANCE_S)
    if entry.get("mapping", ""):
      return source, mappings_lib.get_mapping(entry["mapping"]), entry["mapping"]
    return source, lerobot.make_mapping(entry, tuple(model_config.cameras)), "lerobot"
  raise ValueError(f"dataset {name!r}: format {kind!r}; expected 'rlds' or 'lerobot'")


class _Dataset:
  """One dataset of the mixture: its source, mapping, stats, shard and decoded blocks."""

  def __init__(self, index: int, entry, config, seed: int, process_index: int,
               process_count: int, log: Callable[[str], None], stats: dict | None = None):
    self.index = index
    self.seed, self.process = seed, process_index
    self.entry = entry
    self.name = entry["name"]
    self.model_config = config.model
    self.source, self.mapping, self.mapping_name = open_source(entry, config.model)
    self.use_plan = bool(config.model.loss.plan_tokens)
    self.absolute = actions_lib.translation(config.model) == "absolute"
    self.repeats_per_metre = float(config.data.get("repeats_per_metre", 0.0))
    if not (math.isfinite(self.repeats_per_metre) and self.repeats_per_metre >= 0):
      raise ValueError(f"config.data.repeats_per_metre must be a finite number >= 0 (per m), "
                       f"got {self.repeats_per_metre!r}")
    self.roles = validation.required_paths(self.source, self.mapping, config.model,
                                           self.use_plan)
    validation.validate_features(self.source, self.mapping, entry, config.model, self.roles)
    self.cloud_kind = (validation.point_cloud_source(self.source, self.mapping, config.model)
                       if validation.needs_point_cloud(config.model) else None)
    self.cloud_bounds = validation.cloud_bounds(config.model)

    try:
      action_mask = mappings_lib.action_norm_mask(self.mapping, config.model.action_dim)
      state_mask = mappings_lib.state_norm_mask(self.mapping, config.model.state_dim)
    except ValueError as e:
      raise ValueError(f"dataset {self.name!r}, mapping {self.mapping_name!r}: {e}") from None
    if stats is not None:  # given (stats_from, a checkpoint's): its normalisation masks must agree
      origin = (f"stats_from={entry['stats_from']!r}" if entry.get("stats_from")
                else "the given norm_stats")
      for part, mask in (("action", action_mask), ("state", state_mask)):
        if list(stats[part]["mask"]) != [bool(m) for m in mask]:
          raise ValueError(
              f"dataset {self.name!r}: {origin} normalises {part} "
              f"dimensions {list(stats[part]['mask'])}, this dataset's mapping "
              f"{self.mapping_name!r} {[bool(m) for m in mask]}")
      self.stats = stats
    else:
      self.stats = normalization.load_or_compute_stats(
          dataset=self.name, version_dir=self.source.version_dir,
          mapping_name=self.mapping_name,
          fingerprint=self.mapping.fingerprint() + ("|absolute" if self.absolute else ""),
          num_episodes=self.source.num_episodes, read_action_state=self.read_action_state,
          action_mask=action_mask, state_mask=state_mask, log=log)
      self.stats = normalization.with_bounds(
          self.stats, config.data.get("normalization", "q01_q99"))
      if (message := normalization.clip_warning(self.stats, self.name)) and process_index == 0:
        warnings.warn(message, stacklevel=2)

    n = self.source.num_episodes
    if n < process_count:
      raise ValueError(f"dataset {self.name!r} has {n} episodes; expected at least one per "
                       f"process (process_count = {process_count})")
    self.lo, self.hi = n * process_index // process_count, n * (process_index + 1) // process_count
    size = max(1, int(config.data.get("cache_episodes", 2000)))
    self.num_blocks = math.ceil((self.hi - self.lo) / size)
    # Random access (array_record): every epoch deals the shard's episodes into blocks anew.
    # Sequential (tfrecord): blocks are fixed contiguous ranges, visited in a new order.
    self.shuffle_episodes = self.num_blocks > 1 and self.source.random_access
    self._cache: dict[tuple, concurrent.futures.Future] = {}
    self._orders: dict[tuple, np.ndarray] = {}
    self._lock = threading.Lock()
    self._executor = concurrent.futures.ThreadPoolExecutor(1, f"fisjax-data-{self.name}")

  # -- reading -------------------------------------------------------------------------------

  def _mapped_vectors(self, raw, index: int) -> tuple[np.ndarray, np.ndarray]:
    m = self.mapping
    state = mappings_lib.gather(raw, self.roles["state"])
    if m.state_indices is not None:
      state = state[:, list(m.state_indices)]
    if m.state_transform is not None:
      state = np.asarray(m.state_transform(state), np.float32)
    action = mappings_lib.gather(raw, self.roles["action"])
    if m.action_transform is not None:
      action = np.asarray(m.action_transform(action), np.float32)
    if self.absolute:  # target positions from each step's own state (fisjax.actions)
      action = actions_lib.to_absolute(action, state)
    for key, array in ((self.roles["state"], state), (self.roles["action"], action)):
      if not np.all(np.isfinite(array)):
        raise ValueError(f"dataset {self.name!r}, episode {index}: {key!r} has non-finite "
                         f"values; expected finite numbers")
    return action, state

  def read_action_state(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    paths = mappings_lib.flat_paths({"state": self.roles["state"],
                                     "action": self.roles["action"]})
    for i, raw in enumerate(self.source.read(0, self.source.num_episodes, paths)):
      action, state = self._mapped_vectors(raw, i)
      validation.validate_episode(self.name, self.entry, self.model_config, self.roles, {},
                                  state, action, i)
      yield action, state

  def _load(self, key: tuple[int, int], progress: bool = False) -> EpisodeBlock:
    episodes = self.block_episodes(key)
    size = int(self.model_config.image_size)
    paths = mappings_lib.flat_paths(self.roles)
    ids, lengths = [], []
    cols: dict[str, list] = {"state": [], "action": [], "instructions": [], "plans": [],
                             "point_cloud": []}
    images = {cam: [] for cam in self.model_config.cameras}
    depth: dict[str, list] = {}
    intrinsics: dict[str, list] = {}
    extrinsics: dict[str, list] = {}
    raws = self.source.read_indices(episodes, paths)
    if progress:  # the first block, while the loader is built (later ones load in the background)
      from tqdm.auto import tqdm  # noqa: PLC0415
      raws = tqdm(raws, total=len(episodes), desc=f"decode {self.name}", unit="episode",
                  leave=False)
    for index, raw in zip(episodes, raws):
      action, state = self._mapped_vectors(raw, index)
      num_steps = action.shape[0]
      ep_images = {cam: np.asarray(raw[self.roles[f"images/{cam}"]])
                   for cam in self.model_config.cameras}
      validation.validate_episode(self.name, self.entry, self.model_config, self.roles,
                                  ep_images, state, action, index)
      if state.shape[0] != num_steps:
        raise ValueError(f"dataset {self.name!r}, episode {index}: {num_steps} actions but "
                         f"{state.shape[0]} states; expected one of each per step")
      for cam, array in ep_images.items():
        images[cam].append(image_ops.resize(array, size))
      cols["state"].append(state)
      cols["action"].append(action)
      language = raw[self.roles["language"]]
      if self.mapping.language_transform is not None:
        language = self.mapping.language_transform(language)
      cols["instructions"] += _per_step(language, num_steps,
                                        self.source.per_step(self.roles["language"]), "text")
      if "plan" in self.roles:
        cols["plans"] += _per_step(raw[self.roles["plan"]], num_steps,
                                   self.source.per_step(self.roles["plan"]), "text")
      if self.cloud_kind == "point_cloud":
        cols["point_cloud"].append(np.asarray(raw[self.roles["point_cloud"]], np.float32))
      elif self.cloud_kind == "depth":
        for cam in self.mapping.depth:
          d = np.asarray(raw[self.roles[f"depth/{cam}"]], np.float32) * self.mapping.depth_scale
          depth.setdefault(cam, []).append(d)
          k_path = self.roles[f"intrinsics/{cam}"]
          intrinsics.setdefault(cam, []).append(
              _per_step(raw[k_path], num_steps, self.source.per_step(k_path)))
          e_path = self.roles.get(f"extrinsics/{cam}")
          if e_path:
            extrinsics.setdefault(cam, []).append(
                _per_step(raw[e_path], num_steps, self.source.per_step(e_path)))
      ids.append(index)
      lengths.append(num_steps)
    lengths_arr = np.asarray(lengths, np.int64)
    cat = lambda xs: np.concatenate(xs) if xs else None
    return EpisodeBlock(
        episode_ids=np.asarray(ids, np.int64),
        starts=np.concatenate([[0], np.cumsum(lengths_arr)[:-1]]).astype(np.int64),
        lengths=lengths_arr,
        images={cam: cat(v) for cam, v in images.items()},
        state=transforms.normalize_state(cat(cols["state"]), self.stats["state"]),
        actions=normalization.normalize(cat(cols["action"]), self.stats["action"]),
        instructions=cols["instructions"],
        plans=cols["plans"] if "plan" in self.roles else None,
        point_cloud=cat(cols["point_cloud"]),
        depth={cam: cat(v) for cam, v in depth.items()} or None,
        intrinsics={cam: cat(v).astype(np.float32) for cam, v in intrinsics.items()} or None,
        extrinsics={cam: cat(v).astype(np.float32) for cam, v in extrinsics.items()} or None,
    )

  def block(self, key: tuple[int, int], progress: bool = False) -> EpisodeBlock:
    """The block ``key`` (from :meth:`block_key`), decoded (waits for a prefetch in flight)."""
    with self._lock:
      future = self._cache.get(key)
      if future is None:
        future = self._cache[key] = self._executor.submit(self._load, key, progress)
    return future.result()

  def prefetch(self, keep: Sequence[tuple[int, int]]) -> None:
    """Starts decoding the blocks in ``keep`` and forgets all others."""
    with self._lock:
      for key in list(self._cache):
        if key not in keep:
          del self._cache[key]
      for key in keep:
        if key not in self._cache:
          self._cache[key] = self._executor.submit(self._load, key)

  def close(self):
    self._executor.shutdown(wait=False, cancel_futures=True)

  # -- order ---------------------------------------------------------------------------------

  def block_key(self, epoch: int, position: int) -> tuple[int, int]:
    """The block visited ``position``-th in ``epoch``: ``(deal, block)``, the cache key."""
    if self.shuffle_episodes:
      return (epoch, position)
    if self.num_blocks == 1:
      return (0, 0)
    order = _rng(self.seed, _BLOCK_ORDER, self.index, self.process, epoch).permutation(
        self.num_blocks)
    return (0, int(order[position]))

  def block_episodes(self, key: tuple[int, int]) -> np.ndarray:
    """Dataset episode indices of block ``key``."""
    deal, b = key
    episodes = np.arange(self.lo, self.hi)
    if self.shuffle_episodes:
      episodes = _rng(self.seed, _EPISODE_ORDER, self.index, self.process, deal).permutation(
          episodes)
    n = self.hi - self.lo
    return episodes[n * b // self.num_blocks:n * (b + 1) // self.num_blocks]

  def window_repeats(self, block: EpisodeBlock) -> np.ndarray:
    """[N] int64 >= 1: how often each window of ``block`` appears in an epoch,
    ``1 + round(repeats_per_metre * |dxyz|)`` with ``dxyz`` the raw translation (m) of its first
    action (``config.data.repeats_per_metre``; 0: once each)."""
    if self.repeats_per_metre <= 0:
      return np.ones(block.num_steps, np.int64)
    raw = normalization.unnormalize(block.actions, self.stats["action"])[:, :3]
    metres = np.sqrt(np.sum(np.square(raw, dtype=np.float64), axis=1))
    return 1 + np.rint(self.repeats_per_metre * metres).astype(np.int64)

  def window_order(self, epoch: int, key: tuple[int, int]) -> np.ndarray:
    """The permutation of block ``key``'s windows (flat step ids) in ``epoch``."""
    cache_key = (epoch, *key)
    order = self._orders.get(cache_key)
    if order is None:
      block = self.block(key)
      ids = np.repeat(np.arange(block.num_steps), self.window_repeats(block))
      order = _rng(self.seed, _WINDOW_ORDER, self.index, self.process, epoch, *key).permutation(
          ids)
      self._orders[cache_key] = order
      while len(self._orders) > 4:  # current and next blocks' orders, nothing older
        del self._orders[next(iter(self._orders))]
    return order


def dataset_entries(data) -> list:
  """The datasets of ``config.data``: its named ``mixture`` (fisjax/data/oxe.py) where set,
  else ``datasets``; checked (non-empty, unique names, positive weights)."""
  entries = oxe.mixture_entries(data) if data.get("mixture", "") else list(data.datasets)
  if not entries:
    raise ValueError("config.data.datasets is empty; expected at least one dataset")
  names = [e["name"] for e in entries]
  if len(set(names)) != len(names):
    raise ValueError(f"config.data.datasets: dataset names must be unique; got {names}")
  weights = np.asarray([float(e.get("weight", 1.0)) for e in entries])
  if np.any(weights <= 0) or not np.all(np.isfinite(weights)):
    raise ValueError(f"config.data.datasets: weights must be positive; got "
                     f"{dict(zip(names, weights.tolist()))}")
  return entries


def open_datasets(config, entries: Sequence, process_index: int = 0, process_count: int = 1,
                  log: Callable[[str], None] = print,
                  norm_stats: Mapping[str, Any] | None = None) -> list[_Dataset]:
  """The mixture's datasets, validated, with their statistics (computed once and cached, or
  ``norm_stats[name]`` where given: a checkpoint's, to read new episodes as its run did)."""
  names = [e["name"] for e in entries]
  if norm_stats is not None and (missing := [n for n in names if n not in norm_stats]):
    raise ValueError(f"norm_stats: no statistics for dataset(s) {missing}; they hold "
                     f"{sorted(norm_stats)}")
  seed = int(config.data.shuffle_seed)
  datasets: list[_Dataset] = []
  for i, e in enumerate(entries):
    # stats_from: normalised with an earlier dataset's statistics (e.g. DAgger data beside the
    # demonstrations it corrects), so one set of statistics un-normalises the policy's actions.
    source = e.get("stats_from", "") or None
    if source is not None and source not in names[:i]:
      raise ValueError(f"config.data.datasets[{i}] ({names[i]!r}): stats_from={source!r} "
                       f"must name a dataset listed before it, one of {names[:i]}")
    stats = (datasets[names.index(source)].stats if source is not None
             else None if norm_stats is None else norm_stats[names[i]])
    datasets.append(_Dataset(i, e, config, seed, process_index, process_count, log, stats))
  return datasets


class TrainLoader:
  """Iterator of host-local training batches; see the module docstring.

  Attributes:
    norm_stats: ``{dataset name: {"action": stats, "state": stats}}``, plain lists
      (normalization.py); the trainer saves it in every checkpoint.
    batch_size: the host-local batch size (``config.data.batch_size / process_count``).
  """

  def __init__(self, config, process_index: int = 0, process_count: int = 1, *,
               prompt_fn: PromptFn | None = None, return_info: bool = False,
               log: Callable[[str], None] = print,
               norm_stats: Mapping[str, Any] | None = None):
    data = config.data
    entries = dataset_entries(data)
    weights = np.asarray([float(e.get("weight", 1.0)) for e in entries])
    if not 0 <= process_index < process_count:
      raise ValueError(f"process_index {process_index} outside [0, {process_count})")
    if data.batch_size % process_count:
      raise ValueError(f"config.data.batch_size = {data.batch_size}: expected a multiple of "
                       f"the process count {process_count}")
    self.config = config
    self.process_index, self.process_count = process_index, process_count
    self.batch_size = data.batch_size // process_count
    self.seed = int(data.shuffle_seed)
    self.weights = weights / weights.sum()
    self.return_info = return_info
    self._batch_spec = spec.training_batch(config.model, tuple(config.model.system1_inputs))
    self._latent_stride = latent_age_stride(config)
    self._chain = transforms.observation_chain(config.model)  # the policy's too
    self._prompt_fn = prompt_fn or self._chain.prompt
    self._augment = dict(_DEFAULT_AUGMENT)
    for key in _DEFAULT_AUGMENT:
      if f"augment_{key}" in data:
        self._augment[key] = data[f"augment_{key}"]
    self._datasets = open_datasets(config, entries, process_index, process_count, log,
                                   norm_stats)
    self.norm_stats = {d.name: copy.deepcopy(d.stats) for d in self._datasets}
    self._position = self._initial_position()
    self._prefetch = max(0, int(data.get("prefetch", 2)))
    self._thread: threading.Thread | None = None
    self._queue: queue.Queue | None = None
    self._stop = threading.Event()
    for d in self._datasets:  # decode (and so validate) the first block of each now
      d.block(d.block_key(0, 0), progress=True)

  # -- position ------------------------------------------------------------------------------

  def _initial_position(self) -> dict:
    return {"batch": 0, "datasets": [{"epoch": 0, "block": 0, "window": 0}
                                     for _ in self._datasets]}

  def state(self) -> dict[str, Any]:
    """The data position after the last batch returned (JSON-able)."""
    return {"version": STATE_VERSION, "process_index": self.process_index,
            "process_count": self.process_count, "seed": self.seed,
            "datasets": [d.name for d in self._datasets],
            "batch_size": self.config.data.batch_size,
            "position": copy.deepcopy(self._position)}

  def restore(self, state: Mapping[str, Any]) -> None:
    """Continues from ``state`` (from :meth:`state`, possibly of another run of the same config).

    Raises:
      ValueError: if ``state`` was saved under another process layout, seed, batch size or
        dataset list: the continuation would not be the one an unbroken run gives.
    """
    mine = self.state()
    for key in ("version", "process_index", "process_count", "seed", "datasets", "batch_size"):
      if state.get(key) != mine[key]:
        raise ValueError(f"loader state: {key} is {state.get(key)!r}; this loader has "
                         f"{mine[key]!r}, so the saved position does not apply")
    self._stop_thread()
    self._position = copy.deepcopy(dict(state["position"]))

  # -- batches -------------------------------------------------------------------------------

  def _take(self, d: _Dataset, pos: dict, count: int) -> list[tuple[tuple, np.ndarray]]:
    """The next ``count`` windows of ``d``: ``[(block key, flat step ids)]``; advances pos."""
    out = []
    while count > 0:
      key = d.block_key(pos["epoch"], pos["block"])
      perm = d.window_order(pos["epoch"], key)
      n = min(count, len(perm) - pos["window"])
      out.append((key, perm[pos["window"]:pos["window"] + n]))
      pos["window"] += n
      count -= n
      if pos["window"] == len(perm):
        pos["window"] = 0
        pos["block"] += 1
        if pos["block"] == d.num_blocks:
          pos["block"], pos["epoch"] = 0, pos["epoch"] + 1
    current = d.block_key(pos["epoch"], pos["block"])
    following = (d.block_key(pos["epoch"], pos["block"] + 1) if pos["block"] + 1 < d.num_blocks
                 else d.block_key(pos["epoch"] + 1, 0))
    d.prefetch([current, following, *(key for key, _ in out)])
    return out

  def _make_batch(self, position: dict) -> tuple[dict, dict]:
    """The batch at ``position`` and the position after it (a pure function of both)."""
    position = copy.deepcopy(position)
    model = self.config.model
    b = self.batch_size
    rng = _rng(self.seed, _BATCH, self.process_index, position["batch"])
    choice = (rng.choice(len(self._datasets), size=b, p=self.weights)
              if len(self._datasets) > 1 else np.zeros(b, np.int64))
    j = sample_offsets(rng, model.slow_fast_ratio, b, self._latent_stride)
    want_cloud = validation.needs_point_cloud(model)
    s2_cloud = "point_cloud" in tuple(model.system2_inputs)
    order, parts = [], []
    for d in self._datasets:
      slots = np.flatnonzero(choice == d.index)
      if not slots.size:
        continue
      start = 0
      for key, flat in self._take(d, position["datasets"][d.index], slots.size):
        where = slots[start:start + flat.size]
        start += flat.size
        block = d.block(key)
        w = block.windows(flat, j[where], model.action_chunk, self._prompt_fn, d.use_plan,
                          spec.state_source(model))
        if want_cloud:
          w["s1_cloud"] = self._clouds(rng, d, block, w["s1_flat"])
          if s2_cloud:
            w["s2_cloud"] = self._clouds(rng, d, block, w["s2_flat"])
        w["info"]["dataset"] = np.full(flat.size, d.index, np.int64)
        w["info"]["j"] = j[where]
        order.append(where)
        parts.append(w)
    inverse = np.argsort(np.concatenate(order), kind="stable")
    cat = lambda key: np.concatenate([p[key] for p in parts])[inverse]
    cameras = self._chain.cameras
    s1_images = self._chain.stack_cameras(
        {c: np.concatenate([p["s1_images"][c] for p in parts])[inverse] for c in cameras})
    s2_images = self._chain.stack_cameras(
        {c: np.concatenate([p["s2_images"][c] for p in parts])[inverse] for c in cameras})
    if self.config.data.augment:
      aug = image_ops.sample_augmentation(rng, b, len(cameras), self._augment)
      s1_images = image_ops.augment(s1_images, aug)
      s2_images = image_ops.augment(s2_images, aug)
    s2_obs = {"images": s2_images, "tokens": cat("tokens").astype(np.int32),
              "token_mask": cat("token_mask").astype(bool),
              "target_mask": cat("target_mask").astype(bool)}
    s1_obs = {}
    if "image" in tuple(model.system1_inputs):
      s1_obs["images"] = s1_images
    if "point_cloud" in tuple(model.system1_inputs):
      s1_obs["point_cloud"] = cat("s1_cloud")
    if "state" in tuple(model.system1_inputs):
      s1_obs["state"] = cat("s1_state").astype(np.float32)
    if s2_cloud:
      s2_obs["point_cloud"] = cat("s2_cloud")
    if "state" in tuple(model.system2_inputs):
      s2_obs["state"] = cat("s2_state").astype(np.float32)
    batch = {"s2_obs": s2_obs, "s1_obs": s1_obs,
             "actions": cat("actions").astype(np.float32),
             "action_mask": cat("action_mask").astype(bool)}
    spec.check_tree(batch, self._batch_spec)  # the contract the model and the loss check too
    if self.return_info:
      batch["info"] = {k: np.concatenate([p["info"][k] for p in parts])[inverse]
                       for k in ("dataset", "episode", "t", "s2_step", "j")}
    position["batch"] += 1
    return batch, position

  def _clouds(self, rng, d: _Dataset, block: EpisodeBlock, flat: np.ndarray) -> np.ndarray:
    """[len(flat), N, 3]: the chain's cloud of each step, drawn one after another from ``rng``."""
    def raw(f):  # the step's cloud, or its depth and cameras, as the policy receives them
      if d.cloud_kind == "point_cloud":
        return {"point_cloud": block.point_cloud[f]}
      return {"depth": {c: v[f] for c, v in block.depth.items()},
              "intrinsics": {c: v[f] for c, v in block.intrinsics.items()},
              "extrinsics": {c: v[f] for c, v in (block.extrinsics or {}).items()}}
    return np.stack([self._chain.cloud(rng, raw(f)) for f in flat])

  # -- iteration -----------------------------------------------------------------------------

  def _produce(self, position: dict, out: queue.Queue, stop: threading.Event) -> None:
    try:
      while not stop.is_set():
        item = self._make_batch(position)
        position = item[1]
        while not stop.is_set():
          try:
            out.put(item, timeout=0.1)
            break
          except queue.Full:
            continue
    except BaseException as e:
      out.put(e)  # re-raised in the consumer

  def _stop_thread(self) -> None:
    if self._thread is not None:
      self._stop.set()
      self._thread.join()
      self._thread, self._queue = None, None
      self._stop = threading.Event()

  def __iter__(self) -> TrainLoader:
    return self

  def __next__(self) -> dict[str, Any]:
    if self._prefetch == 0:
      batch, self._position = self._make_batch(self._position)
      return batch
    if self._thread is None:
      self._queue = queue.Queue(maxsize=self._prefetch)
      self._thread = threading.Thread(
          target=self._produce, args=(copy.deepcopy(self._position), self._queue, self._stop),
          name="fisjax-data-batches", daemon=True)
      self._thread.start()
    item = self._queue.get()
    if isinstance(item, BaseException):
      self._stop_thread()
      raise item
    batch, self._position = item
    return batch

  def close(self) -> None:
    """Stops the background threads."""
    self._stop_thread()
    for d in self._datasets:
      d.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def make_train_loader(config, process_index: int = 0, process_count: int = 1, *,
                      prompt_fn: PromptFn | None = None, return_info: bool = False,
                      log: Callable[[str], None] = print,
                      norm_stats: Mapping[str, Any] | None = None) -> TrainLoader:
  """The training loader of ``config`` for one process (module docstring).

  Args:
    config: the full config (reads ``config.data`` and ``config.model``).
    process_index, process_count: this host's ``jax.process_index()`` / ``jax.process_count()``.
    prompt_fn: System 2's text builder; default: :func:`make_prompt_fn` (fisjax.tokenizers).
    return_info: add ``batch["info"]`` = ``{"dataset", "episode", "t", "s2_step", "j"}``
      [B] ints (debugging, tests).
    log: where to say what it is doing (statistics computed, datasets found).
    norm_stats: ``{dataset name: {"action": ..., "state": ...}}`` to normalise with instead of
      each dataset's own (a checkpoint's ``norm_stats``: new episodes read as its run read its
      data); default: each dataset's, computed once and cached.

  Returns:
    A :class:`TrainLoader`. Building it validates every dataset against the config and
    decodes the first block of each, so bad data fails here.
  """
  return TrainLoader(config, process_index, process_count, prompt_fn=prompt_fn,
                     return_info=return_info, log=log, norm_stats=norm_stats)
