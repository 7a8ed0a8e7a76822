"""Collects the scripted experts' demonstrations into the sim RLDS dataset.

    python -m fisjax.sim.collect --tasks all --episodes 100 --out data
    python -m fisjax.sim.collect --tasks close_box,phone_on_base --episodes 20 --batch 8 \
        --out /tmp/d

writes ``<out>/fisjax_sim/1.0.0`` (docs/design.md, "The sim dataset"), which
``configs/tiny.py``'s data section reads. The environments run in vmapped batches of ``--batch``:
the env's jitted batched reset, expert and step (:func:`fisjax.sim.batched`, the programs that
evaluation runs too) alternate for at most the task's horizon. Only successful episodes are kept,
``--episodes`` per task.

``--action-noise SIGMA`` (m; ``config.data.collect_action_noise``) collects DART-style
(Laskey et al., 2017): the executed translation gets N(0, SIGMA^2) per axis at every decision,
while the stored action stays the expert's clean one for the state reached. The expert re-plans
from that state, so the data holds states off the expert's own path with the corrections back
to it, which a policy's own errors lead it into. ``--action-noise-relative R``
(``config.data.collect_action_noise_relative``) adds R times the length of the expert's move to
that std, so that the long moves (the approach from the home pose, the carry after a grasp),
which a policy misses by the most, get the most noise.

An episode of ``T`` steps holds, at step ``t``, the observation before the ``t``-th action, that
action (the expert's), the plan text of the expert's phase, and the reward of the transition
(1 on the last step, where the task succeeded). ``is_first`` is set at step 0, ``is_last`` and
``is_terminal`` at step ``T - 1``: its action reaches success, and no step after it is stored.

``driver`` (:class:`Driver`; ``python -m fisjax.training.dagger``) collects a DAgger round (Ross et
al., 2011): a trained policy acts for the first decisions of each episode (one to the task's
number of keyframes, drawn per episode) and the expert for the rest, while every step stores the
expert's action for the state reached. The states are the policy's own, misses included, and the
labels the expert's way on from them. ``episodes`` then counts rollouts per task, and the
successful ones are kept (the expert's labels from a state it could not recover from would teach
nothing); their initial states are new, drawn from the driver's name.

Resumable. Each batch is written as its own shard (``<out>/.collect.fisjax_sim/<task>/
<k>.npz``, atomically: written under a temporary name, then renamed), and a re-run with the
same settings skips the shards present, so an interrupted run continues where it stopped and
ends with the same episodes as an uninterrupted one (batch ``k`` of a task always uses the same
random keys). The dataset itself is written last, by :func:`fisjax.data.write_rlds_dataset`,
which renames a finished folder into place: an interrupted run never leaves a dataset that
reads as complete. The shards are removed once it is written.
"""

from __future__ import annotations

import fisjax  # noqa: F401  isort: skip  (sets the MJX XLA flag before JAX starts)

import argparse
import dataclasses
import functools
import json
import math
import os
import shutil
import sys
import time
import types
import warnings
import zlib
from typing import Any, Callable, Iterator, Sequence

import jax
import numpy as np

from fisjax import geometry
from fisjax.sim import env as env_lib
from fisjax.sim import panda
from fisjax.sim import tasks as tasks_lib

DATASET = "fisjax_sim"
VERSION = "1.0.0"
#: Folded into the seed so that collection's initial states are not evaluation's
#: (``fisjax/eval/rollout.py`` folds in small seed indices).
_DATA_STREAM = 0x5EEDDA7A & 0x7FFFFFFF
#: A task whose expert needs more than this many attempts per wanted episode is an error.
MAX_ATTEMPTS_PER_EPISODE = 4


def obs_keys(cameras: Sequence[str]) -> tuple[str, ...]:
  """The sim observation keys a collection stores: the first camera's ``image`` (and the cloud
  from its depth), one ``image_<name>`` per further camera (the env's naming), the robot's."""
  return (*[geometry.sim_obs_key("image", i, c) for i, c in enumerate(cameras)], "depth",
          "point_cloud", "state", "joint_pos")


