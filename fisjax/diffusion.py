"""DDPM noise schedules, forward noising, and DDPM / DDIM reverse steps.

This follows the IDDPM / DiT ``GaussianDiffusion`` that the official FiS-VLA code trains and
samples with (``create_diffusion(noise_schedule="squaredcos_cap_v2", diffusion_steps=100,
sigma_small=True, learn_sigma=False)``): the model predicts the noise ``eps``, DDPM sampling uses
the posterior variance ("fixed small"), and DDIM sampling runs on a *respaced* schedule
(``space_timesteps(100, "ddim4")`` keeps timesteps {0, 25, 50, 75} and re-derives the betas).

Notation: ``abar_t = prod_{s <= t} (1 - beta_s)`` (``alphas_cumprod``), indices ``t = 0 .. T'-1``
into a (possibly respaced) schedule, ``abar_prev`` the cumulative product at the previous kept
index (1 before index 0).

- forward:  ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps``
- x0 from eps: ``x0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)``
- DDPM step: ``x_{t-1} ~ N(c1 x0 + c2 x_t, var)`` with
  ``c1 = beta_t sqrt(abar_prev) / (1 - abar_t)``,
  ``c2 = (1 - abar_prev) sqrt(1 - beta_t) / (1 - abar_t)``,
  ``var = beta_t (1 - abar_prev) / (1 - abar_t)``; no noise at ``t = 0``.
- DDIM step (eq. 12 of Song et al.): ``x_{t-1} = sqrt(abar_prev) x0 + sqrt(1 - abar_prev - s^2) eps
  + s z`` with ``s = eta sqrt((1 - abar_prev) / (1 - abar_t)) sqrt(1 - abar_t / abar_prev)``.

What the model predicts (``prediction``): ``"epsilon"`` (the noise, as the official code and
IDDPM), ``"sample"`` (x0 itself) or ``"v"`` (Salimans & Ho's ``v = sqrt(abar) eps - sqrt(1 - abar)
x0``). The samplers are written in eps; :func:`eps_from_output` converts the other two:

- from x0: ``eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)``
- from v:  ``eps = sqrt(1 - abar_t) x_t + sqrt(abar_t) v``

Why it matters: with eps-prediction, ``x0 = (x_t - sqrt(1 - abar) eps) / sqrt(abar)`` multiplies
the model's error by ``sqrt((1 - abar) / abar)``, which is 2.4 at t = 75 of the cosine schedule
(where ``ddim4`` starts) and ~300 at t = 99; a model that predicts x0 or v has no such factor.

Clipping: the official FiS-VLA (and CogACT) inference calls both ``ddim_sample_loop`` and
``p_sample_loop`` with ``clip_denoised=False`` and clips only the final normalised action to
[-1, 1] when un-normalising. Our default ``clip_x0=None`` matches that: the x0 estimate is not
clipped inside the loop. Pass ``clip_x0=1.0`` for IDDPM's ``clip_denoised=True``.

The model is always called with ORIGINAL timesteps (``timestep_map[i]``), as IDDPM's
``_WrappedModel`` does, so a model trained on the 100-step schedule samples correctly on a
respaced one. Every function is jittable and vmappable; ``t`` may be an int32 ``[B]`` array (one
index per example) or a scalar.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

SCHEDULES = ("linear", "squaredcos_cap_v2")
PREDICTIONS = ("epsilon", "sample", "v")


class Schedule(NamedTuple):
  """A discrete diffusion schedule of ``T'`` steps (a pytree: pass it through ``jit`` freely).

  Attributes:
    betas: [T'] float32, ``beta_i`` (for a respaced schedule: ``1 - abar_i / abar_{i-1}``).
    alphas_cumprod: [T'] float32, ``abar_i``.
    alphas_cumprod_prev: [T'] float32, ``abar_{i-1}``, with 1 at ``i = 0``.
    timestep_map: [T'] int32, the original (un-respaced) timestep of index ``i``; the model
      is conditioned on these.
  """
  betas: jax.Array
  alphas_cumprod: jax.Array
  alphas_cumprod_prev: jax.Array
  timestep_map: jax.Array

  @property
  def num_timesteps(self) -> int:
    return int(self.betas.shape[0])


def _schedule_from_abar(abar: np.ndarray, timestep_map: np.ndarray) -> Schedule:
  """Builds a Schedule from float64 ``abar`` (betas re-derived as ``1 - abar_i / abar_{i-1}``)."""
  abar = np.asarray(abar, np.float64)
  abar_prev = np.concatenate([[1.0], abar[:-1]])
  betas = 1.0 - abar / abar_prev
  return Schedule(
      betas=jnp.asarray(betas, jnp.float32),
      alphas_cumprod=jnp.asarray(abar, jnp.float32),
      alphas_cumprod_prev=jnp.asarray(abar_prev, jnp.float32),
      timestep_map=jnp.asarray(timestep_map, jnp.int32),
  )


def make_schedule(name: str, num_timesteps: int = 100) -> Schedule:
  """The named beta schedule of IDDPM / DiT, computed in float64, stored in float32.

  Args:
    name: ``"linear"`` (Ho et al.'s, scaled for ``T`` steps: betas evenly spaced from
      ``1e-4 * 1000 / T`` to ``0.02 * 1000 / T``) or ``"squaredcos_cap_v2"`` (Nichol & Dhariwal's
      cosine: ``abar(s) = cos((s + 0.008) / 1.008 * pi / 2)^2``,
      ``beta_i = min(1 - abar((i + 1) / T) / abar(i / T), 0.999)``).
    num_timesteps: T.

  Returns:
    A Schedule of ``T`` steps with ``timestep_map = arange(T)``.
  """
  if num_timesteps < 1:
    raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")
  if name == "linear":
    scale = 1000.0 / num_timesteps
    betas = np.linspace(scale * 1e-4, scale * 0.02, num_timesteps, dtype=np.float64)
  elif name == "squaredcos_cap_v2":
    def abar_fn(s):
      return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = np.array([
        min(1.0 - abar_fn((i + 1) / num_timesteps) / abar_fn(i / num_timesteps), 0.999)
        for i in range(num_timesteps)
    ], np.float64)
  else:
    raise ValueError(f"schedule name must be one of {SCHEDULES}, got {name!r}")
  abar = np.cumprod(1.0 - betas)
  sched = _schedule_from_abar(abar, np.arange(num_timesteps))
  # Keep the float64 betas themselves (re-deriving them from abar loses a few ulps).
  return sched._replace(betas=jnp.asarray(betas, jnp.float32))


def space_timesteps(num_timesteps: int, spacing: str | Sequence[int]) -> list[int]:
  """The sorted indices that IDDPM's ``space_timesteps`` keeps out of ``num_timesteps``.

  Args:
    num_timesteps: length of the schedule being respaced.
    spacing: ``"ddimN"`` (the DDIM paper's fixed integer stride giving exactly N steps:
      ``"ddim4"`` on 100 steps keeps {0, 25, 50, 75}); ``"trailingN"`` (N steps ending at the
      last timestep, ``round(T - j T / N) - 1`` for j < N: ``"trailing4"`` keeps
      {24, 49, 74, 99}, so sampling starts where the noise is pure, as it is when sampling
      starts; Lin et al. 2024, "Common diffusion noise schedules and sample steps are flawed",
      table 2); a string of comma-separated section
      counts (``"10,20"``: the first half strided to 10 steps, the second to 20, each section's
      ends included); or an explicit sequence of the indices to keep.

  Returns:
    Sorted list of kept indices.
  """
  if isinstance(spacing, str):
    if not re.fullmatch(r"ddim\d+|trailing\d+|\d+(,\d+)*", spacing.strip()):
      raise ValueError(f"spacing {spacing!r}: expected 'ddimN', 'trailingN' or comma-separated "
                       "section counts such as '10,5'")
    if spacing.startswith("trailing"):
      count = int(spacing[len("trailing"):])
      if not 1 <= count <= num_timesteps:
        raise ValueError(f"spacing {spacing!r}: expected 1 to {num_timesteps} steps")
      step = num_timesteps / count
      return sorted({int(round(num_timesteps - j * step)) - 1 for j in range(count)})
    if spacing.startswith("ddim"):
      count = int(spacing[len("ddim"):])
      for stride in range(1, num_timesteps):
        if len(range(0, num_timesteps, stride)) == count:
          return list(range(0, num_timesteps, stride))
      raise ValueError(f"spacing {spacing!r}: cannot take exactly {count} of {num_timesteps} "
                       "steps with an integer stride")
    sections = [int(x) for x in spacing.split(",")]
    size_per, extra = divmod(num_timesteps, len(sections))
    start, kept = 0, []
    for i, count in enumerate(sections):
      size = size_per + (1 if i < extra else 0)
      if size < count:
        raise ValueError(f"spacing {spacing!r}: cannot divide a section of {size} steps into "
                         f"{count}")
      stride = 1 if count <= 1 else (size - 1) / (count - 1)
      # Python's round (half to even), as IDDPM does.
      kept += [start + round(j * stride) for j in range(count)]
      start += size
    return sorted(set(kept))
  kept = sorted({int(i) for i in spacing})
  if not kept or kept[0] < 0 or kept[-1] >= num_timesteps:
    raise ValueError(f"spacing: expected a non-empty list of indices in [0, {num_timesteps}), "
                     f"got {list(spacing)}")
  return kept


def respace(schedule: Schedule, spacing: str | Sequence[int]) -> Schedule:
  """Keeps a subset of a schedule's steps, as IDDPM's ``SpacedDiffusion`` does.

  The kept steps keep their ``abar``; the betas are re-derived as ``1 - abar_i / abar_{prev
  kept}``, so the respaced forward process has the same marginals at the kept steps.
  ``timestep_map`` composes (respacing a respaced schedule maps back to the original steps).
  Runs outside ``jit`` (the kept set is static).

  Args:
    schedule: the schedule to respace.
    spacing: see :func:`space_timesteps`.

  Returns:
    A Schedule of ``len(kept)`` steps.
  """
  kept = np.asarray(space_timesteps(schedule.num_timesteps, spacing))
  abar = np.asarray(schedule.alphas_cumprod, np.float64)[kept]
  return _schedule_from_abar(abar, np.asarray(schedule.timestep_map)[kept])


def _at(values: jax.Array, t, x: jax.Array) -> jax.Array:
  """``values[t]`` shaped to broadcast against ``x`` ([B] -> [B, 1, ...]; scalar t -> scalar)."""
  t = jnp.asarray(t)
  out = values[t]
  return out.reshape(t.shape + (1,) * (x.ndim - t.ndim))


def _clip(x0: jax.Array, clip_x0) -> jax.Array:
  if clip_x0 is None or clip_x0 is False:
    return x0
  bound = 1.0 if clip_x0 is True else float(clip_x0)
  return jnp.clip(x0, -bound, bound)


def q_sample(schedule: Schedule, x0: jax.Array, t, noise: jax.Array) -> jax.Array:
  """Samples ``q(x_t | x0)``: ``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``.

  Args:
    schedule: the training schedule.
    x0: [B, ...] clean data (normalised actions).
    t: int32 [B] indices into ``schedule`` (or a scalar).
    noise: standard normal, same shape as ``x0``.

  Returns:
    x_t, same shape and dtype as ``x0``.
  """
  abar = _at(schedule.alphas_cumprod, t, x0)
  return (jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise).astype(x0.dtype)


def predict_x0(schedule: Schedule, x_t: jax.Array, eps: jax.Array, t) -> jax.Array:
  """The x0 implied by a noise prediction: ``(x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)``."""
  abar = _at(schedule.alphas_cumprod, t, x_t)
  return ((x_t - jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(abar)).astype(x_t.dtype)


def _eps_from_x0(schedule: Schedule, x_t, x0, t):
  abar = _at(schedule.alphas_cumprod, t, x_t)
  return (x_t - jnp.sqrt(abar) * x0) / jnp.sqrt(1.0 - abar)


def check_prediction(prediction: str) -> str:
  """``prediction`` if it is one of :data:`PREDICTIONS`, else a ValueError naming the field."""
  if prediction not in PREDICTIONS:
    raise ValueError(f"model.diffusion.prediction: expected one of {PREDICTIONS}, got "
                     f"{prediction!r}")
  return prediction


def training_target(schedule: Schedule, x0: jax.Array, noise: jax.Array, t,
                    prediction: str = "epsilon") -> jax.Array:
  """What the model is regressed onto at ``x_t = q_sample(schedule, x0, t, noise)``.

  Args:
    schedule: the training schedule.
    x0: [B, ...] clean data; noise: the same shape, the noise that made ``x_t``.
    t: int32 [B] (or scalar) indices into ``schedule``.
    prediction: ``"epsilon"`` -> ``noise``; ``"sample"`` -> ``x0``; ``"v"`` ->
      ``sqrt(abar_t) noise - sqrt(1 - abar_t) x0``.

  Returns:
    The target, shaped and typed as ``x0``.
  """
  check_prediction(prediction)
  if prediction == "epsilon":
    return noise
  if prediction == "sample":
    return x0
  abar = _at(schedule.alphas_cumprod, t, x0)
  return (jnp.sqrt(abar) * noise - jnp.sqrt(1.0 - abar) * x0).astype(x0.dtype)


def eps_from_output(schedule: Schedule, x_t: jax.Array, out: jax.Array, t,
                    prediction: str = "epsilon") -> jax.Array:
  """The noise implied by the model's output ``out`` at ``(x_t, t)`` (see :func:`training_target`).

  Exact inverses of the targets: with ``out = training_target(x0, noise)`` this returns
  ``noise`` (up to rounding) for every ``prediction``.
  """
  check_prediction(prediction)
  if prediction == "epsilon":
    return out
  if prediction == "sample":
    return _eps_from_x0(schedule, x_t, out, t).astype(x_t.dtype)
  abar = _at(schedule.alphas_cumprod, t, x_t)
  return (jnp.sqrt(1.0 - abar) * x_t + jnp.sqrt(abar) * out).astype(x_t.dtype)


def posterior_mean_variance(schedule: Schedule, x0: jax.Array, x_t: jax.Array, t):
  """Mean and variance of ``q(x_{t-1} | x_t, x0)`` (variance broadcastable against ``x_t``)."""
  beta = _at(schedule.betas, t, x_t)
  abar = _at(schedule.alphas_cumprod, t, x_t)
  abar_prev = _at(schedule.alphas_cumprod_prev, t, x_t)
  coef1 = beta * jnp.sqrt(abar_prev) / (1.0 - abar)
  coef2 = (1.0 - abar_prev) * jnp.sqrt(1.0 - beta) / (1.0 - abar)
  variance = beta * (1.0 - abar_prev) / (1.0 - abar)
  return coef1 * x0 + coef2 * x_t, variance


def ddpm_step(schedule: Schedule, rng: jax.Array, x_t: jax.Array, eps: jax.Array, t,
              clip_x0=None) -> jax.Array:
  """One ancestral DDPM step from index ``t`` to ``t - 1`` (IDDPM ``p_sample``, fixed-small var).

  Args:
    schedule: the schedule being sampled (full or respaced).
    rng: PRNG key for the step's noise.
    x_t: [B, ...] current sample.
    eps: [B, ...] the model's noise prediction at ``(x_t, timestep_map[t])``.
    t: int32 [B] (or scalar) indices into ``schedule``.
    clip_x0: None (default, as FiS-VLA) or a bound c: clip the x0 estimate to [-c, c] first.

  Returns:
    x_{t-1}, same shape and dtype as ``x_t``; at ``t = 0`` the (noise-free) x0 estimate.
  """
  x0 = _clip(predict_x0(schedule, x_t, eps, t), clip_x0)
  mean, variance = posterior_mean_variance(schedule, x0, x_t, t)
  noise = jax.random.normal(rng, x_t.shape, jnp.float32)
  nonzero = _at((jnp.arange(schedule.num_timesteps) != 0).astype(jnp.float32), t, x_t)
  return (mean + nonzero * jnp.sqrt(variance) * noise).astype(x_t.dtype)


def ddim_step(schedule: Schedule, x_t: jax.Array, eps: jax.Array, t, eta: float = 0.0,
              rng: jax.Array | None = None, clip_x0=None) -> jax.Array:
  """One DDIM step from index ``t`` to index ``t - 1`` of THIS schedule (IDDPM ``ddim_sample``).

  Args:
    schedule: usually a respaced schedule (``respace(make_schedule(...), "ddim4")``).
    x_t: [B, ...] current sample.
    eps: [B, ...] the model's noise prediction at ``(x_t, timestep_map[t])``.
    t: int32 [B] (or scalar) indices into ``schedule``.
    eta: 0 for deterministic DDIM; 1 gives DDPM-like stochasticity.
    rng: PRNG key, needed when ``eta > 0``.
    clip_x0: None (default, as FiS-VLA) or a bound c; when clipping, eps is re-derived from the
      clipped x0 as IDDPM does.

  Returns:
    x_{t-1}, same shape and dtype as ``x_t``; at ``t = 0`` the x0 estimate.
  """
  x0 = _clip(predict_x0(schedule, x_t, eps, t), clip_x0)
  if clip_x0 is not None and clip_x0 is not False:
    eps = _eps_from_x0(schedule, x_t, x0, t)
  abar = _at(schedule.alphas_cumprod, t, x_t)
  abar_prev = _at(schedule.alphas_cumprod_prev, t, x_t)
  out = jnp.sqrt(abar_prev) * x0
  if isinstance(eta, (int, float)) and eta == 0.0:
    out = out + jnp.sqrt(1.0 - abar_prev) * eps
  else:
    if rng is None:
      raise ValueError("ddim_step: rng is required when eta > 0")
    sigma = eta * jnp.sqrt((1.0 - abar_prev) / (1.0 - abar)) * jnp.sqrt(1.0 - abar / abar_prev)
    noise = jax.random.normal(rng, x_t.shape, jnp.float32)
    # sigma is 0 at index 0 (abar_prev = 1), so no mask is needed for the final step.
    out = out + jnp.sqrt(jnp.maximum(1.0 - abar_prev - sigma**2, 0.0)) * eps + sigma * noise
  return out.astype(x_t.dtype)


def sample(schedule: Schedule, eps_fn: Callable[[jax.Array, jax.Array], jax.Array],
           rng: jax.Array, shape: Sequence[int], sampler: str = "ddim", eta: float = 0.0,
           clip_x0=None, *, x_T: jax.Array | None = None, dtype=jnp.float32,
           unroll: int | bool = 1, prediction: str = "epsilon") -> jax.Array:
  """Runs the reverse process from ``x_T ~ N(0, I)`` over indices ``T'-1 .. 0`` (a ``lax.scan``).

  Args:
    schedule: the sampling schedule (for FiS-VLA's default: ``respace(train, "ddim4")`` with
      ``sampler="ddim"``; the official DDPM path samples the full 100-step schedule).
    eps_fn: ``eps_fn(x_t [B, ...], model_t int32 [B]) -> out [B, ...]``, the model's output
      (eps, x0 or v as ``prediction`` says); ``model_t`` is the ORIGINAL timestep
      ``timestep_map[i]``, the one the model was trained on.
    rng: PRNG key (x_T and the step noise).
    shape: static ``[B, ...]`` shape of a sample (e.g. ``[B, Hc, A]``).
    sampler: ``"ddim"`` or ``"ddpm"``.
    eta: DDIM eta (ignored by DDPM).
    clip_x0: None (default, as FiS-VLA: no clipping inside the loop) or a bound c.
    x_T: optional starting noise of ``shape`` (default: drawn from ``rng``).
    dtype: dtype of x_T when drawn.
    unroll: passed to ``lax.scan`` (``True`` unrolls the few DDIM steps fully).
    prediction: what ``eps_fn`` returns: ``"epsilon"``, ``"sample"`` or ``"v"``.

  Returns:
    [shape] the x0 estimate after the step at index 0.
  """
  if sampler not in ("ddim", "ddpm"):
    raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {sampler!r}")
  check_prediction(prediction)
  shape = tuple(shape)
  rng_init, rng_steps = jax.random.split(rng)
  if x_T is None:
    x_T = jax.random.normal(rng_init, shape, dtype)
  elif tuple(x_T.shape) != shape:
    raise ValueError(f"x_T: expected shape {shape}, got {tuple(x_T.shape)}")
  batch = shape[0]

  def body(x, i):
    t = jnp.full((batch,), i, jnp.int32)
    eps = eps_from_output(schedule, x, eps_fn(x, schedule.timestep_map[t]), t, prediction)
    step_rng = jax.random.fold_in(rng_steps, i)
    if sampler == "ddim":
      x = ddim_step(schedule, x, eps, t, eta=eta, rng=step_rng, clip_x0=clip_x0)
    else:
      x = ddpm_step(schedule, step_rng, x, eps, t, clip_x0=clip_x0)
    return x, None

  indices = jnp.arange(schedule.num_timesteps - 1, -1, -1, dtype=jnp.int32)
  x0, _ = jax.lax.scan(body, x_T, indices, unroll=unroll)
  return x0
