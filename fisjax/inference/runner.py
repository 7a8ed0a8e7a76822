"""Closed-loop control: System 2 refreshes a cached latent at a low rate, System 1 acts on it.

The schedule (paper section 3.3, "asynchronous frequency design"), counted in control steps
``t = 0, 1, 2, ...`` (one action out per step):

- System 1 runs on the newest observation at every step with temporal ensembling, or once per
  executed chunk (every ``execute`` steps, ``execute = H`` by default) in open-loop mode; in
  between, the chunk's next action is sent.
- System 2 runs on every ``n``-th System 1 call (``n = config.model.slow_fast_ratio``: the
  paper's 1:n ratio of the two systems' rates), so with ``H = 1`` or ensembling it runs when
  ``t % n == 0``. Its latent is cached and reused by the System 1 calls in between.
- Temporal ensembling (ACT, Zhao et al. 2023): the action for step ``t`` averages what each of
  the last ``H`` chunks predicted for ``t``, with weights ``exp(-m * i)``, ``i = 0`` for the
  OLDEST prediction (ACT's convention: older predictions weigh more for ``m > 0``, newer ones
  for ``m < 0``; ``m = 0`` is a plain mean). Averaging happens on the normalised actions (the
  un-normalisation is affine there); the gripper is binarised after it.

Two drivers share this logic:

- :class:`ControlLoop`: ``init`` / ``step`` pure functions of ``(params, state, obs)`` with the
  latent in the carry; System 2 and System 1 sit behind ``lax.cond`` on the step counters, so one
  ``jax.jit(loop.step)`` drives a whole batch of simulated robots (``fisjax/eval``).
- :class:`Runner`: a Python object for one real robot, ``reset(instruction)`` then
  ``act(obs) -> action [A]`` per control step. Synchronous: one device call a step, the schedule
  decided on the host's copy of the counters and each kind of step (refresh, System 1 on the
  cached latent, emit only) its own jitted ``ControlLoop.scheduled_step`` handed only the params
  leaves it reads (``PolicyFn.select_params``); or ``asynchronous=True`` (beyond the paper):
  System 2 runs in a background thread (on a second device when there is one), System 1 never
  waits for it but uses the newest latent that has finished; a latent older than
  ``max_staleness`` control steps is never used (``act`` blocks until a fresh enough one is
  ready).

The "policy" the loop drives is anything with :class:`~fisjax.inference.policy.PolicyFn`'s
pieces: ``model_obs(obs, rng)``, ``system2(params, model_obs, rng) -> aux``,
``system1(params, model_obs, aux, rng) -> [B, H, A]`` normalised,
``postprocess(actions, state)`` (``state``: the step's robot state, or None), ``check_obs(obs)``,
``tokenize(text)`` and a ``model_config`` (tests plug in stubs), and optionally
``refresh(params, model_obs, rng) -> (chunk, aux)``, both systems on one observation with the
encoders run once, which the synchronous loop then uses at refreshing steps.
"""

from __future__ import annotations

import threading
import time
import types
from collections.abc import Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from fisjax import spec


def placed_like(tree, params):
  """``tree`` committed to the one device that holds ``params``, if they are committed to one.

  ``jit`` compiles a program per placement of its arguments (a committed argument's device is
  part of the program) without tracing again, so the change goes unnoticed. A jitted control
  step returns its carry committed where the params are; a carry built without reading the
  params (:meth:`ControlLoop.init` reads only their shapes) is not. Unplaced, the step's first
  call (the fresh carry) and its second (its own output) compiled two programs, ~7.5 s each for
  the tiny policy on 2 CPU cores, and the first two control steps of a robot both waited.

  Params that are not committed, or are sharded over several devices (their step's outputs are
  placed by XLA), and traced values (inside ``jit``) leave ``tree`` as it is.
  """
  leaves = jax.tree.leaves(params)
  first = leaves[0] if leaves else None
  if (not isinstance(first, jax.Array) or isinstance(first, jax.core.Tracer)
      or not first.committed or len(first.sharding.device_set) != 1):
    return tree
  if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree)):
    return tree
  (device,) = first.sharding.device_set
  return jax.device_put(tree, jax.sharding.SingleDeviceSharding(device))


