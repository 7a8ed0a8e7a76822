"""Environments and their jitted, vmapped functions, built once per test process.

MJX compiles take 10-60 s each on the CI's CPU cores, so every sim test file takes its envs from
here and shares the compiled functions.
"""

from __future__ import annotations

import functools

import fisjax  # isort: skip  (sets the MJX XLA flag before JAX starts)  # noqa: F401
import jax
import numpy as np

from fisjax import sim


def env(task: str, mode: str = "keyframe", control: str = "ee") -> sim.Env:
  """The camera-less env of ``task``, one object per (task, mode, control)."""
  # The cache is keyed on all three arguments, whichever were given: ``functools.lru_cache``
  # keys ``f(a)`` and ``f(a, "keyframe")`` apart, and a second env object means a second set of
  # compiled programs (~40-100 s).
  return _env(task, mode, control)


@functools.cache
def _env(task: str, mode: str, control: str) -> sim.Env:
  return sim.make(task, mode=mode, control=control, cameras=())


def batched(task: str, mode: str = "keyframe"):
  """(reset, step, expert), each ``jax.jit(jax.vmap(...))`` of the env's method (sim.batched).

  ``reset`` takes typed keys (``jax.random.key``) or raw ones (``PRNGKey``, as the collector and
  the evaluation give) and always runs on raw ones: one compiled reset, and one step, serve both
  kinds of caller (each extra pair is ~40 s of compiling).
  """
  return _batched(task, mode)  # one cache entry per (task, mode), however the call spells it


@functools.cache
def _batched(task: str, mode: str):
  fns = sim.batched(env(task, mode))

  def reset(keys):
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
      keys = jax.random.key_data(keys)  # the same bits: the same episodes
    return fns.reset(keys)

  return reset, fns.step, fns.expert


def expert_rollout(task: str, rng: jax.Array, batch: int, mode: str = "keyframe"):
  """Runs the expert for the episode horizon; returns (first states, last states)."""
  reset, step, expert = batched(task, mode)
  first = state = reset(jax.random.split(rng, batch))
  for _ in range(env(task, mode).horizon):
    action, _ = expert(state)
    state = step(state, action)
  return first, state


def assert_solved(first, last) -> None:
  """The success predicate is False in every first state, True and done in every last one."""
  np.testing.assert_array_equal(first.metrics["success"], 0.0)
  np.testing.assert_array_equal(last.metrics["success"], 1.0)
  np.testing.assert_array_equal(last.done, 1.0)