@dataclasses.dataclass(frozen=True)
class Settings:
  """What determines the collected episodes (stored with the shards; a resume must match).

  Attributes:
    batch: environments per jitted rollout.
    seed: base random seed.
    mode: ``"keyframe"`` or ``"dense"`` (see :class:`fisjax.sim.Env`).
    image_size: square camera image side, pixels.
    num_points: points per point cloud.
    point_bounds: the clouds' workspace box ``((xmin, ymin, zmin), (xmax, ymax, zmax))``
      (world frame, metres) or None (see :class:`fisjax.sim.Env`).
    colours, lighting, distractors: domain randomisation (see :class:`fisjax.sim.Env`).
    action_noise: std (m, per axis) of the Gaussian noise added to the *executed* translation
      at every decision (DART); the stored action is the expert's. 0: none.
    action_noise_relative: more std per metre of the expert's move: a decision whose clean
      translation is ``d`` gets ``action_noise + action_noise_relative * |d|`` (m, per axis).
    driver: the name of the :class:`Driver` whose policy leads the episodes (DAgger), set by
      :func:`collect`; "" for the expert's own demonstrations.
    cameras: the views rendered and stored (``config.model.cameras``), ``"front"`` first: its
      image is ``image`` and its depth makes the point cloud; the others (``"wrist"``) are
      stored as ``image_<name>``.
  """
  batch: int = 16
  seed: int = 0
  mode: str = "keyframe"
  image_size: int = 64
  num_points: int = 256
  point_bounds: tuple | None = None
  colours: bool = False
  lighting: bool = False
  distractors: int = 0
  action_noise: float = 0.0
  action_noise_relative: float = 0.0
  driver: str = ""
  cameras: tuple[str, ...] = ("front",)

  def __post_init__(self):
    cameras = tuple(str(c) for c in self.cameras)
    object.__setattr__(self, "cameras", cameras)  # a list from a config or JSON: hashable
    if (not cameras or cameras[0] != "front" or len(set(cameras)) != len(cameras)
        or any(c not in panda.CAMERAS for c in cameras)):
      raise ValueError(f"cameras (config.model.cameras) must start with 'front' and name each "
                       f"of {panda.CAMERAS} at most once, got {cameras!r}")
    for name, unit in (("action_noise", " (m)"), ("action_noise_relative", "")):
      value = getattr(self, name)
      if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0{unit}, got {value!r}")
    for name, low in (("batch", 1), ("image_size", 1), ("num_points", 1), ("distractors", 0)):
      value = getattr(self, name)
      if int(value) != value or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    box = geometry.check_bounds(self.point_bounds, "point_bounds")
    if box is not None:  # hashable and JSON-stable: the settings key caches and the shards
      object.__setattr__(self, "point_bounds", tuple(tuple(float(x) for x in r) for r in box))
    if self.mode not in env_lib.MODES:
      raise ValueError(f"mode must be one of {env_lib.MODES}, got {self.mode!r}")


#: Each :class:`Settings` field but batch, seed and driver -> the config key that sets it.
#: train.py compares these with a present dataset's metadata (fisjax.training.trainer); batch and
#: seed only choose which episodes are drawn, not what kind, and driver is the collection's.
CONFIG_KEYS = {
    "mode": "sim.mode", "image_size": "sim.image_size", "num_points": "sim.num_points",
    "point_bounds": "model.pointcloud.bounds", "colours": "sim.domain.colours",
    "lighting": "sim.domain.lighting", "distractors": "sim.domain.distractors",
    "action_noise": "data.collect_action_noise",
    "action_noise_relative": "data.collect_action_noise_relative", "cameras": "model.cameras"}


def settings_from_config(config, **overrides) -> Settings:
  """The :class:`Settings` of a config's keys (:data:`CONFIG_KEYS`; ``configs/tiny.py``), with
  ``config.eval.episodes`` as the batch. A key an older config lacks takes the field's default."""
  defaults = Settings()
  # The batch is evaluation's (config.eval.episodes, one seed's episodes at once): collection
  # and eval.py then run the same env programs, which the compilation cache shares.
  values = dict(batch=int(config.eval.episodes), seed=int(config.seed))
  for field, key in CONFIG_KEYS.items():
    node = config
    for part in key.split("."):
      node = node.get(part, None) if node is not None else None
    default = getattr(defaults, field)
    values[field] = (default if node is None
                     else type(default)(node) if isinstance(default, (bool, int, float, str))
                     else node)
  values.update(overrides)
  return Settings(**values)