@flax.struct.dataclass
class LoopState:
  """The carry of :class:`ControlLoop` (a pytree; the batch axis ``B`` is inside the arrays).

  Attributes:
    aux: the cached System 2 output (``latent`` [B, T2, D], ...).
    latent_step: int32 [], the control step whose observation System 2 saw (-1: none yet).
    step: int32 [], control steps taken.
    s1_calls: int32 [], System 1 calls made.
    since_s1: int32 [], control steps since the last System 1 call.
    chunks: [B, H, H, A] float32 normalised; ``chunks[:, j]`` is the chunk of the ``j``-th most
      recent System 1 call (``j = 0`` the newest).
    num_chunks: int32 [], how many entries of ``chunks`` are filled (at most H).
    rng: the PRNG key of the next step.
    prev_action: [B, A] float32 normalised, the action sent at the step before
      (``PolicyFn.executed_action``; zeros before the first): the state the model reads with
      ``config.model.state_source="previous_action"``.
  """
  aux: Any
  latent_step: jax.Array
  step: jax.Array
  s1_calls: jax.Array
  since_s1: jax.Array
  chunks: jax.Array
  num_chunks: jax.Array
  rng: jax.Array
  prev_action: jax.Array


def ensemble_weights(num_chunks, horizon: int, m: float) -> jax.Array:
  """[H] weights of the chunks ``j = 0 .. H-1`` (newest first) for the current step.

  The ``num_chunks`` filled ones get ACT's ``exp(-m * i)`` with ``i = num_chunks - 1 - j`` (the
  oldest ``i = 0``), normalised to sum to 1; unfilled ones 0.
  """
  j = jnp.arange(horizon)
  i = (num_chunks - 1 - j).astype(jnp.float32)
  w = jnp.where(j < num_chunks, jnp.exp(-m * i), 0.0)
  return w / jnp.sum(w)


def ensembled_action(chunks: jax.Array, num_chunks, m: float) -> jax.Array:
  """[B, H, H, A] chunks (newest first) -> [B, A]: chunk ``j`` contributes its entry ``j`` (what
  it predicted for this step), weighted by :func:`ensemble_weights`."""
  h = chunks.shape[1]
  j = jnp.arange(h)
  current = chunks[:, j, j]  # [B, H, A]
  w = ensemble_weights(num_chunks, h, m)
  return jnp.einsum("j,bja->ba", w, current)


