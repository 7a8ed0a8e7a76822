"""The System 2 / System 1 schedule: calls per n steps, latent staleness, chunks, ensembling.

A stub policy stands in for the model: its observation carries the control step it was taken
at, System 2's "latent" is the step of the observation it saw, and System 1's chunk records the
latent it was given, the observation it saw and the entry index. The emitted actions then say
exactly which latent and which observation produced them.
"""

from __future__ import annotations

import threading
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from jax.experimental import io_callback

from fisjax.actions import to_relative
from fisjax.inference.runner import ControlLoop, Runner, ensemble_weights, ensembled_action

A = 3  # action dims of the stub: (latent's obs step, obs step, chunk entry)


class StubPolicy:
  """The policy interface of the runner with a recorded, optionally slow, System 2."""

  def __init__(self, horizon: int, ratio: int, s2_delay: float = 0.0, host_s2: bool = False):
    self.model_config = ml_collections.ConfigDict(
        dict(action_chunk=horizon, action_dim=A, slow_fast_ratio=ratio))
    self.config = ml_collections.ConfigDict({"model": self.model_config})
    self.s2_steps: list[int] = []  # obs step of every System 2 call, in call order
    self.s2_delay = s2_delay
    self.lock = threading.Lock()

  def tokenize(self, instruction):
    del instruction
    return {}

  def check_obs(self, obs):
    if not np.all(np.isfinite(np.asarray(obs["step"]))):
      raise ValueError("obs['step']: non-finite")
    return np.ndim(obs["step"]) == 1

  def model_obs(self, obs, rng):
    del rng
    return {"step": jnp.asarray(obs["step"], jnp.float32)}

  def _record(self, step):
    if self.s2_delay:
      time.sleep(self.s2_delay)  # a deliberately slow System 2 (the threaded test)
    with self.lock:
      self.s2_steps.append(int(np.asarray(step)[0]))
    return np.asarray(step, np.float32)

  def system2(self, params, model_obs, rng):
    del params, rng
    latent = io_callback(self._record, jax.ShapeDtypeStruct(model_obs["step"].shape, jnp.float32),
                         model_obs["step"])
    return {"latent": latent}

  def system1(self, params, model_obs, aux, rng):
    del params, rng
    b = model_obs["step"].shape[0]
    h = self.model_config.action_chunk
    entry = jnp.broadcast_to(jnp.arange(h, dtype=jnp.float32), (b, h))
    latent = jnp.broadcast_to(aux["latent"][:, None], (b, h))
    seen = jnp.broadcast_to(model_obs["step"][:, None], (b, h))
    return jnp.stack([latent, seen, entry], axis=-1)

  def postprocess(self, actions, state=None):
    return actions


def _obs(t: int, batch: int | None = 2):
  """The stub's observation at step ``t`` (``batch=None``: one robot, no batch axis)."""
  return {"step": np.float32(t) if batch is None else np.full((batch,), t, np.float32)}


def _run_loop(loop, steps, batch=2):
  policy = loop.policy
  state = loop.init(None, _obs(0, batch), jax.random.PRNGKey(0))
  step = jax.jit(loop.step)
  actions, infos = [], []
  for t in range(steps):
    state, action, info = step(None, state, _obs(t, batch))
    actions.append(np.asarray(action))
    infos.append(jax.device_get(info))
  return np.stack(actions), infos, policy