def resolve_tasks(tasks: str | Sequence[str], warn=True) -> tuple[str, ...]:
  """Task names from ``"all"``, ``"close_box,phone_on_base"`` or a sequence of names.

  ``"all"`` is every implemented task (a warning lists the suite's tasks not written yet); a
  named task must be implemented.
  """
  if isinstance(tasks, str):
    if tasks == "all":
      missing = [t for t in tasks_lib.TASKS if t not in tasks_lib.implemented()]
      if missing and warn:
        warnings.warn(f"tasks='all': {len(missing)} of the suite's {len(tasks_lib.TASKS)} tasks "
                      f"are not implemented yet and are left out: {', '.join(missing)}",
                      stacklevel=2)
      return tasks_lib.implemented()
    tasks = [t.strip() for t in tasks.split(",") if t.strip()]
  tasks = tuple(tasks)
  if not tasks:
    raise ValueError("tasks: expected 'all' or at least one task name, got none")
  for t in tasks:
    tasks_lib.get_task(t)  # unknown / not implemented: a ValueError / NotImplementedError
  return tasks


# ------------------------------------------------------------------------------------------------
# Rollouts.

@dataclasses.dataclass(frozen=True)
class Driver:
  """A policy that acts instead of the expert for each episode's first decisions (DAgger).

  Attributes:
    name: what identifies the policy (e.g. its checkpoint): recorded as ``Settings.driver``, so a
      resume with another policy is refused, and folded into the reset keys.
    act_for: ``(task, env) -> act``, ``act(state) -> [B, 7]`` the policy's actions (robot
      units) for a batch of the task's env states.
  """
  name: str
  act_for: Callable[[str, env_lib.Env], Callable[[Any], Any]]


def lead_decisions(env: env_lib.Env, rngs: jax.Array) -> np.ndarray:
  """``[B]`` decisions for which the driver acts in the episodes of reset keys ``rngs``: uniform
  in ``1 .. env.task.num_waypoints * env.expert_period`` (each keyframe's state reachable by the
  policy), a pure function of the keys."""
  rngs = np.asarray(rngs, np.uint32).reshape(len(rngs), -1)
  most = env.task.num_waypoints * env.expert_period
  return np.asarray([np.random.default_rng(k.tolist()).integers(1, most + 1) for k in rngs])


def _env_settings(settings: Settings) -> Settings:
  """``settings`` without what only the rollout uses (the DART noise, the driver): the key under
  which envs and their compiled programs are shared."""
  return dataclasses.replace(settings, action_noise=0.0, action_noise_relative=0.0, driver="")


def make_env(task: str, settings: Settings) -> env_lib.Env:
  return _make_env(task, _env_settings(settings))


@functools.lru_cache(maxsize=None)
def _make_env(task: str, settings: Settings) -> env_lib.Env:
  return env_lib.Env(task, mode=settings.mode, image_size=settings.image_size,
                     num_points=settings.num_points, point_bounds=settings.point_bounds,
                     cameras=settings.cameras,
                     colours=settings.colours, lighting=settings.lighting,
                     distractors=settings.distractors)


def _batched(task: str, settings: Settings) -> env_lib.Batched:
  return _batched_env(task, _env_settings(settings))


@functools.lru_cache(maxsize=None)
def _batched_env(task: str, settings: Settings) -> env_lib.Batched:
  fns = env_lib.batched(make_env(task, settings))
  env_lib.warm_up(fns, settings.batch)  # in evaluation's order (see warm_up)
  return fns


