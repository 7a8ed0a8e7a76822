"""The FiS-VLA training objective ``L = L_fast + slow_weight * L_slow`` (paper section 3.4).

- ``L_fast``: the denoising MSE of System 1 (on eps as the paper, or on x0 / v:
  ``diffusion.prediction``) (DDPM, ``T = diffusion.num_timesteps``), with
  ``repeated_diffusion_steps`` (R) fresh (timestep, noise) pairs per example, as the official
  code repeats each batch R times. We do not re-run the whole model R times: System 1's prefix
  ``[latent | image | points | state]`` goes once through the k shared blocks into a KV cache,
  and only the R suffixes ``[timestep | H noisy actions]`` run on it, each seeing the prefix
  and itself (``FiSVLA.system1_denoise``; exact, tested against the one-pass ``system1``).
  Masked by ``action_mask`` (actions past the episode end carry no loss). The official loss is
  a plain mean; ours is the mean over valid (example, repeat, step, dim) entries.
- ``L_slow``: next-token cross entropy of System 2 on the ``target_mask`` tokens (discretised
  actions, plan text and eos), averaged over those tokens. ``loss.use_slow=False`` drops it.

Gradients of both reach the shared tail blocks ``llm/block_{L-k} .. llm/block_{L-1}``; the
latent is not stopped, so ``L_fast`` also trains System 2's lower blocks (as the official code).

Variants: ``"separate_head"`` computes ``L_fast`` with the CogACT-like head on System 2's
cognition feature; ``"autoregressive"`` has no ``L_fast`` (its loss is ``L_slow`` alone).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fisjax import diffusion, sampling
from fisjax.models.fis import FiSVLA, validate_obs


def _is_traced(tree) -> bool:
  return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def validate_batch(batch, model_config) -> None:
  """Checks a training batch (docs/design.md) outside ``jit``; ValueError naming the key."""
  c = model_config
  for key in ("s2_obs", "s1_obs", "actions", "action_mask"):
    if key not in batch:
      raise ValueError(f"batch[{key!r}]: missing; got keys {sorted(batch)}")
  validate_obs(batch["s2_obs"], c, "s2", require_targets=bool(c.loss.use_slow))
  validate_obs(batch["s1_obs"], c, "s1")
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


def slow_loss(logits, tokens, token_mask, target_mask, n_action_tokens: int):
  """Next-token cross entropy on the target tokens, and the accuracy on action tokens.

  Args:
    logits: [B, L, V] float32, ``logits[:, i]`` predicts ``tokens[:, i + 1]``.
    tokens: [B, L] int32.
    token_mask, target_mask: [B, L] bool.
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


def fast_loss(params, model_config, s2, s1_obs, actions, action_mask, t, noise,
              rng_points=None):
  """``L_fast`` for given diffusion draws: R (timestep, noise) pairs per example.

  Args:
    params: model params.
    model_config: ``config.model``.
    s2: the :class:`fisjax.models.fis.S2Output` of the batch's System 2 observation.
    s1_obs: System 1's observation.
    actions: [B, H, A] normalised clean actions.
    action_mask: [B, H] bool.
    t: [B, R] int32 timesteps of the training schedule (0 .. T-1).
    noise: [B, R, H, A] float32 standard normal.
    rng_points: PRNG key for random point centres (if configured).

  Returns:
    Mean of ``(out - target)^2`` over valid (example, repeat, step, dim) entries, where the
    target is ``noise`` (``diffusion.prediction="epsilon"``, the paper), ``x0`` (``"sample"``) or
    ``v`` (:func:`fisjax.diffusion.training_target`).
  """
  c = model_config
  model = FiSVLA(c)
  variables = {"params": params}
  b, r, h, a = noise.shape
  schedule = diffusion.make_schedule(c.diffusion.schedule, c.diffusion.num_timesteps)
  x0 = jnp.broadcast_to(actions.astype(jnp.float32)[:, None], noise.shape)
  x_t = diffusion.q_sample(schedule, x0, t, noise)
  model_t = schedule.timestep_map[t]
  target = diffusion.training_target(schedule, x0, noise, t, sampling.prediction_of(c))
  if c.variant == "fis":
    rngs = {"points": rng_points} if rng_points is not None else {}
    prefix = model.apply(variables, s2.latent, s2.latent_mask, s1_obs, r * (1 + h),
                         method=FiSVLA.system1_prefix, rngs=rngs)
    out = model.apply(variables, prefix, model_t, x_t, method=FiSVLA.system1_denoise)
  elif c.variant == "separate_head":
    out = model.apply(variables, s2.cognition, model_t, x_t, method=FiSVLA.separate_head)
  else:
    raise ValueError(f"fast_loss: variant {c.variant!r} has no System 1")
  weight = action_mask.astype(jnp.float32)[:, None, :, None]
  count = jnp.maximum(jnp.sum(action_mask), 1) * r * a
  return jnp.sum(weight * jnp.square(out - target)) / count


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
  c = model_config
  if not _is_traced(batch):
    validate_batch(batch, c)
  if c.variant == "autoregressive" and not c.loss.use_slow:
    raise ValueError("config.model.loss.use_slow=False with variant='autoregressive' leaves "
                     "no loss: the autoregressive baseline learns only from L_slow")
  model = FiSVLA(c)
  variables = {"params": params}
  k_t, k_noise, k_pts2, k_pts1 = jax.random.split(rng, 4)
  s2_obs, s1_obs = batch["s2_obs"], batch["s1_obs"]
  s2 = model.apply(variables, s2_obs, method=FiSVLA.system2, rngs={"points": k_pts2})

  target_mask = s2_obs.get("target_mask", jnp.zeros_like(s2_obs["token_mask"]))
  l_slow, accuracy = slow_loss(s2.logits, s2_obs["tokens"], s2_obs["token_mask"], target_mask,
                               c.action_tokens.n_bins)

  l_fast = jnp.zeros((), jnp.float32)
  if c.variant in ("fis", "separate_head"):
    actions = batch["actions"]
    b, h, a = actions.shape
    r = int(c.diffusion.repeated_diffusion_steps)
    t = jax.random.randint(k_t, (b, r), 0, c.diffusion.num_timesteps)
    noise = jax.random.normal(k_noise, (b, r, h, a), jnp.float32)
    l_fast = fast_loss(params, c, s2, s1_obs, actions, batch["action_mask"], t, noise, k_pts1)
  loss = l_fast
  if c.loss.use_slow:
    loss = loss + c.loss.slow_weight * l_slow
  metrics = {"loss": loss, "l_fast": l_fast, "l_slow": l_slow,
             "action_token_accuracy": accuracy}
  return loss, metrics