class ControlLoop:
  """The pure System 2 / System 1 schedule over a batch of robots (see the module docstring).

  ::

      loop = ControlLoop(policy_fn)
      state = loop.init(params, obs, rng)
      step = jax.jit(loop.step)
      state, action, info = step(params, state, obs)   # action [B, A] robot units

  Args:
    policy: a :class:`~fisjax.inference.policy.PolicyFn` (or a stub with its pieces).
    slow_fast_ratio: ``n``; default ``config.model.slow_fast_ratio``.
    temporal_ensemble: run System 1 every step and ensemble the chunks; default
      ``config.eval.temporal_ensemble`` if the policy's config has it, else False.
    ensemble_weight: ``m`` of the weights ``exp(-m * i)`` (ACT: 0.01).
    execute: open loop: actions of each chunk sent before System 1 runs again (1..H;
      default H).
  """

  def __init__(self, policy, *, slow_fast_ratio: int | None = None,
               temporal_ensemble: bool | None = None, ensemble_weight: float | None = None,
               execute: int | None = None):
    mc = policy.model_config
    full = getattr(policy, "config", None)
    ev = full.get("eval", None) if hasattr(full, "get") else None
    self.policy = policy
    self.horizon = int(mc.action_chunk)
    self.action_dim = int(mc.action_dim)
    self.n = int(mc.slow_fast_ratio if slow_fast_ratio is None else slow_fast_ratio)
    if temporal_ensemble is None:
      temporal_ensemble = bool(ev.get("temporal_ensemble", False)) if ev is not None else False
    if ensemble_weight is None:
      ensemble_weight = float(ev.get("ensemble_weight", 0.01)) if ev is not None else 0.01
    self.temporal_ensemble = bool(temporal_ensemble)
    self.m = float(ensemble_weight)
    self.execute = self.horizon if execute is None else int(execute)
    # The authors' RLBench evaluation: the state the model reads is the previous action sent.
    self.previous_action = spec.state_source(mc) == "previous_action"
    if self.n < 1:
      raise ValueError(f"slow_fast_ratio: expected an integer >= 1, got {self.n}")
    if not 1 <= self.execute <= self.horizon:
      raise ValueError(f"execute: expected 1 <= execute <= action_chunk={self.horizon}, got "
                       f"{self.execute}")

  # --- the carry --------------------------------------------------------------------------------

  def init(self, params, obs: Mapping[str, Any], rng: jax.Array) -> LoopState:
    """The carry before the first step; ``obs`` (batched) fixes the shapes only.

    Called outside ``jit`` with params committed to one device (``fisjax.load_policy``'s), the
    carry is committed there too (:func:`placed_like`): then ``jax.jit(loop.step)`` compiles
    once, not once for this carry and again for the committed one it returns. Inside ``jit``
    the caller places the result (``placed_like(loop.init(...), params)``).
    """
    return placed_like(self._init(params, obs, rng), params)

  def _init(self, params, obs, rng) -> LoopState:
    model_obs = jax.eval_shape(self.policy.model_obs, obs, rng)
    aux = jax.eval_shape(self.policy.system2, params, model_obs, rng)
    aux = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux)
    b = jax.tree.leaves(model_obs)[0].shape[0]
    zero = jnp.int32(0)
    return LoopState(aux=aux, latent_step=jnp.int32(-1), step=zero, s1_calls=zero,
                     since_s1=zero,
                     chunks=jnp.zeros((b, self.horizon, self.horizon, self.action_dim),
                                      jnp.float32),
                     num_chunks=zero, rng=rng,
                     prev_action=jnp.zeros((b, self.action_dim), jnp.float32))

  # --- the pieces the Python runner shares -----------------------------------------------------

  def needs_system1(self, state: LoopState):
    """Whether System 1 runs at this step (works on jnp scalars and on Python ints)."""
    if self.temporal_ensemble:
      return state.step >= 0  # always (and the same type as the other branch)
    return (state.num_chunks == 0) | (state.since_s1 >= self.execute)

  def needs_system2(self, state: LoopState):
    """Whether this System 1 call refreshes the latent first."""
    return state.s1_calls % self.n == 0

  def with_chunk(self, state: LoopState, chunk: jax.Array, aux, latent_step) -> LoopState:
    """The carry after a System 1 call that produced ``chunk`` [B, H, A] from ``aux``."""
    chunks = jnp.concatenate([chunk[:, None].astype(jnp.float32), state.chunks[:, :-1]], axis=1)
    return state.replace(aux=aux, latent_step=jnp.asarray(latent_step, jnp.int32),
                         s1_calls=state.s1_calls + 1, since_s1=jnp.int32(0), chunks=chunks,
                         num_chunks=jnp.minimum(state.num_chunks + 1, self.horizon))

  def emit(self, state: LoopState, robot_state=None) -> tuple[LoopState, jax.Array]:
    """The action of this step ([B, A] robot units) and the carry of the next step.

    ``robot_state`` [B, S] (robot units, this step's observation) turns absolute targets into
    offsets (``config.model.action_translation="absolute"``): each step's from the state it is
    executed in, so a chunk executed open loop is still corrected by where the arm really is."""
    if self.temporal_ensemble:
      action = ensembled_action(state.chunks, state.num_chunks, self.m)
    else:
      action = jax.lax.dynamic_index_in_dim(state.chunks[:, 0], state.since_s1, axis=1,
                                            keepdims=False)
    prev = self.policy.executed_action(action) if self.previous_action else state.prev_action
    action = self.policy.postprocess(action, robot_state)
    return state.replace(step=state.step + 1, since_s1=state.since_s1 + 1,
                         prev_action=prev.astype(jnp.float32)), action

  def with_previous_action(self, obs: Mapping[str, Any], state: LoopState):
    """``obs`` with ``previous_action`` from the carry when the model reads it as its state."""
    return {**obs, "previous_action": state.prev_action} if self.previous_action else obs

  # --- one control step -------------------------------------------------------------------------

  def step(self, params, state: LoopState, obs: Mapping[str, Any]):
    """One control step for the whole batch.

    Returns:
      ``(state, action [B, A] robot units, info)`` with ``info`` = ``{"system1", "system2"}``
      (bool: which ran at this step) and ``"latent_age"`` (int32: control steps between the
      observation System 2 saw and this step's).
    """
    return self._step(params, state, obs, None, None)

  def scheduled_step(self, params, state: LoopState, obs: Mapping[str, Any], system1: bool,
                     system2: bool):
    """:meth:`step` with the schedule decided by the caller (static Python bools, as
    :meth:`needs_system1` / :meth:`needs_system2` give on the host's counters): the program
    holds only the passes that run, so it reads only their params (``params`` may be just
    those: ``PolicyFn.select_params``); the same keys, hence the same actions, as :meth:`step`.
    """
    return self._step(params, state, obs, bool(system1), bool(system1) and bool(system2))

  def _step(self, params, state, obs, run1, run2):
    """:meth:`step`; ``run1`` / ``run2`` None: the schedule from the carry (``lax.cond``)."""
    rng, k_obs, k2, k1 = jax.random.split(state.rng, 4)
    state = state.replace(rng=rng)
    model_obs = self.policy.model_obs(self.with_previous_action(obs, state), k_obs)

    def run_system1(state):
      both = getattr(self.policy, "refresh", None)

      def refresh():
        if both is not None:  # the encoders run once for both systems
          chunk, aux = both(params, model_obs, k1)
          return chunk, aux, state.step
        aux = self.policy.system2(params, model_obs, k2)
        return self.policy.system1(params, model_obs, aux, k1), aux, state.step

      def keep():
        return self.policy.system1(params, model_obs, state.aux, k1), state.aux, state.latent_step

      if run2 is None:
        ran2 = self.needs_system2(state)
        chunk, aux, latent_step = jax.lax.cond(ran2, refresh, keep)
      else:
        ran2 = jnp.bool_(run2)
        chunk, aux, latent_step = refresh() if run2 else keep()
      return self.with_chunk(state, chunk, aux, latent_step), ran2

    if run1 is None:
      ran1 = jnp.asarray(self.needs_system1(state))
      state, ran2 = jax.lax.cond(ran1, run_system1, lambda s: (s, jnp.bool_(False)), state)
    elif run1:
      ran1, (state, ran2) = jnp.bool_(True), run_system1(state)
    else:
      ran1, ran2 = jnp.bool_(False), jnp.bool_(False)
    age = state.step - state.latent_step
    state, action = self.emit(state, obs.get("state"))
    return state, action, {"system1": ran1, "system2": ran2, "latent_age": age}