def rollout(task: str, settings: Settings, rngs: jax.Array,
            act: Callable[[Any], Any] | None = None) -> dict:
  """One batch of expert episodes, as host arrays.

  The env's batched reset, step and expert (:func:`fisjax.sim.batched`) alternate in a Python
  loop for at most the task's horizon, stopping once every episode is done. They are the
  programs ``eval.py`` runs, so with the compilation cache on (``train.py`` turns it on before
  collecting) an evaluation at the collection's batch size loads them instead of compiling.

  Args:
    rngs: [batch] reset keys (:func:`episode_keys`).
    act: a driver's ``act(state) -> [B, 7]`` (:class:`Driver`): executed instead of the expert's
      action at each episode's first :func:`lead_decisions` decisions; the expert's is stored.

  Returns:
    ``steps`` (``obs/<key>``, ``action``, ``phase``, ``reward``, ``valid``; each [B, T, ...], T
    <= horizon, ``valid`` marking the steps taken before the episode was done), ``success`` [B],
    ``instruction`` [B], ``extrinsics`` [B, 4, 4] (the first camera's, at reset).
  """
  env, reset, step, expert = _batched(task, settings)
  state = reset(rngs)
  # On the host: no JAX trace but the env's own between two tasks' warm-ups (sim.warm_up).
  cam = jax.device_get({"cam_xpos": state.data.cam_xpos, "cam_xmat": state.data.cam_xmat})
  extrinsics = [env.cameras[0].extrinsics(types.SimpleNamespace(**{k: v[b] for k, v in
                                                                   cam.items()}))
                for b in range(len(rngs))]
  first = {"instruction": np.asarray(state.info["instruction"]),
           "extrinsics": np.stack(extrinsics)}
  steps = []
  # DART noise from the episodes' own (raw, episode_keys') reset keys: batch k of a task always
  # gets the same noise.
  noise = (np.random.default_rng(np.asarray(rngs).ravel().tolist())
           if settings.action_noise > 0 or settings.action_noise_relative > 0 else None)
  lead = lead_decisions(env, rngs) if act is not None else np.zeros(len(rngs), np.int64)
  keys = obs_keys(settings.cameras)
  for t in range(env.horizon):
    action, phase = expert(state)
    executed = action
    if noise is not None:  # on the host, as eval.py steps (the same env program)
      executed = np.array(action)
      std = (settings.action_noise + settings.action_noise_relative
             * np.linalg.norm(executed[:, :3], axis=1, keepdims=True))  # [B, 1], m
      executed[:, :3] += std * noise.standard_normal((len(executed), 3))
    if np.any(t < lead):
      executed = np.where((t < lead)[:, None], np.asarray(act(state)), np.asarray(executed))
    new = step(state, executed)
    done = np.asarray(state.done) > 0
    steps.append(jax.device_get({"obs": {k: state.obs[k] for k in keys},
                                 "action": action, "phase": phase, "reward": new.reward}))
    steps[-1]["valid"] = ~done
    state = new
    if np.all(np.asarray(state.done) > 0):
      break
  stacked = jax.tree.map(lambda *xs: np.stack(xs, axis=1), *steps)
  return {"steps": stacked, "success": np.asarray(state.metrics["success"]) > 0, **first}


def episode_keys(task: str, shard: int, settings: Settings) -> jax.Array:
  """The ``[batch]`` reset keys of batch ``shard`` of ``task`` (fixed by the settings)."""
  key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), _DATA_STREAM)
  if settings.driver:  # a DAgger round's episodes start from states of their own
    key = jax.random.fold_in(key, zlib.crc32(settings.driver.encode()) & 0x7FFFFFFF)
  key = jax.random.fold_in(jax.random.fold_in(key, tasks_lib.TASKS.index(task)), shard)
  return jax.random.split(key, settings.batch)


def successful_episodes(out: dict) -> dict:
  """The successful episodes of one batch rollout, their steps concatenated.

  Args:
    out: host arrays of a rollout: ``steps/...`` [B, horizon, ...], ``steps/valid`` [B, horizon]
      (the step was taken before the episode ended), ``success`` [B], ``instruction`` [B],
      ``extrinsics`` [B, 4, 4].

  Returns:
    ``steps/...`` [sum of lengths, ...] of the successful episodes in batch order, ``lengths``
    [E], ``instruction`` [E], ``extrinsics`` [E, 4, 4], and ``attempts`` (B), ``successes`` (E).
  """
  success = np.asarray(out["success"], bool)
  valid = np.asarray(out["steps"]["valid"], bool)
  lengths = valid.sum(axis=1)
  # The env freezes a done episode, so its valid steps are a prefix.
  if not np.array_equal(valid, np.arange(valid.shape[1]) < lengths[:, None]):
    raise AssertionError("collect: valid steps of a rollout are not a prefix of its steps")
  keep = np.flatnonzero(success & (lengths > 0))
  flat = {}
  for path, value in _flatten(out["steps"]).items():
    if path == "valid":
      continue
    parts = [np.asarray(value[i, :lengths[i]]) for i in keep]
    flat[f"steps/{path}"] = (np.concatenate(parts) if parts
                             else np.zeros((0, *np.shape(value)[2:]), np.asarray(value).dtype))
  return {**flat, "lengths": lengths[keep].astype(np.int64),
          "instruction": np.asarray(out["instruction"])[keep].astype(np.int64),
          "extrinsics": np.asarray(out["extrinsics"], np.float32)[keep],
          "attempts": np.int64(len(success)), "successes": np.int64(len(keep))}