@pytest.mark.parametrize("ratio", [1, 4])
def test_system2_once_per_n_steps_chunk1(ratio):
  loop = ControlLoop(StubPolicy(horizon=1, ratio=ratio))
  actions, infos, policy = _run_loop(loop, 13)
  refresh = [t for t in range(13) if t % ratio == 0]
  assert policy.s2_steps == refresh  # exactly once per n steps, on that step's observation
  for t in range(13):
    assert bool(infos[t]["system1"]) and bool(infos[t]["system2"]) == (t % ratio == 0)
    assert int(infos[t]["latent_age"]) == t % ratio
    np.testing.assert_array_equal(actions[t, :, 0], ratio * (t // ratio))  # cached latent
    np.testing.assert_array_equal(actions[t, :, 1], t)  # System 1 on the newest observation


def test_open_loop_chunks_and_refresh_per_system1_call():
  # H = 3 executed open loop: System 1 at steps 0, 3, 6, ...; System 2 on every 2nd of those.
  loop = ControlLoop(StubPolicy(horizon=3, ratio=2))
  actions, infos, policy = _run_loop(loop, 14)
  assert policy.s2_steps == [0, 6, 12]
  for t in range(14):
    call = 3 * (t // 3)
    assert bool(infos[t]["system1"]) == (t % 3 == 0)
    np.testing.assert_array_equal(actions[t, :, 1], call)  # the chunk of the last S1 call ...
    np.testing.assert_array_equal(actions[t, :, 2], t % 3)  # ... its entry for this step
    np.testing.assert_array_equal(actions[t, :, 0], 6 * (t // 6))


def test_execute_fewer_than_chunk():
  loop = ControlLoop(StubPolicy(horizon=4, ratio=1), execute=2)
  actions, infos, _ = _run_loop(loop, 6)
  assert [bool(i["system1"]) for i in infos] == [True, False] * 3
  np.testing.assert_array_equal(actions[:, 0, 2], [0, 1, 0, 1, 0, 1])


def test_ensemble_weights_by_hand():
  m = 0.5
  w = np.asarray(ensemble_weights(3, 4, m))
  # Newest first: ages j = 0, 1, 2 filled; ACT's i = 0 for the oldest (j = 2).
  raw = np.array([np.exp(-m * 2), np.exp(-m * 1), np.exp(-m * 0), 0.0])
  np.testing.assert_allclose(w, raw / raw.sum(), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(ensemble_weights(1, 4, m)), [1, 0, 0, 0])
  # m = 0: a plain mean of the filled ones.
  np.testing.assert_allclose(np.asarray(ensemble_weights(4, 4, 0.0)), [0.25] * 4)


def test_ensembled_action_by_hand():
  rng = np.random.default_rng(0)
  b, h, a, m = 2, 4, 3, 0.3
  chunks = rng.normal(size=(b, h, h, a)).astype(np.float32)
  for n in (1, 2, 4):
    expected = np.zeros((b, a))
    total = 0.0
    for j in range(n):  # chunk predicted j steps ago: its entry j is for now
      wgt = np.exp(-m * (n - 1 - j))
      expected += wgt * chunks[:, j, j]
      total += wgt
    np.testing.assert_allclose(np.asarray(ensembled_action(jnp.asarray(chunks), n, m)),
                               expected / total, rtol=1e-5, atol=1e-6)


def test_temporal_ensembling_in_the_loop():
  m, h = 0.2, 3
  loop = ControlLoop(StubPolicy(horizon=h, ratio=2), temporal_ensemble=True, ensemble_weight=m)
  actions, infos, policy = _run_loop(loop, 7, batch=1)
  assert all(bool(i["system1"]) for i in infos)  # System 1 every step
  assert policy.s2_steps == [0, 2, 4, 6]  # every n-th System 1 call = every n-th step
  for t in range(7):
    # The chunks of steps t, t-1, .., t-H+1 predict entry t - t' for step t.
    calls = [c for c in range(max(0, t - h + 1), t + 1)]
    wgt = np.array([np.exp(-m * i) for i in range(len(calls))])  # oldest first
    wgt /= wgt.sum()
    np.testing.assert_allclose(actions[t, 0, 1], np.dot(wgt, calls), rtol=1e-6)
    np.testing.assert_allclose(actions[t, 0, 2], np.dot(wgt, [t - c for c in calls]), rtol=1e-6)


def test_runner_sync_counts_and_staleness():
  policy = StubPolicy(horizon=1, ratio=4)
  runner = Runner(policy, None)
  runner.reset("anything")
  for t in range(10):
    action = runner.act(_obs(t, None))
    assert action.shape == (A,)
    assert action[1] == t and action[0] == 4 * (t // 4)
  assert policy.s2_steps == [0, 4, 8] and runner.system2_calls == 3
  assert max(e["step"] - e["latent_step"] for e in runner.log) == 3


def test_runner_rejects_bad_obs_and_config():
  runner = Runner(StubPolicy(horizon=1, ratio=2), None)
  runner.reset("x")
  with pytest.raises(ValueError, match="non-finite"):
    runner.act({"step": np.float32(np.nan)})
  assert runner.log == []  # no action went out
  with pytest.raises(ValueError, match="max_staleness"):
    Runner(StubPolicy(horizon=1, ratio=4), None, asynchronous=True, max_staleness=2)
  with pytest.raises(ValueError, match="stack_params: expected False, True, 'static' or "
                                       "'offsets', got 'dynamic'"):
    Runner(StubPolicy(horizon=1, ratio=2), None, stack_params="dynamic")


def test_runner_async_latent_never_older_than_max_staleness():
  n, max_staleness, steps = 2, 3, 40
  policy = StubPolicy(horizon=1, ratio=n, s2_delay=0.02)  # System 2 ~20x slower than System 1
  with Runner(policy, None, asynchronous=True, max_staleness=max_staleness) as runner:
    runner.reset("x")
    actions = np.stack([runner.act(_obs(t, None)) for t in range(steps)])
  ages = np.array([e["step"] - e["latent_step"] for e in runner.log])
  assert ages.max() <= max_staleness  # the bound is enforced ...
  assert ages.max() > n - 1  # ... and System 1 ran ahead of System 2 (older than sync's lag)
  assert any(e["waited"] for e in runner.log[1:])  # it blocked when the bound was reached
  # Every latent came from the observation of the step that requested it.
  np.testing.assert_array_equal(actions[:, 0], [e["latent_step"] for e in runner.log])
  np.testing.assert_array_equal(actions[:, 1], np.arange(steps))
  assert set(actions[:, 0]) <= set(policy.s2_steps) <= set(range(0, steps, n))


class _ParamsStub(StubPolicy):
  """The stub whose System 1 reads the params, so that its outputs are committed where they are
  (as a restored model's are)."""

  def system1(self, params, model_obs, aux, rng):
    return super().system1(params, model_obs, aux, rng) + 0.0 * params["w"]


def test_committed_params_compile_the_control_step_once():
  """With params committed to a device (``fisjax.load_policy``'s), the carry from ``init`` is
  placed where the step's outputs are: the jitted step runs one program for the fresh carry
  and for its own output (it compiled a second one, silently, before ``placed_like``)."""
  lowered = []
  jax.monitoring.register_event_duration_secs_listener(
      lambda event, duration, **kw: lowered.append(event)
      if event == "/jax/core/compile/jaxpr_to_mlir_module_duration" else None)
  params = {"w": jax.device_put(jnp.float32(0.0), jax.devices()[0])}
  assert params["w"].committed
  loop = ControlLoop(_ParamsStub(horizon=1, ratio=2))
  state = loop.init(params, _obs(0), jax.random.PRNGKey(0))
  step = jax.jit(loop.step)
  counts = []
  for t in range(3):
    before = len(lowered)
    state, _, _ = step(params, state, _obs(t))
    counts.append(len(lowered) - before)
  assert counts[0] >= 1 and counts[1:] == [0, 0], counts
  # The robot runner: its first control steps do not compile twice either.
  runner = Runner(_ParamsStub(horizon=1, ratio=2), params)
  runner.reset("go")
  counts = []
  for t in range(3):
    before = len(lowered)
    runner.act(_obs(t, batch=None))
    counts.append(len(lowered) - before)
  assert counts[0] >= 1 and counts[1:] == [0, 0], counts


class AbsoluteStub(StubPolicy):
  """A stub whose chunks are absolute targets: postprocess turns them into offsets from the
  robot state it is given (:func:`fisjax.actions.to_relative`), and refuses to run without."""

  def postprocess(self, actions, state=None):
    if state is None:
      raise AssertionError("the runner did not pass the robot state")
    return to_relative(actions, state)


def _obs_with_state(t: int, batch: int | None = 2):
  obs = _obs(t, batch)
  state = np.array([100.0 * t, 1000.0 * t, 7.0], np.float32)
  obs["state"] = state if batch is None else np.tile(state, (batch, 1))
  return obs


@pytest.mark.parametrize("asynchronous", [False, True])
def test_absolute_targets_become_offsets_from_each_steps_own_state(asynchronous):
  # H = 3 executed open loop (System 1 at steps 0, 3, 6, ...): every step's action is its
  # chunk entry minus the state observed at that step, not at the System 1 call.
  h, n, steps = 3, 2, 8
  loop = ControlLoop(AbsoluteStub(horizon=h, ratio=n))
  state = loop.init(None, _obs_with_state(0), jax.random.PRNGKey(0))
  step = jax.jit(loop.step)
  with Runner(AbsoluteStub(horizon=h, ratio=n), None, asynchronous=asynchronous) as runner:
    runner.reset("x")
    for t in range(steps):
      state, action, _ = step(None, state, _obs_with_state(t))
      call = h * (t // h)
      chunk_entry = np.array([h * n * (t // (h * n)), call, t % h], np.float32)
      want = chunk_entry - _obs_with_state(t, None)["state"]
      np.testing.assert_allclose(np.asarray(action), np.tile(want, (2, 1)), rtol=1e-6)
      got = runner.act(_obs_with_state(t, None))
      first = 1 if asynchronous else 0  # async: the latent may be another one; not compared
      np.testing.assert_allclose(got[first:], want[first:], rtol=1e-6)