# ------------------------------------------------------------------------------------------------
# One real robot.


def stack_leaves(leaves) -> tuple[tuple[jax.Array, ...], tuple[tuple[int, int | None], ...]]:
  """``leaves`` grouped by shape and dtype, each group of two or more stacked into one buffer:
  ``(buffers, index)`` with ``leaves[j] == buffers[g][i]`` for ``(g, i) = index[j]`` (``i``
  None: a leaf alone in its group, passed as it is). fis7b's 1,199 refresh leaves become 44
  buffers at full width (a call's host cost is ~1 µs per buffer); the stacked copies take the
  leaves' memory a second time. Abstract leaves (``jax.ShapeDtypeStruct``) give abstract
  buffers, so that a runner's programs can be lowered and compiled from shapes alone."""
  groups: dict = {}
  for j, x in enumerate(leaves):
    groups.setdefault((tuple(x.shape), jnp.dtype(x.dtype)), []).append(j)
  buffers, index = [], [None] * len(leaves)
  for members in groups.values():
    g = len(buffers)
    if len(members) == 1:
      buffers.append(leaves[members[0]])
      index[members[0]] = (g, None)
      continue
    group = [leaves[j] for j in members]
    abstract = isinstance(group[0], jax.ShapeDtypeStruct)
    buffers.append(jax.eval_shape(jnp.stack, group) if abstract else jnp.stack(group))
    for i, j in enumerate(members):
      index[j] = (g, i)
  return tuple(buffers), tuple(index)


def _matrix_stack(buffer) -> bool:
  """Whether a stacked buffer holds matrices (read at offsets), not vectors."""
  return buffer.ndim >= 3


