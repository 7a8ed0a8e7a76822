"""The scripted experts' episodes in batches: what a collection of the sim dataset rolls out.

    settings = episodes.settings_from_config(config)
    out = episodes.rollout("close_box", settings, episodes.episode_keys("close_box", 0, settings))

The environments run in vmapped batches of ``settings.batch``: the env's jitted batched reset,
expert and step (:func:`fisjax.sim.batched`, the programs that evaluation runs too) alternate for
at most the task's horizon. :func:`successful_episodes` keeps a batch's successful episodes as
flat host arrays; :mod:`fisjax.datagen.collect` stores them as shards and writes the RLDS
dataset from them (this module knows nothing of the dataset's format).

``Settings.action_noise`` (m; ``config.data.collect_action_noise``) rolls out DART-style
(Laskey et al., 2017): the executed translation gets N(0, SIGMA^2) per axis at every decision,
while the stored action stays the expert's clean one for the state reached. The expert re-plans
from that state, so the data holds states off the expert's own path with the corrections back
to it, which a policy's own errors lead it into. ``Settings.action_noise_relative`` R
(``config.data.collect_action_noise_relative``) adds R times the length of the expert's move to
that std, so that the long moves (the approach from the home pose, the carry after a grasp),
which a policy misses by the most, get the most noise.

An episode of ``T`` steps holds, at step ``t``, the observation before the ``t``-th action, that
action (the expert's), the expert's phase, and the reward of the transition (1 on the last step,
where the task succeeded).

A :class:`Driver` (``python -m fisjax.datagen.dagger``) leads a DAgger round (Ross et al., 2011):
a trained policy acts for the first decisions of each episode (one to the task's number of
keyframes, drawn per episode) and the expert for the rest, while every step stores the expert's
action for the state reached. The states are the policy's own, misses included, and the labels
the expert's way on from them; their initial states are new, drawn from the driver's name.
Batch ``k`` of a task always uses the same random keys (:func:`episode_keys`).
"""

from __future__ import annotations

import fisjax  # noqa: F401  isort: skip  (sets the MJX XLA flag before JAX starts)

import contextlib
import dataclasses
import functools
import math
import types
import warnings
import zlib
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from fisjax import geometry
from fisjax.sim import env as env_lib
from fisjax.sim import panda
from fisjax.sim import tasks as tasks_lib

#: Folded into the seed so that collection's initial states are not evaluation's
#: (``fisjax/eval/rollout.py`` folds in small seed indices).
_DATA_STREAM = 0x5EEDDA7A & 0x7FFFFFFF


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
      :func:`fisjax.datagen.collect.collect`; "" for the expert's own demonstrations.
    cameras: the views rendered and stored (``config.model.cameras``), ``"front"`` first: its
      image is ``image`` and its depth makes the point cloud; the others (``"wrist"``) are
      stored as ``image_<name>``.
    privileged_state: the task bodies' poses appended to ``state`` (a diagnostic; see
      :class:`fisjax.sim.Env`).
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
  privileged_state: bool = False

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
#: train.py compares these with a present dataset's metadata (fisjax.datagen.sim_dataset); batch
#: and seed only choose which episodes are drawn, not what kind, and driver is the collection's.
CONFIG_KEYS = {
    "mode": "sim.mode", "image_size": "sim.image_size", "num_points": "sim.num_points",
    "point_bounds": "model.pointcloud.bounds", "colours": "sim.domain.colours",
    "lighting": "sim.domain.lighting", "distractors": "sim.domain.distractors",
    "action_noise": "data.collect_action_noise",
    "action_noise_relative": "data.collect_action_noise_relative", "cameras": "model.cameras",
    "privileged_state": "model.privileged_state"}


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


@functools.cache
def _make_env(task: str, settings: Settings) -> env_lib.Env:
  return env_lib.Env(task, mode=settings.mode, image_size=settings.image_size,
                     num_points=settings.num_points, point_bounds=settings.point_bounds,
                     cameras=settings.cameras,
                     colours=settings.colours, lighting=settings.lighting,
                     distractors=settings.distractors,
                     privileged_state=settings.privileged_state)


def _batched(task: str, settings: Settings) -> env_lib.Batched:
  warm_up(task, settings)
  return _batched_env(task, _env_settings(settings))


@functools.cache
def _batched_env(task: str, settings: Settings) -> env_lib.Batched:
  return env_lib.batched(make_env(task, settings))


_WARM: set = set()  # the (task, env settings) whose programs are compiled


def warm_up(task: str, settings: Settings, turn=contextlib.nullcontext) -> None:
  """Builds the task's env and compiles (or loads) its batched programs at ``settings.batch``
  (what the first :func:`rollout` needs), tracing them as :func:`fisjax.sim.warm_up` does.

  Args:
    turn: a context manager (factory) held while the env is built and its programs trace and
      lower; XLA compiles them after it is released. The collection's worker threads take turns
      in task order through it, so that the traces (and the compilation cache's keys) are a
      one-worker run's while the compiles run in parallel.
  """
  key = (task, _env_settings(settings))
  if key in _WARM:
    with turn():
      return
  with turn():
    compiles = env_lib.trace_warm_up(_batched_env(*key), settings.batch)
  for compile_program in compiles:
    compile_program()
  _WARM.add(key)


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
