"""Batched closed-loop rollouts in the MJX suite.

Per task, ``jax.jit(jax.vmap(env.reset))`` and ``jax.jit(jax.vmap(env.step))`` compile once, and
the policy's control step (:class:`PolicyController`, the
:class:`~fisjax.inference.runner.ControlLoop` step) compiles once for the whole evaluation: every
task gives the policy the same shapes. A Python loop alternates the two for at most the task's
horizon of decisions and stops as soon as every episode of the batch is done. We do not scan
the episode inside one program: that would put the policy into every task's program and compile
it once per task (docs/benchmarks.md, "Inference", has the measurement).

Success is the sim's own predicate: an episode succeeded if ``state.metrics["success"]`` is 1 in
its final state (an episode that succeeds is done and frozen by the env, so the flag stays set;
one that reaches the horizon first is done with the flag 0).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
import zlib
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from fisjax import sim
from fisjax.inference.policy import from_sim_obs
from fisjax.inference.runner import ControlLoop, placed_like
from fisjax.sim import tasks as tasks_lib
from fisjax.sim.env import CountingJit, batched, hold_action  # noqa: F401  (re-exported)


def _timed(fn, counter, *args):
  """(outputs, seconds, whether the call traced/compiled) of a blocking call; ``counter`` has
  the ``traces`` count (or None: unknown)."""
  before = getattr(counter, "traces", None)
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  dt = time.perf_counter() - t0
  return out, dt, (before is not None and counter.traces > before)


@dataclasses.dataclass
class TaskResult:
  """One task's rollouts.

  Attributes:
    task: the task name.
    success: [seeds, episodes] bool, the sim's success flag at the end of each episode.
    length: [seeds, episodes] int, decisions until the episode was done (success or horizon).
    policy_time, policy_calls: seconds in, and number of, the controller's batched steps that did
      not compile (each step serves every episode of the batch).
    env_time, env_calls: the same for ``env.step``.
    env_step_times: the seconds of each of those ``env.step`` calls, in order (where the env's
      time goes: a silent recompile shows as a step many times slower than the rest).
    compile_time: seconds of the calls that compiled (reset, step, the controller).
    frames: per recorded episode, uint8 [T, H, W, 3] (the first seed's first episodes).
    frame_success, instructions: per recorded episode.
  """
  task: str
  success: np.ndarray
  length: np.ndarray
  policy_time: float = 0.0
  policy_calls: int = 0
  env_time: float = 0.0
  env_calls: int = 0
  env_step_times: list = dataclasses.field(default_factory=list)
  compile_time: float = 0.0
  frames: list = dataclasses.field(default_factory=list)
  frame_success: list = dataclasses.field(default_factory=list)
  instructions: list = dataclasses.field(default_factory=list)


def make_env(task: str, config):
  """The task's env from ``config.sim`` (mode, image size, domain), the model's cameras and its
  point clouds' workspace box (``model.pointcloud.bounds``)."""
  s, d = config.sim, config.sim.domain
  if int(s.image_size) != int(config.model.image_size):
    raise ValueError(f"config.sim.image_size={s.image_size} differs from the model's "
                     f"model.image_size={config.model.image_size}: the policy takes images of "
                     "the size it was trained on")
  cameras = tuple(config.model.cameras) if _needs_cameras(config.model) else ()
  privileged = bool(config.model.get("privileged_state", False))
  if privileged and int(config.model.state_dim) != sim.state_dim(privileged):
    raise ValueError(f"config.model.privileged_state: expected model.state_dim = 7 + "
                     f"{sim.PRIVILEGED_DIM} (the robot's state and the task bodies' poses), got "
                     f"{config.model.state_dim}")
  return sim.make(task, mode=s.mode, image_size=int(s.image_size),
                  num_points=int(config.model.pointcloud.num_points),
                  point_bounds=config.model.pointcloud.get("bounds", None), cameras=cameras,
                  colours=bool(d.colours), lighting=bool(d.lighting),
                  distractors=int(d.distractors), privileged_state=privileged)


def _needs_cameras(model_config) -> bool:
  inputs = set(model_config.system1_inputs) | set(model_config.system2_inputs)
  return bool(inputs & {"image", "point_cloud"})


class PolicyController:
  """Drives a batch of envs with a policy through the :class:`ControlLoop` (one compile for
  every task of an evaluation).

  Args:
    policy: a :class:`~fisjax.inference.policy.PolicyFn`.
    params: its params.
    trace_lock: a lock held during the control step's first calls (its trace and compile).
    **loop_options: :class:`ControlLoop` options.
  """

  #: One instance may roll out several tasks at once (evaluate's workers): the carry is each
  #: rollout's own and the jitted control step a pure function.
  thread_safe = True

  def __init__(self, policy, params, trace_lock=None, **loop_options):
    self.policy, self.params = policy, params
    # Held while the control step traces (its first calls), so that no env program traces in
    # another thread at the same time (see fisjax.sim.warm_up).
    self._trace_lock = trace_lock
    self.loop = ControlLoop(policy, **loop_options)

    def init(params, sim_obs, prompt, rng, cameras):
      return self.loop.init(params, from_sim_obs(sim_obs, prompt, cameras), rng)

    def step(params, carry, sim_obs, prompt, cameras):
      carry, action, _ = self.loop.step(params, carry, from_sim_obs(sim_obs, prompt, cameras))
      return carry, action

    self._init = jax.jit(init, static_argnums=4)
    self.step_fn = CountingJit(step, static_argnums=4)

  def init(self, env, state, prompt, rng):
    with self._tracing():
      carry = self._init(self.params, state.obs, prompt, rng, tuple(env.camera_names))
    # Committed where the step's outputs will be: one compiled control step, not two.
    return placed_like(carry, self.params)

  def act(self, env, carry, state, prompt):
    with self._tracing():
      return self.step_fn(self.params, carry, state.obs, prompt, tuple(env.camera_names))

  def _tracing(self):
    if self._trace_lock is None or self.step_fn.traces > 0:
      return contextlib.nullcontext()
    return self._trace_lock

  @property
  def traces(self) -> int:
    """Times the control step was traced (each trace is a compile)."""
    return self.step_fn.traces


def _seed_keys(seed: int, seed_index: int, task: str) -> jax.Array:
  """(env key, policy key) of seed ``seed_index`` of ``task``."""
  # The task's place in the suite's fixed list, not in the requested one: a task's episodes are
  # the same whether it is evaluated alone (``--tasks close_fridge``) or beside the others. An
  # env from outside the suite gets a fixed number from its name.
  task_id = (tasks_lib.TASKS.index(task) if task in tasks_lib.TASKS
             else zlib.crc32(task.encode()) & 0x7FFFFFFF)
  key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), seed_index), task_id)
  return jax.random.split(key)