def stack_offsets(buffers, index) -> tuple[jax.Array, ...]:
  """int32 scalars ``0 .. K-1``, one per position a stacked matrix is read at (K: the largest
  matrix group), for :func:`unstack_leaves`'s ``offsets``."""
  k = max((i + 1 for g, i in index if i is not None and _matrix_stack(buffers[g])), default=0)
  return tuple(jnp.asarray(i, jnp.int32) for i in range(k))


def unstack_leaves(buffers, index, offsets=None) -> list:
  """The leaves of :func:`stack_leaves`, back out of ``buffers`` (traced). Static slices, or,
  with ``offsets`` (:func:`stack_offsets`, passed as arguments), the matrices at those runtime
  offsets: a static offset makes every layer's slice-and-matmul a kernel of its own, which the
  compiler builds (and on a GPU autotunes) once per layer instead of once per shape
  (docs/benchmarks.md, "Dispatch"); vectors keep static slices (no matmul reads them)."""
  def leaf(g, i):
    if i is None:
      return buffers[g]
    if offsets is not None and _matrix_stack(buffers[g]):
      return jax.lax.dynamic_index_in_dim(buffers[g], offsets[i], keepdims=False)
    return buffers[g][i]
  return [leaf(g, i) for g, i in index]


def _select(policy, params, system: str):
  """``policy.select_params(params, system)``: the subtree that pass reads (a stub policy
  without the method: the whole tree)."""
  select = getattr(policy, "select_params", None)
  return params if select is None else select(params, system)


class _System2Worker:
  """Runs System 2 in a background thread on the newest requested observation.

  ``submit(model_obs, step)`` leaves a request (replacing one not yet started: only the newest
  observation matters); ``newest(min_step)`` returns the newest finished ``(aux, step)`` whose
  step is at least ``min_step``, blocking until there is one.
  """

  def __init__(self, fn, params, device=None):
    self._fn, self._params, self._device = fn, params, device
    self._cond = threading.Condition()
    self._request = None
    self._result = None
    self._error: BaseException | None = None
    self._closed = False
    self.calls = 0
    self.steps_seen: list[int] = []
    self._thread = threading.Thread(target=self._loop, name="fisjax-system2", daemon=True)
    self._thread.start()

  def _loop(self):
    while True:
      with self._cond:
        while self._request is None and not self._closed:
          self._cond.wait()
        if self._closed:
          return
        (model_obs, rng), step = self._request
        self._request = None
      try:
        if self._device is not None:
          model_obs = jax.device_put(model_obs, self._device)
          rng = jax.device_put(rng, self._device)
        aux = jax.block_until_ready(self._fn(self._params, model_obs, rng))
      except BaseException as e:
        with self._cond:
          self._error = e
          self._cond.notify_all()
        return
      with self._cond:
        self.calls += 1
        self.steps_seen.append(step)
        if self._result is None or step > self._result[1]:
          self._result = (aux, step)
        self._cond.notify_all()

  def submit(self, model_obs, rng, step: int) -> None:
    with self._cond:
      self._request = ((model_obs, rng), step)
      self._cond.notify_all()

  def newest(self, min_step: int, timeout: float | None = None):
    """``(aux, step, waited)``: the newest finished latent with ``step >= min_step``."""
    waited = False
    deadline = None if timeout is None else time.monotonic() + timeout
    with self._cond:
      while self._error is None and (self._result is None or self._result[1] < min_step):
        waited = True
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and left <= 0:
          raise TimeoutError(f"System 2 gave no latent of step >= {min_step} in {timeout} s")
        self._cond.wait(left)
      if self._error is not None:
        raise RuntimeError(f"System 2 failed in the background thread: {self._error!r}") \
            from self._error
      aux, step = self._result
    return aux, step, waited

  def close(self):
    with self._cond:
      self._closed = True
      self._cond.notify_all()
    self._thread.join(timeout=60)