def _flatten(tree, prefix=""):
  if isinstance(tree, dict):
    out = {}
    for k, v in tree.items():
      out.update(_flatten(v, f"{prefix}{k}/"))
    return out
  return {prefix[:-1]: tree}


# ------------------------------------------------------------------------------------------------
# Shards on disk.

def staging_dir(out: str, name: str = DATASET) -> str:
  return os.path.join(os.fspath(out), f".collect.{name}")


def _check_settings(stage: str, settings: Settings) -> None:
  path = os.path.join(stage, "settings.json")
  wanted = json.loads(json.dumps(dataclasses.asdict(settings)))  # tuples as JSON lists
  if os.path.exists(path):
    with open(path) as f:
      found = json.load(f)
    # A setting added since those shards were written has its default there.
    defaults = json.loads(json.dumps(dataclasses.asdict(Settings())))
    found = {**defaults, **found}
    if found != wanted:
      diff = {k: (found.get(k), wanted[k]) for k in wanted if found.get(k) != wanted[k]}
      raise ValueError(
          f"collect: {stage} holds shards of an interrupted run with other settings "
          f"(setting: (stored, requested)) {diff}; re-run with the stored settings to resume, "
          "or delete that folder to start afresh")
    return
  os.makedirs(stage, exist_ok=True)
  _atomic_write(path, lambda f: f.write(json.dumps(wanted, indent=1).encode()))


def _atomic_write(path: str, write) -> None:
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "wb") as f:
    write(f)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)  # atomic on a local filesystem: the shard is whole or absent


def _shard_path(stage: str, task: str, shard: int) -> str:
  return os.path.join(stage, task, f"{shard:05d}.npz")


def write_shard(path: str, episodes: dict) -> None:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  _atomic_write(path, lambda f: np.savez(f, **episodes))


def read_shard(path: str) -> dict:
  with np.load(path) as z:
    return {k: z[k] for k in z.files}


def _task_shards(stage: str, task: str) -> list[dict]:
  """The task's shards present, in order, up to the first missing one."""
  shards = []
  while os.path.exists(path := _shard_path(stage, task, len(shards))):
    shards.append(read_shard(path))
  return shards


# ------------------------------------------------------------------------------------------------
# The dataset.

def _episodes(stage: str, tasks: Sequence[str], episodes: int | None,
              settings: Settings) -> Iterator[dict]:
  """The first ``episodes`` (None: all) successful episodes of each task, as the RLDS writer
  takes them."""
  for task in tasks:
    env = make_env(task, settings)
    keys = obs_keys(settings.cameras)
    intrinsics = np.asarray(env.cameras[0].intrinsics, np.float32)
    plan = np.asarray(env.task.plan, object)
    shards = _task_shards(stage, task)
    left = sum(len(s["lengths"]) for s in shards) if episodes is None else episodes
    wanted = left
    for shard in shards:
      starts = np.concatenate([[0], np.cumsum(shard["lengths"])])
      for e in range(min(left, len(shard["lengths"]))):
        sl = slice(starts[e], starts[e + 1])
        n = sl.stop - sl.start
        last = np.arange(n) == n - 1
        yield {
            "steps": {
                "observation": {k: shard[f"steps/obs/{k}"][sl] for k in keys},
                "action": shard["steps/action"][sl],
                "language_instruction": env.task.instructions[int(shard["instruction"][e])],
                "plan": list(plan[shard["steps/phase"][sl]]),
                "reward": shard["steps/reward"][sl].astype(np.float32),
                "discount": np.ones(n, np.float32),
                "is_first": np.arange(n) == 0,
                "is_last": last,
                "is_terminal": last,
            },
            "episode_metadata": {"task": task, "intrinsics": intrinsics,
                                 "extrinsics": shard["extrinsics"][e]},
        }
      left -= min(left, len(shard["lengths"]))
    if left:
      raise AssertionError(f"collect: task {task!r} has {wanted - left} of {wanted} episodes")


