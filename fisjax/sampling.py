"""Action sampling: System 2 once per n steps, System 1 every step, prefix-cached denoising.

Three pure functions (jit them with the config closed over, e.g.
``jax.jit(functools.partial(system1_fn, model_config=config.model))``):

- :func:`system2_fn` ``(params, model_config, obs, rng=None) -> aux``: the slow VLM pass;
  ``aux = {"latent", "latent_mask"}`` (plus ``"cognition"`` for ``separate_head``) is what
  System 1 needs, to be cached by the runner for ``slow_fast_ratio`` control steps.
- :func:`system1_fn` ``(params, model_config, rng, obs, aux) -> actions [B, H, A]``: System 1's
  prefix ``[latent | image | points | state]`` runs once through the k shared blocks into a KV
  cache; each of the diffusion steps (``diffusion.sampler``, ``diffusion.sample_timesteps``, 4
  DDIM steps by default) then runs only the k blocks on the ``1 + H`` changing tokens.
- :func:`refresh_fn` ``(params, model_config, rng, obs) -> (actions, aux)``: both systems on
  the same observation with the vision towers run once for both (a refreshing control step).
- :func:`sample_actions` ``(params, model_config, rng, obs, latent=None) -> (actions, aux)``:
  :func:`refresh_fn`, or with a previous ``aux`` as ``latent`` System 1 alone.

Actions are normalised (``[-1, 1]`` for the BOUNDS_Q99 dims, as trained); un-normalising,
clipping and binarising the gripper is the policy's job (docs/design.md). No clipping happens
inside the denoising loop (the official code samples with ``clip_denoised=False``).

``variant="autoregressive"``: :func:`system1_fn` is not used; :func:`sample_actions` greedily
decodes ``H * A`` action tokens from System 2 with its KV cache (argmax restricted to the
action-token ids) and maps them back to bin centres. ``variant="separate_head"``: System 1 is the
CogACT-like head on ``aux["cognition"]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax import diffusion
from fisjax.models.fis import FiSVLA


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
    ``{"latent": [B, T2, D], "latent_mask": [B, T2] bool}``, plus ``"cognition"`` [B, D] (the
    final-normed last hidden state) for ``variant="separate_head"``. For ``"fis"`` only blocks
    ``0 .. L-k-1`` run: the latent is all System 1 reads.
  """
  rngs = {"points": rng} if rng is not None else {}
  model = FiSVLA(model_config)
  if model_config.variant == "fis":
    # System 1 reads only the latent: the last k blocks and the LM head are not run.
    latent, latent_mask = model.apply({"params": params}, obs, method=FiSVLA.system2_latent,
                                      rngs=rngs)
    return {"latent": latent, "latent_mask": latent_mask}
  s2 = model.apply({"params": params}, obs, method=FiSVLA.system2, rngs=rngs)
  return {"latent": s2.latent, "latent_mask": s2.latent_mask, "cognition": s2.cognition}


def aux_keys(model_config) -> tuple[str, ...]:
  """The keys of :func:`system2_fn`'s aux: ``cognition`` only for ``separate_head``."""
  extra = ("cognition",) if model_config.variant == "separate_head" else ()
  return ("latent", "latent_mask") + extra


