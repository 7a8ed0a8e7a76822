"""Environments and their jitted, vmapped functions, built once per test process.

MJX compiles take 10-60 s each on the CI's CPU cores, so every sim test file takes its envs from
here and shares the compiled functions.
"""

from __future__ import annotations

import functools

import fisjax  # noqa: F401  (sets the MJX XLA flag before JAX starts)
import jax
import numpy as np

from fisjax import sim


@functools.lru_cache(maxsize=None)
def env(task: str, mode: str = "keyframe", control: str = "ee") -> sim.Env:
  return sim.make(task, mode=mode, control=control, cameras=())


@functools.lru_cache(maxsize=None)
def batched(task: str, mode: str = "keyframe"):
  """(reset, step, expert), each ``jax.jit(jax.vmap(...))`` of the env's method (sim.batched).

  ``reset`` takes typed keys (``jax.random.key``) or raw ones (``PRNGKey``, as the collector and
  the evaluation give) and always runs on raw ones: one compiled reset, and one step, serve both
  kinds of caller (each extra pair is ~40 s of compiling).
  """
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
