"""The two training objectives every variant combines (paper section 3.4).

- :func:`slow_loss`: System 2's next-token cross entropy on the ``target_mask`` tokens
  (discretised actions, plan text and eos), averaged over those tokens.
- :func:`denoising_loss`: System 1's diffusion MSE on eps (the paper), x0 or v
  (``diffusion.prediction``), with R (timestep, noise) draws per example as the official code
  repeats each batch R times (``repeated_diffusion_steps``). Masked by ``action_mask``:
  actions past the episode end carry no loss. The official loss is a plain mean; ours is the
  mean over valid (example, repeat, step, dim) entries.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from fisjax import diffusion
from fisjax.models import sampler


def slow_loss(logits: Float[Array, "b l v"], tokens: Int[Array, "b l"],
              token_mask: Bool[Array, "b l"], target_mask: Bool[Array, "b l"],
              n_action_tokens: int) -> tuple[jax.Array, jax.Array]:
  """Next-token cross entropy on the target tokens, and the accuracy on action tokens.

  Args:
    logits: ``logits[:, i]`` predicts ``tokens[:, i + 1]`` (float32).
    tokens, token_mask, target_mask: the text and its masks.
    n_action_tokens: the last ``n_action_tokens`` ids of the vocabulary are action bins.

  Returns:
    (mean NLL over target tokens, greedy accuracy over target tokens that are action tokens).
  """
  vocab = logits.shape[-1]
  logits, targets = logits[:, :-1], tokens[:, 1:]
  weight = (target_mask & token_mask)[:, 1:]
  logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
  nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
  l_slow = jnp.sum(nll * weight) / jnp.maximum(jnp.sum(weight), 1)
  is_action = weight & (targets >= vocab - n_action_tokens)
  correct = (jnp.argmax(logits, axis=-1) == targets) & is_action
  accuracy = jnp.sum(correct) / jnp.maximum(jnp.sum(is_action), 1)
  return l_slow, accuracy


def denoising_loss(model_config, predict: Callable[[jax.Array, jax.Array], jax.Array],
                   actions: Float[Array, "b h a"], action_mask: Bool[Array, "b h"],
                   t: Int[Array, "b r"], noise: Float[Array, "b r h a"]) -> jax.Array:
  """``L_fast`` of a System 1 for given diffusion draws.

  Args:
    model_config: ``config.model``.
    predict: ``predict(x_t [B, R, H, A], model_t [B, R]) -> out [B, R, H, A]``, the variant's
      System 1 on its condition (``model_t`` the ORIGINAL timesteps the network is fed).
    actions: normalised clean actions.
    action_mask: False past the episode end.
    t: timesteps of the training schedule (0 .. T-1).
    noise: standard normal draws.

  Returns:
    Mean of ``(out - target)^2`` over valid entries, the target being ``noise``, ``x0`` or
    ``v`` as ``diffusion.prediction`` says (:func:`fisjax.diffusion.training_target`).
  """
  c = model_config
  _, r, _, a = noise.shape
  schedule = diffusion.make_schedule(c.diffusion.schedule, c.diffusion.num_timesteps)
  x0 = jnp.broadcast_to(actions.astype(jnp.float32)[:, None], noise.shape)
  x_t = diffusion.q_sample(schedule, x0, t, noise)
  target = diffusion.training_target(schedule, x0, noise, t, sampler.prediction_of(c))
  out = predict(x_t, schedule.timestep_map[t])
  weight = action_mask.astype(jnp.float32)[:, None, :, None]
  count = jnp.maximum(jnp.sum(action_mask), 1) * r * a
  return jnp.sum(weight * jnp.square(out - target)) / count