def system1_fn(params, model_config, rng, obs, aux) -> jax.Array:
  """System 1: prefix-cached denoising of an action chunk.

  Args:
    params: model params.
    model_config: ``config.model``.
    rng: PRNG key (initial noise, DDPM / eta > 0 step noise, random point centres).
    obs: System 1's keys (``images``, ``point_cloud``, ``state`` as ``system1_inputs``).
    aux: from :func:`system2_fn` (possibly several control steps old).

  Returns:
    [B, H, A] float32 normalised actions.
  """
  c = model_config
  model = FiSVLA(c)
  variables = {"params": params}
  k_noise, k_pts = jax.random.split(rng)
  b = aux["latent_mask"].shape[0]
  if c.variant == "fis":
    prefix = model.apply(variables, aux["latent"], aux["latent_mask"], obs, 1 + c.action_chunk,
                         method=FiSVLA.system1_prefix, rngs={"points": k_pts})
    return _denoise_on_prefix(params, c, k_noise, prefix, b)
  if c.variant == "separate_head":
    def eps_fn(x_t, model_t):
      return model.apply(variables, aux["cognition"], model_t, x_t,
                         method=FiSVLA.separate_head)
    return _sample(c, eps_fn, k_noise, b)
  raise ValueError("system1_fn: variant 'autoregressive' has no System 1; use "
                   "sample_actions, which decodes System 2's action tokens")


def refresh_fn(params, model_config, rng, obs):
  """System 2 and System 1 on the same observation, in one program: ``(actions, aux)``.

  What a control step that refreshes the latent runs: equal to :func:`system2_fn` then
  :func:`system1_fn` on ``obs`` (``variant="fis"``), but the vision towers and the point
  tokens run once for both systems (``FiSVLA.refresh``). Other variants fall back to the two
  calls.

  Returns:
    (actions [B, H, A] float32 normalised, aux as :func:`system2_fn` returns it).
  """
  c = model_config
  k2, k1 = jax.random.split(rng)
  if c.variant != "fis":
    aux = system2_fn(params, c, obs, k2)
    return system1_fn(params, c, k1, obs, aux), aux
  k_noise, k_pts = jax.random.split(k1)
  latent, latent_mask, prefix = FiSVLA(c).apply(
      {"params": params}, obs, 1 + c.action_chunk, method=FiSVLA.refresh,
      rngs={"points": k_pts})
  actions = _denoise_on_prefix(params, c, k_noise, prefix, latent_mask.shape[0])
  return actions, {"latent": latent, "latent_mask": latent_mask}


def _denoise_on_prefix(params, c, k_noise, prefix, b: int) -> jax.Array:
  model = FiSVLA(c)

  def eps_fn(x_t, model_t):
    return model.apply({"params": params}, prefix, model_t, x_t, method=FiSVLA.system1_denoise)
  return _sample(c, eps_fn, k_noise, b)


def _sample(c, eps_fn, k_noise, b: int) -> jax.Array:
  schedule = sampling_schedule(c)
  clip = float(c.diffusion.get("clip_x0", 0.0))  # runs saved before the field: no clipping
  if not clip >= 0:  # also NaN
    raise ValueError(f"model.diffusion.clip_x0: expected a bound >= 0 (0 = no clipping), got "
                     f"{clip}")
  return diffusion.sample(schedule, eps_fn, k_noise, (b, c.action_chunk, c.action_dim),
                          sampler=c.diffusion.sampler, eta=c.diffusion.ddim_eta,
                          clip_x0=clip if clip > 0 else None,
                          unroll=schedule.num_timesteps <= 10,
                          prediction=prediction_of(c))


