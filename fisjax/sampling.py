"""Action sampling: System 2 once per n steps, System 1 every step, for any model variant.

Pure functions of ``(params, model_config, ...)`` over the variant's interface
(fisjax/models/interface.py); jit them with the config closed over, e.g.
``jax.jit(functools.partial(system1_fn, model_config=config.model))``:

- :func:`system2_fn` ``(params, model_config, obs, rng=None) -> aux``: the slow pass; ``aux``
  (``{"latent", "latent_mask"}`` for FiS) is what System 1 needs, cached by the runner for
  ``slow_fast_ratio`` control steps.
- :func:`system1_fn` ``(params, model_config, rng, obs, aux) -> actions [B, H, A]``: the fast
  pass (for FiS: the prefix-cached denoising of :class:`fisjax.models.fis.FiS`).
- :func:`refresh_fn` ``(params, model_config, rng, obs) -> (actions, aux)``: both systems on
  the same observation, the encoders run once for both where the variant can.
- :func:`sample_actions` ``(params, model_config, rng, obs, latent=None) -> (actions, aux)``:
  :func:`refresh_fn`, or with a previous ``aux`` as ``latent`` System 1 alone.

Actions are normalised (``[-1, 1]`` for the BOUNDS_Q99 dims, as trained); un-normalising,
clipping and binarising the gripper is the policy's job (docs/design.md).
"""

from __future__ import annotations

import jax

from fisjax import models
from fisjax.models.decoding import greedy_action_tokens
from fisjax.models.sampler import prediction_of, sample_chunk, sampling_schedule

__all__ = ["aux_keys", "greedy_action_tokens", "prediction_of", "refresh_fn", "sample_actions",
           "sample_chunk", "sampling_schedule", "system1_fn", "system2_fn"]


def system2_fn(params, model_config, obs, rng=None) -> dict:
  """System 2 on ``obs`` (its ``system2_inputs`` keys, prompt tokens) -> aux for System 1.

  Args:
    params: model params.
    model_config: ``config.model``.
    obs: ``images`` [B, V, S, S, 3] uint8, ``tokens`` [B, L] int32 (the prompt, right-padded),
      ``token_mask`` [B, L] bool, and ``point_cloud`` / ``state`` if ``system2_inputs`` lists
      them.
    rng: PRNG key, needed only for ``pointcloud.random_centres``.

  Returns:
    ``aux`` with the keys :func:`aux_keys` names (FiS: ``latent`` [B, T2, D] and
    ``latent_mask`` [B, T2] bool, from blocks ``0 .. L-k-1`` only).
  """
  return models.get(model_config).system2(params, obs, rng)


def aux_keys(model_config) -> tuple[str, ...]:
  """The keys of :func:`system2_fn`'s aux (the variant's ``action_spec.aux_keys``)."""
  return models.get(model_config).action_spec.aux_keys


def system1_fn(params, model_config, rng, obs, aux):
  """System 1 on a (possibly several control steps old) ``aux``: [B, H, A] normalised actions.

  Args:
    params: model params.
    model_config: ``config.model``.
    rng: PRNG key (initial noise, DDPM / eta > 0 step noise, random point centres).
    obs: System 1's keys (``images``, ``point_cloud``, ``state`` as ``system1_inputs``).
    aux: from :func:`system2_fn`.
  """
  return models.get(model_config).system1(params, obs, aux, rng)


def refresh_fn(params, model_config, rng, obs):
  """System 2 and System 1 on the same observation, in one program: ``(actions, aux)``.

  What a control step that refreshes the latent runs: equal to :func:`system2_fn` then
  :func:`system1_fn` on ``obs``; for FiS the vision towers and the point tokens run once for
  both systems (``FiSVLA.refresh``).
  """
  return models.get(model_config).refresh(params, obs, rng)


def sample_actions(params, model_config, rng, obs, latent=None):
  """Actions for one control step.

  Args:
    params: model params.
    model_config: ``config.model``.
    rng: PRNG key.
    obs: one observation with the keys of both systems (docs/design.md).
    latent: None to run System 2 now, or the ``aux`` of an earlier call to reuse its latent.

  Returns:
    (actions [B, H, A] float32 normalised, aux as :func:`system2_fn` returns it).
  """
  model = models.get(model_config)
  if latent is None:
    return model.refresh(params, obs, rng)
  missing = [k for k in model.action_spec.aux_keys if k not in latent]
  if missing:
    raise ValueError(f"sample_actions: latent is missing {missing}; pass the aux dict that "
                     "system2_fn / sample_actions returned")
  _, k1 = jax.random.split(rng)
  return model.system1(params, obs, latent, k1), latent