def _table(stats: dict[str, dict]) -> str:
  rows = [f"{'task':<20} {'attempts':>8} {'successes':>9} {'success':>8} {'kept':>5} "
          f"{'time (s)':>8}"]
  for task, s in stats.items():
    rows.append(f"{task:<20} {s['attempts']:>8} {s['successes']:>9} {s['rate']:>8.3f} "
                f"{s['kept']:>5} {s['seconds']:>8.1f}")
  return "\n".join(rows)


def collect(tasks: str | Sequence[str] = "all", episodes: int = 100, out: str = "data", *,
            settings: Settings | None = None, name: str = DATASET, overwrite: bool = False,
            keep_shards: bool = False, progress: bool = True, driver: Driver | None = None,
            log=print) -> dict:
  """Collects ``episodes`` successful expert episodes per task into ``<out>/<name>/1.0.0``.

  Args:
    tasks: ``"all"`` (the implemented tasks), comma-separated names, or a sequence of names.
    episodes: successful episodes kept per task; with a ``driver``, rollouts per task (whole
      batches: rounded up to a multiple of ``settings.batch``; their successful episodes are
      kept, however many).
    out: the tfds data directory.
    settings: batch, seed, mode, image size, points, domain randomisation (:class:`Settings`).
    name: the dataset's name.
    overwrite: replace an existing dataset; otherwise an existing one is left as it is.
    keep_shards: keep the per-batch shards after the dataset is written.
    progress: show a tqdm progress bar.
    driver: a policy that leads each episode (DAgger, module docstring); None: the expert alone.
    log: where the table and messages go.

  Returns:
    ``{"path", "stats": {task: {"attempts", "successes", "rate", "kept", "seconds"}},
    "mean_success", "min_success", "seconds"}``.

  Raises:
    RuntimeError: a task's expert succeeded too rarely to give ``episodes`` episodes within
      ``MAX_ATTEMPTS_PER_EPISODE * episodes`` attempts.
  """
  from fisjax.data import rlds, rlds_writer  # noqa: PLC0415

  t_start = time.time()
  settings = dataclasses.replace(settings or Settings(),
                                 driver=driver.name if driver is not None else "")
  if int(episodes) != episodes or episodes < 1:
    raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
  tasks = resolve_tasks(tasks)
  existing = rlds.find_version_dir(out, name, VERSION)
  if existing is not None and not overwrite:
    log(f"collect: {existing} exists already; nothing to do (pass overwrite=True / --overwrite "
        "to collect it again)")
    return {"path": str(existing), "stats": {}, "mean_success": float("nan"),
            "min_success": float("nan"), "seconds": 0.0}
  stage = staging_dir(out, name)
  _check_settings(stage, settings)

  bar = None
  if progress:
    from tqdm.auto import tqdm  # noqa: PLC0415
    bar = tqdm(total=episodes * len(tasks), unit="episode", dynamic_ncols=True, file=sys.stderr)
  stats = {}
  try:
    for task in tasks:
      t0 = time.time()
      shards = _task_shards(stage, task)
      attempts = sum(int(s["attempts"]) for s in shards)
      successes = sum(int(s["successes"]) for s in shards)
      # What ``episodes`` counts: the rollouts with a driver, the successes without.
      counted = (lambda: attempts) if driver else (lambda: successes)
      if bar is not None:
        bar.set_description(task)
        bar.update(min(counted(), episodes))
      act = driver.act_for(task, make_env(task, settings)) if driver else None
      while counted() < episodes:
        if driver is None and attempts >= MAX_ATTEMPTS_PER_EPISODE * episodes:
          raise RuntimeError(
              f"collect: the {task!r} expert succeeded in {successes} of {attempts} episodes "
              f"({successes / attempts:.1%}); {episodes} successes need more than "
              f"{MAX_ATTEMPTS_PER_EPISODE} attempts each. Fix the task's expert.")
        out_k = rollout(task, settings, episode_keys(task, len(shards), settings), act)
        shard = successful_episodes(out_k)
        write_shard(_shard_path(stage, task, len(shards)), shard)
        shards.append({"attempts": shard["attempts"], "successes": shard["successes"]})
        before = counted()
        attempts += int(shard["attempts"])
        successes += int(shard["successes"])
        if bar is not None:
          bar.update(min(counted(), episodes) - before)
          bar.set_postfix(success=f"{successes / attempts:.2f}", refresh=False)
      stats[task] = {"attempts": attempts, "successes": successes,
                     "rate": successes / max(attempts, 1),
                     "kept": successes if driver else episodes, "seconds": time.time() - t0}
  finally:
    if bar is not None:
      bar.close()

  rates = [s["rate"] for s in stats.values()]
  kept = sum(s["kept"] for s in stats.values())
  if kept == 0:
    raise RuntimeError(f"collect: no episode of {sum(s['attempts'] for s in stats.values())} "
                       f"succeeded ({driver.name if driver else 'the expert'} leading); "
                       "nothing to write")
  metadata = {"tasks": list(tasks), "settings": dataclasses.asdict(settings),
              "expert_success": {t: s["rate"] for t, s in stats.items()},
              "made_by": "python -m fisjax.sim.collect"}
  if driver:
    metadata.update(rollouts_per_task=int(episodes), made_by="python -m fisjax.training.dagger",
                    episodes={t: s["kept"] for t, s in stats.items()})
  else:
    metadata.update(episodes_per_task=int(episodes))
  log(f"collect: writing {kept} episodes to {os.path.join(out, name, VERSION)}")
  path = rlds_writer.write_rlds_dataset(
      out, name, _episodes(stage, tasks, None if driver else episodes, settings),
      rlds_writer.sim_features(image_size=settings.image_size, num_points=settings.num_points,
                               cameras=settings.cameras),
      version=VERSION, metadata=metadata, overwrite=overwrite,
      description=(f"DAgger round of the fisjax MJX suite: {driver.name} leading, the scripted "
                   "expert labelling (fisjax.training.dagger)." if driver else
                   "Scripted-expert demonstrations of the fisjax MJX suite (fisjax.sim.collect)."))
  if not keep_shards:
    shutil.rmtree(stage, ignore_errors=True)
  seconds = time.time() - t_start
  log(_table(stats))
  log(f"collect: {kept} episodes of {len(tasks)} tasks in {seconds:.0f} s")
  log(f"expert success: mean={float(np.mean(rates)):.3f} min={float(np.min(rates)):.3f}")
  return {"path": str(path), "stats": stats, "mean_success": float(np.mean(rates)),
          "min_success": float(np.min(rates)), "seconds": seconds}


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m fisjax.sim.collect",
      description="Collects the scripted experts' demonstrations into the sim RLDS dataset "
                  "(docs/design.md, 'The sim dataset'). Interrupted runs resume.")
  parser.add_argument("--tasks", default="all",
                      help="'all' (the implemented tasks) or comma-separated task names")
  parser.add_argument("--episodes", type=int, default=100, help="successful episodes per task")
  parser.add_argument("--out", default="data", help="tfds data directory")
  parser.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "..",
                                                       "configs", "tiny.py"),
                      help="config whose sim section gives mode, image size, points, domain")
  parser.add_argument("--batch", type=int, default=None,
                      help="environments per vmapped batch; default the config's eval.episodes "
                           "(eval.py then reuses the compiled env programs)")
  parser.add_argument("--seed", type=int, default=None, help="default: the config's seed")
  parser.add_argument("--mode", choices=env_lib.MODES, default=None,
                      help="default: the config's sim.mode (keyframe in configs/tiny.py)")
  parser.add_argument("--image-size", type=int, default=None, help="default: sim.image_size")
  parser.add_argument("--num-points", type=int, default=None, help="default: sim.num_points")
  parser.add_argument("--action-noise", type=float, default=None,
                      help="std (m) of DART noise on the executed translation; default "
                           "data.collect_action_noise")
  parser.add_argument("--action-noise-relative", type=float, default=None,
                      help="DART std added per metre of the expert's move; default "
                           "data.collect_action_noise_relative")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
  parser.add_argument("--keep-shards", action="store_true",
                      help="keep the per-batch shards after writing the dataset")
  args = parser.parse_args(argv)

  from fisjax import config as config_lib  # noqa: PLC0415
  config = config_lib.load_config(args.config)
  overrides = {k: v for k, v in (("batch", args.batch), ("seed", args.seed), ("mode", args.mode),
                                 ("image_size", args.image_size),
                                 ("num_points", args.num_points),
                                 ("action_noise", args.action_noise),
                                 ("action_noise_relative", args.action_noise_relative))
               if v is not None}
  settings = settings_from_config(config, **overrides)
  collect(args.tasks, args.episodes, args.out, settings=settings, overwrite=args.overwrite,
          keep_shards=args.keep_shards)
  return 0


if __name__ == "__main__":
  sys.exit(main())