def reset_keys(seed: int, seed_index: int, task: str, episodes: int) -> jax.Array:
  """[episodes] raw keys of ``env.reset`` for seed ``seed_index`` of ``task`` under base seed
  ``seed``: what :func:`rollout_task` resets from, whichever other tasks are evaluated."""
  return jax.random.split(_seed_keys(seed, seed_index, task)[0], episodes)


def rollout_task(env, controller, *, episodes: int, seeds: int, seed: int = 0,
                 record: int = 0, reset=None, step=None,
                 on_step: Callable[[], Any] | None = None,
                 on_seed: Callable[[int, np.ndarray], Any] | None = None) -> TaskResult:
  """``seeds`` batches of ``episodes`` vmapped episodes of ``env`` under ``controller``.

  Args:
    env: a ``fisjax.sim`` env.
    controller: ``init(env, state, prompt, rng) -> carry`` and
      ``act(env, carry, state, prompt) -> (carry, action [B, A])``; e.g. :class:`PolicyController`
      (tests drive the scripted expert through the same loop).
    seed: seed ``s`` resets from ``fold_in(fold_in(PRNGKey(seed), s), i)``, ``i`` the task's
      index in ``fisjax.sim.tasks.TASKS`` (:func:`reset_keys`).
    record: episodes of the first seed whose frames are kept (for GIFs; needs a camera).
    reset, step: ``jax.jit(jax.vmap(env.reset/step))`` to reuse (default: ``sim.batched(env)``'s,
      compiled here).
    on_step: called after every control step (progress bars).
    on_seed: called after each seed with ``(seed, success [episodes])``.
  """
  if reset is None or step is None:
    fns = batched(env)
    reset, step = reset or fns.reset, step or fns.step
  policy = getattr(controller, "policy", None)
  instructions = tuple(env.task.instructions)
  prompts = policy.tokenize(list(instructions)) if policy is not None else None
  record = record if "image" in _obs_keys(env) else 0
  result = TaskResult(task=env.task.name, success=np.zeros((seeds, episodes), bool),
                      length=np.full((seeds, episodes), env.horizon, np.int32))
  first = {"reset": True, "step": True, "act": True}

  def timed(name, fn, *args):
    counter = controller if name == "act" else fn
    out, dt, compiled = _timed(fn, counter, *args)
    # Functions without a trace count: their first call in this task compiled.
    compiled = compiled or (getattr(counter, "traces", None) is None and first.get(name, False))
    first[name] = False
    if compiled:
      result.compile_time += dt
    elif name == "act":
      result.policy_time += dt
      result.policy_calls += 1
    elif name == "step":
      result.env_time += dt
      result.env_calls += 1
      result.env_step_times.append(dt)
    return out

  for s in range(seeds):
    k_policy = _seed_keys(seed, s, env.task.name)[1]
    state = timed("reset", reset, reset_keys(seed, s, env.task.name, episodes))
    which = np.asarray(state.info["instruction"])
    prompt = None if prompts is None else {k: v[which] for k, v in prompts.items()}
    carry = controller.init(env, state, prompt, k_policy)
    frames = [np.asarray(state.obs["image"][:record])] if (s == 0 and record) else None
    length = result.length[s]
    for t in range(env.horizon):
      carry, action = timed("act", controller.act, env, carry, state, prompt)
      # On the host, so that the env step gets an *uncommitted* action, as in the collection and
      # sim.warm_up: a restored policy's params are committed to a device, so are its outputs,
      # and jit compiles a separate program for a committed argument (its sharding becomes part
      # of the program) without tracing again. That was two silent compiles of every task's
      # step, ~40 s each, in every evaluation (docs/benchmarks.md, "Evaluation").
      state = timed("step", step, state, np.asarray(action))
      done = np.asarray(state.done) > 0
      length[done & (length > t + 1)] = t + 1
      if frames is not None:
        frames.append(np.asarray(state.obs["image"][:record]))
      if on_step is not None:
        on_step()
      if done.all():
        break
    result.success[s] = np.asarray(state.metrics["success"]) > 0
    if frames is not None:
      result.frames = list(np.stack(frames, axis=1))
      result.frame_success = [bool(x) for x in result.success[s][:record]]
      result.instructions = [instructions[i] for i in which[:record]]
    if on_seed is not None:
      on_seed(s, result.success[s])
  return result


def _obs_keys(env) -> set:
  return {"image"} if getattr(env, "cameras", ()) else set()


class ScriptedController:
  """Actions from a (jitted) function of the batched env state (tests, scripted baselines)::

      expert = jax.jit(jax.vmap(env.expert))
      ScriptedController(lambda env, state: expert(state)[0])
  """

  policy = None
  traces = None  # unknown: the first call of each task counts as compiling
  thread_safe = True  # a function of the state alone

  def __init__(self, fn: Callable):
    self._fn = fn

  def init(self, env, state, prompt, rng):
    del env, state, prompt, rng
    return ()

  def act(self, env, carry, state, prompt):
    del prompt
    return carry, self._fn(env, state)