class Runner:
  """Closed-loop control of one robot: ``reset(instruction)``, then ``act(obs)`` every step.

  ::

      runner = Runner(policy_fn, params, asynchronous=True)
      runner.reset("close the box")
      while True:
        action = runner.act(obs)      # [A] robot units (numpy); obs without the tokens

  Args:
    policy: a :class:`~fisjax.inference.policy.PolicyFn`.
    params: its params.
    asynchronous: System 2 in a background thread (see the module docstring); False runs the
      jitted :class:`ControlLoop` step.
    max_staleness: async only: the oldest latent System 1 may use, in control steps between the
      observation System 2 saw and the current one. Default: one refresh period more than the
      synchronous schedule's own lag, ``(2n - 1) * e`` (``e`` = ``execute``, or 1 with temporal
      ensembling); at least ``(n - 1) * e``.
    system2_device: async only: where System 2 runs; default the second local device if there
      is one, else the same device as System 1.
    rng: PRNG key (default ``PRNGKey(0)``).
    stack_params: fast path only: False (default), a buffer per leaf; True (or ``"static"``),
      the programs read their params out of a few stacked buffers (:func:`stack_leaves`, made
      once here), so a call passes 44 buffers for fis7b, not ~1,200; ``"offsets"``, the same
      with the stacked matrices read at int32 offsets passed as arguments (~180 buffers for
      fis7b), so that every layer's read compiles as one kernel. Costs the params' memory a
      second time; on XLA:CPU each slice of a stack is copied before its matmul
      (docs/benchmarks.md, "Dispatch"), so there it saves no time; on a GPU static slices are
      read in place, but fis7b's static-slice programs compile 3.4x longer, and with offsets
      XLA copies the weights out (7.8 GiB temp), so fis7b runs 1.33x slower (52.6 / 70.2 Hz).
    fast_path: synchronous only: one device call per control step with the schedule decided on
      the host's counters (the same as the carry's), a program per kind of step (refresh,
      System 1 on the cached latent, emit only) compiled at the first ``act``, each handed
      only the params leaves it reads (``PolicyFn.select_params``, flattened once) and the
      observation without its batch axis; only the action is read back. False: the jitted
      :meth:`ControlLoop.step` over the whole params tree (``lax.cond`` schedule, read back
      for the log), the path before it; the same actions (tests/test_runner_fast.py).
    **loop_options: ``slow_fast_ratio``, ``temporal_ensemble``, ``ensemble_weight``,
      ``execute`` of :class:`ControlLoop`.

  Attributes:
    log: per ``act`` call a dict ``step``, ``system1`` (ran), ``latent_step`` (the step of the
      observation whose latent System 1 used), ``waited`` (async: blocked for System 2), ``dt``
      (seconds in ``act``).
  """

  def __init__(self, policy, params, *, asynchronous: bool = False,
               max_staleness: int | None = None, system2_device=None,
               rng: jax.Array | None = None, fast_path: bool = True,
               stack_params: bool = False, **loop_options):
    self.policy, self.params = policy, params
    self.loop = ControlLoop(policy, **loop_options)
    self.asynchronous = bool(asynchronous)
    n, ex = self.loop.n, (1 if self.loop.temporal_ensemble else self.loop.execute)
    lag = (n - 1) * ex  # the oldest latent the synchronous schedule uses
    self.max_staleness = lag + n * ex if max_staleness is None else int(max_staleness)
    if self.max_staleness < lag:
      raise ValueError(f"max_staleness: expected at least {lag} control steps (System 2 runs "
                       f"every {n * ex} steps, System 1 every {ex}), got {self.max_staleness}")
    self._rng0 = jax.random.PRNGKey(0) if rng is None else rng
    self._step_fn = jax.jit(self.loop.step)
    self._s1_fn = jax.jit(self._system1_step)
    self._emit_fn = jax.jit(self.loop.emit)
    self._obs_fn = jax.jit(self._prepare)
    self.fast_path = bool(fast_path) and not self.asynchronous
    modes = {False: None, True: "static", "static": "static", "offsets": "offsets"}
    if not isinstance(stack_params, (bool, str)) or stack_params not in modes:
      raise ValueError(f"stack_params: expected False, True, 'static' or 'offsets', got "
                       f"{stack_params!r}")
    # None, "static" or "offsets" (see the docstring).
    self.stack_params = modes[stack_params] if self.fast_path else None
    # kind of step -> (jitted program, the params leaves it reads); see _fast_programs.
    self._programs = self._fast_programs(policy, params) if self.fast_path else {}
    self._worker = None
    if self.asynchronous:
      if system2_device is None:
        devices = jax.local_devices()
        system2_device = devices[1] if len(devices) > 1 else None
      s2_params = _select(policy, params, "system2")  # the leaves System 2 reads
      if system2_device is not None:
        s2_params = jax.device_put(s2_params, system2_device)
      self._s1_params = _select(policy, params, "system1")
      self._worker = _System2Worker(jax.jit(policy.system2), s2_params, system2_device)
    self._prompt = None
    self.log: list[dict] = []

  # --- jitted pieces ----------------------------------------------------------------------------

  def _prepare(self, obs, rng):
    rng, k_obs, k2, k1 = jax.random.split(rng, 4)
    return self.policy.model_obs(obs, k_obs), rng, k2, k1

  def _fast_programs(self, policy, params) -> dict:
    """``{kind: (jax.jit(program), leaves)}`` for the step kinds the schedule reaches:
    ``"refresh"`` (both systems), ``"system1"`` (on the cached latent, when ``n > 1``) and
    ``"emit"`` (the chunk's next action, open loop with ``execute > 1``). ``program(leaves,
    state, obs, prompt)`` takes the selected params as one flat tuple (the tree is flattened
    here, once), one robot's observation without its prompt and the prompt (placed once per
    episode), and returns ``(state, action [A])``; the state is donated, so its buffers are
    reused, not copied, every step. With ``stack_params`` every kind is handed the same few
    buffers (:func:`stack_leaves` over the union of the kinds' leaves) and slices its own
    leaves out of them."""
    loop = self.loop
    kinds = {"refresh": (True, True, "refresh")}
    if loop.n > 1:
      kinds["system1"] = (True, False, "system1")
    if not loop.temporal_ensemble and loop.execute > 1:
      kinds["emit"] = (False, False, None)
    flat = {}
    for kind, (_, _, system) in kinds.items():
      sub = None if system is None else _select(policy, params, system)
      flat[kind] = jax.tree_util.tree_flatten(sub)
    if self.stack_params:  # the kinds share leaves (System 1's are refresh's): each stacked once
      union = {id(x): x for leaves, _ in flat.values() for x in leaves}
      position = {key: j for j, key in enumerate(union)}
      buffers, index = stack_leaves(list(union.values()))
      offsets = None if self.stack_params == "static" else placed_like(
          stack_offsets(buffers, index), buffers)
      shared = (buffers, offsets)  # one tuple, handed to every kind that reads params
    out = {}
    for kind, (run1, run2, _) in kinds.items():
      leaves, treedef = flat[kind]
      stacked = self.stack_params is not None and bool(leaves)  # emit reads no params
      where = tuple(index[position[id(x)]] for x in leaves) if stacked else None

      def program(args, state, obs, prompt, treedef=treedef, where=where, run1=run1,
                  run2=run2):
        leaves = args if where is None else unstack_leaves(args[0], where, args[1])
        batched = jax.tree.map(lambda a: jnp.asarray(a)[None], {**obs, **prompt})
        state, action, _ = loop.scheduled_step(jax.tree_util.tree_unflatten(treedef, leaves),
                                               state, batched, run1, run2)
        return state, action[0]

      program.__name__ = f"control_step_{kind}"
      # The carry donated: not copied from input to output every step (0.09 ms of host time
      # for its 10 leaves on the CPU, docs/benchmarks.md "Dispatch"; a copy kernel each on a GPU).
      out[kind] = (jax.jit(program, donate_argnums=1), shared if stacked else tuple(leaves))
    return out

  def _system1_step(self, params, state, model_obs, aux, latent_step, k1, robot_state):
    chunk = self.policy.system1(params, model_obs, aux, k1)
    return self.loop.emit(self.loop.with_chunk(state, chunk, aux, latent_step), robot_state)

  # --- the API ----------------------------------------------------------------------------------

  def reset(self, instruction: str) -> None:
    """A new episode with ``instruction``: the cached latent and chunks are dropped."""
    self._prompt = self.policy.tokenize(instruction)
    # The fast path's programs take the prompt placed where the params are, once an episode.
    self._prompt_placed = placed_like(jax.device_put(self._prompt), self.params)
    self._state = None
    self._host = {"step": 0, "s1_calls": 0, "since_s1": 0, "num_chunks": 0, "latent_step": -1}
    self.log = []

  def act(self, obs: Mapping[str, Any]) -> np.ndarray:
    """The action [A] (robot units) for this control step's observation.

    ``obs`` is one robot's observation without a batch axis (the policy's format, without the
    tokens: the instruction of :meth:`reset` is added). It is validated first: a bad one raises
    ``ValueError`` and no action is returned.
    """
    if self._prompt is None:
      raise RuntimeError("Runner.act before Runner.reset(instruction)")
    t0 = time.perf_counter()
    obs = {**obs, **self._prompt}
    if self.policy.check_obs(obs):
      raise ValueError("Runner.act: expected one robot's observation without a batch axis")
    step = self._host["step"]
    entry = {"step": step, "system1": False, "latent_step": None, "waited": False}
    if self.fast_path:
      action = self._act_fast({k: v for k, v in obs.items() if k not in self._prompt}, entry)
      entry["dt"] = time.perf_counter() - t0
      self.log.append(entry)
      self._host["step"] += 1
      return action
    batched = jax.tree.map(lambda x: np.asarray(x)[None], dict(obs))
    if self._state is None:
      self._state = self.loop.init(self.params, batched, self._rng0)
    if not self.asynchronous:
      self._state, action, info = self._step_fn(self.params, self._state, batched)
      entry["system1"] = bool(info["system1"])
      entry["latent_step"] = step - int(info["latent_age"])
    else:
      action = self._act_async(batched, entry)
    action = np.asarray(action[0])
    entry["dt"] = time.perf_counter() - t0
    self.log.append(entry)
    self._host["step"] += 1
    return action

  def _act_fast(self, obs, entry) -> np.ndarray:
    """One device call: the program of this step's kind (the schedule on the host's counters,
    as :meth:`ControlLoop.needs_system1` / ``needs_system2`` read the carry's)."""
    h = self._host
    counters = types.SimpleNamespace(**h)
    run1 = bool(self.loop.needs_system1(counters))
    run2 = run1 and bool(self.loop.needs_system2(counters))
    prompt = self._prompt_placed
    if self._state is None:
      batched = jax.tree.map(lambda x: np.asarray(x)[None], {**obs, **self._prompt})
      # Fresh buffers: the programs donate the carry, and init's share a zero (and the rng0).
      self._state = jax.tree.map(jnp.copy, self.loop.init(self.params, batched, self._rng0))
      for program, leaves in self._programs.values():  # every kind now: no compile mid-episode
        program.lower(leaves, self._state, obs, prompt).compile()
    program, leaves = self._programs["refresh" if run2 else "system1" if run1 else "emit"]
    self._state, action = program(leaves, self._state, obs, prompt)
    if run1:
      h["s1_calls"] += 1
      h["since_s1"] = 0
      h["num_chunks"] = min(h["num_chunks"] + 1, self.loop.horizon)
      if run2:
        h["latent_step"] = h["step"]
    h["since_s1"] += 1
    entry.update(system1=run1, latent_step=h["latent_step"])
    return np.asarray(action)

  def _act_async(self, batched, entry):
    h = self._host
    run1 = (self.loop.temporal_ensemble or h["num_chunks"] == 0
            or h["since_s1"] >= self.loop.execute)
    if not run1:
      self._state, action = self._emit_fn(self._state, batched.get("state"))
      h["since_s1"] += 1
      return action
    model_obs, rng, k2, k1 = self._obs_fn(self.loop.with_previous_action(batched, self._state),
                                          self._state.rng)
    self._state = self._state.replace(rng=rng)
    if h["s1_calls"] % self.loop.n == 0:
      self._worker.submit(model_obs, k2, h["step"])
    aux, latent_step, waited = self._worker.newest(h["step"] - self.max_staleness)
    if self._worker._device is not None:
      aux = jax.device_put(aux, jax.local_devices()[0])
    self._state, action = self._s1_fn(self._s1_params, self._state, model_obs, aux, latent_step, k1,
                                      batched.get("state"))
    h["s1_calls"] += 1
    h["since_s1"] = 1
    h["num_chunks"] = min(h["num_chunks"] + 1, self.loop.horizon)
    entry.update(system1=True, latent_step=int(latent_step), waited=waited)
    return action

  @property
  def system2_calls(self) -> int:
    """System 2 calls so far (async: finished in the background thread)."""
    if self._worker is not None:
      return self._worker.calls
    return sum(1 for e in self.log if e["system1"] and e["latent_step"] == e["step"])

  def close(self) -> None:
    """Stops the background thread (async)."""
    if self._worker is not None:
      self._worker.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
