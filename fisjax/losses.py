"""The training objective ``L = L_fast + slow_weight * L_slow`` (paper section 3.4), any variant.

- ``L_fast``: the denoising MSE of System 1 (on eps as the paper, or on x0 / v:
  ``diffusion.prediction``; DDPM, ``T = diffusion.num_timesteps``) with
  ``repeated_diffusion_steps`` fresh (timestep, noise) pairs per example
  (:func:`fisjax.models.objectives.denoising_loss`). Each variant says how its System 1 predicts
  (``fisjax.models.get(config.model).fast_loss``); the autoregressive baseline has none.
- ``L_slow``: next-token cross entropy of System 2 on the ``target_mask`` tokens
  (:func:`fisjax.models.objectives.slow_loss`). ``loss.use_slow=False`` drops it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fisjax import models
from fisjax.models.objectives import slow_loss

__all__ = ["fast_loss", "fis_loss", "slow_loss", "validate_batch"]


def _is_traced(tree) -> bool:
  return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def validate_batch(batch, model_config) -> None:
  """Checks a training batch (docs/design.md) outside ``jit``; ValueError naming the key."""
  c = model_config
  for key in ("s2_obs", "s1_obs", "actions", "action_mask"):
    if key not in batch:
      raise ValueError(f"batch[{key!r}]: missing; got keys {sorted(batch)}")
  models.validate_obs(batch["s2_obs"], c, "s2", require_targets=bool(c.loss.use_slow))
  if models.get(c).system1_reads_obs:
    models.validate_obs(batch["s1_obs"], c, "s1")
  b = np.shape(batch["s2_obs"]["tokens"])[0]
  expected = (b, c.action_chunk, c.action_dim)
  a = batch["actions"]
  if tuple(np.shape(a)) != expected or getattr(a, "dtype", None) != jnp.float32:
    raise ValueError(f"batch['actions']: expected shape [B={b}, {c.action_chunk}, "
                     f"{c.action_dim}] float32, got {list(np.shape(a))} "
                     f"{getattr(a, 'dtype', type(a).__name__)}")
  m = batch["action_mask"]
  if tuple(np.shape(m)) != expected[:2] or getattr(m, "dtype", None) != jnp.bool_:
    raise ValueError(f"batch['action_mask']: expected shape [B={b}, {c.action_chunk}] bool, "
                     f"got {list(np.shape(m))} {getattr(m, 'dtype', type(m).__name__)}")


def fast_loss(params, model_config, s2, s1_obs, actions, action_mask, t, noise,
              rng_points=None):
  """``L_fast`` for given diffusion draws: R (timestep, noise) pairs per example.

  Args:
    params: model params.
    model_config: ``config.model``.
    s2: the :class:`fisjax.models.S2Output` of the batch's System 2 observation.
    s1_obs: System 1's observation.
    actions: [B, H, A] normalised clean actions.
    action_mask: [B, H] bool.
    t: [B, R] int32 timesteps of the training schedule (0 .. T-1).
    noise: [B, R, H, A] float32 standard normal.
    rng_points: PRNG key for random point centres (if configured).

  Returns:
    Mean of ``(out - target)^2`` over valid (example, repeat, step, dim) entries.
  """
  return models.get(model_config).fast_loss(params, s2, s1_obs, actions, action_mask, t, noise,
                                            rng_points)


def fis_loss(params, model_config, batch, rng):
  """``L = L_fast + slow_weight * L_slow`` on one batch.

  Args:
    params: the model's params (plain dict, as ``fisjax.init_params`` returns).
    model_config: ``config.model``.
    batch: ``{"s2_obs", "s1_obs", "actions" [B, H, A] float32 normalised, "action_mask"
      [B, H] bool}`` (docs/design.md). Validated when called outside ``jit``.
    rng: PRNG key (diffusion timesteps and noise; random point centres if configured).

  Returns:
    (loss, metrics) with metrics ``loss``, ``l_fast``, ``l_slow``, ``action_token_accuracy``
    (float32 scalars).
  """
  if not _is_traced(batch):
    validate_batch(batch, model_config)
  return models.get(model_config).loss(params, batch, rng)
