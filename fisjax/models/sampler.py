"""System 1's denoising loop over an action chunk, shared by the diffusion variants.

Actions are normalised (``[-1, 1]`` for the BOUNDS_Q99 dims, as trained); un-normalising,
clipping and binarising the gripper is the policy's job (docs/design.md). No clipping happens
inside the loop unless ``diffusion.clip_x0`` asks (the official code samples with
``clip_denoised=False``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
from jaxtyping import Array, Float

from fisjax import diffusion


def sampling_schedule(model_config) -> diffusion.Schedule:
  """The schedule System 1 samples on: the training schedule respaced by ``sample_timesteps``
  (IDDPM ``space_timesteps``; "" keeps all ``num_timesteps`` steps)."""
  d = model_config.diffusion
  # Host constants even when called inside jit (respace reads the schedule with NumPy).
  with jax.ensure_compile_time_eval():
    schedule = diffusion.make_schedule(d.schedule, d.num_timesteps)
    if d.sample_timesteps:
      schedule = diffusion.respace(schedule, d.sample_timesteps)
  return schedule


def prediction_of(model_config) -> str:
  """``diffusion.prediction`` (what System 1's head outputs), validated; runs saved before the
  field predict eps. Read by the loss (its target) and by the sampler alike."""
  return diffusion.check_prediction(model_config.diffusion.get("prediction", "epsilon"))


def sample_chunk(model_config, eps_fn: Callable[[jax.Array, jax.Array], jax.Array],
                 rng: jax.Array, batch: int) -> Float[Array, "b h a"]:
  """Denoises ``[batch, H, A]`` from noise with ``eps_fn(x_t, model_t) -> out`` (the
  variant's System 1 on its condition) on :func:`sampling_schedule`."""
  c = model_config
  schedule = sampling_schedule(c)
  clip = float(c.diffusion.get("clip_x0", 0.0))  # runs saved before the field: no clipping
  if not clip >= 0:  # also NaN
    raise ValueError(f"model.diffusion.clip_x0: expected a bound >= 0 (0 = no clipping), got "
                     f"{clip}")
  return diffusion.sample(schedule, eps_fn, rng, (batch, c.action_chunk, c.action_dim),
                          sampler=c.diffusion.sampler, eta=c.diffusion.ddim_eta,
                          clip_x0=clip if clip > 0 else None,
                          unroll=schedule.num_timesteps <= 10,
                          prediction=prediction_of(c))