def greedy_action_tokens(first_logits, decode, cache, position, n: int, first_id: int,
                         text_steps: int = 0):
  """Greedy decoding until ``n`` action tokens per row, optionally after free text.

  Args:
    first_logits: [B, V] float32 at the last prompt token.
    decode: ``decode(cache, tokens [B], positions [B]) -> (logits [B, V], cache)``.
    cache, position: the prefilled cache and the next position [B] int32.
    n: action tokens to return per row (``action_chunk * action_dim``).
    first_id: the smallest action token id (they are ``first_id .. V-1``).
    text_steps: 0 when the model was trained to emit the action tokens right after the prompt
      (every step is restricted to the action ids: ``n`` steps). Otherwise the model was trained
      on ``prompt, plan, actions`` and may emit up to ``text_steps`` plan tokens first: each
      step is a greedy token over the whole vocabulary, its action ids are collected in order,
      and once a row's remaining steps equal its missing action tokens it is restricted to the
      action ids, so every row has ``n`` of them within ``text_steps + n`` steps. The loop
      stops as soon as every row has them.

  Returns:
    [B, n] int32 action token ids.
  """
  b = first_logits.shape[0]
  budget = text_steps + n

  def pick(logits, count, t):
    restricted = first_id + jnp.argmax(logits[:, first_id:], axis=-1)
    if not text_steps:
      return restricted.astype(jnp.int32)
    free = jnp.argmax(logits, axis=-1)
    forced = budget - t <= n - count  # no room left for text
    return jnp.where(forced, restricted, free).astype(jnp.int32)

  def keep(out, count, token):
    is_action = (token >= first_id) & (count < n)
    slot = jnp.minimum(count, n - 1)
    row = jnp.arange(b)
    out = out.at[row, slot].set(jnp.where(is_action, token, out[row, slot]))
    return out, count + is_action.astype(jnp.int32)

  zero = jnp.zeros((b,), jnp.int32)
  token = pick(first_logits, zero, 0)
  out, count = keep(jnp.zeros((b, n), jnp.int32), zero, token)

  def cond(carry):
    _, _, _, _, count, t = carry
    return (t < budget) & jnp.any(count < n)

  def body(carry):
    cache, token, position, out, count, t = carry
    logits, cache = decode(cache, token, position)
    token = pick(logits, count, t)
    out, count = keep(out, count, token)
    return cache, token, position + 1, out, count, t + 1

  carry = (cache, token, position, out, count, jnp.int32(1))
  _, _, _, out, _, _ = jax.lax.while_loop(cond, body, carry)
  return out


def autoregressive_actions(params, model_config, obs, rng=None) -> jax.Array:
  """Greedy decoding of ``H * A`` action tokens from System 2 (the OpenVLA-like baseline).

  A model trained with the language plan among its targets (``loss.plan_tokens``) writes the
  plan first, as it was trained to, then the action tokens (:func:`greedy_action_tokens`, at
  most ``text.max_len`` plan tokens); otherwise every step is restricted to the action ids.
  Runs one prefill and one-token steps on a fixed-size KV cache.

  Returns:
    [B, H, A] float32 normalised actions (bin centres).
  """
  from fisjax.tokenizers import ActionTokenizer  # pylint: disable=g-import-not-at-top

  c = model_config
  model = FiSVLA(c)
  variables = {"params": params}
  n = c.action_chunk * c.action_dim
  vocab, bins = c.llm.vocab_size, c.action_tokens.n_bins
  text_steps = int(c.text.max_len) if c.loss.get("plan_tokens", False) else 0
  rngs = {"points": rng} if rng is not None else {}
  cache, logits, position = model.apply(variables, obs, text_steps + n, method=FiSVLA.s2_prefill,
                                        rngs=rngs)

  def decode(cache, tokens, positions):
    return model.apply(variables, cache, tokens, positions, method=FiSVLA.s2_decode_step)

  tokens = greedy_action_tokens(logits, decode, cache, position, n, vocab - bins, text_steps)
  tokenizer = ActionTokenizer(vocab, bins, c.action_tokens.low, c.action_tokens.high)
  actions = jnp.asarray(tokenizer.decode(tokens), jnp.float32)
  return actions.reshape(tokens.shape[0], c.action_chunk, c.action_dim)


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
  k2, k1 = jax.random.split(rng)
  if model_config.variant == "autoregressive":
    return autoregressive_actions(params, model_config, obs, k2), {}
  if latent is None:
    return refresh_fn(params, model_config, rng, obs)
  aux = latent
  missing = [k for k in aux_keys(model_config) if k not in aux]
  if missing:
    raise ValueError(f"sample_actions: latent is missing {missing}; pass the aux dict that "
                     "system2_fn / sample_actions returned")
  return system1_fn(params, model_config, k1, obs, aux), aux
