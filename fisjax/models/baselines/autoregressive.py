"""The OpenVLA-like baseline: no System 1; actions are System 2's discretised action tokens.

Trained with ``L_slow`` alone; at inference the action tokens are decoded greedily with the KV
cache (:meth:`AutoregressiveVLA.s2_prefill`, :meth:`AutoregressiveVLA.s2_decode_step`), after
the language plan when it was trained with one, and mapped back to bin centres. Parameters: the
backbone's alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax import tokenizers
from fisjax.models import interface, llama
from fisjax.models.vlm import VLM, Obs, _ones_bool


class AutoregressiveVLA(VLM):
  """The backbone with a KV-cached greedy decoder for System 2's tokens."""

  def s2_prefill(self, obs, decode_len: int):
    """System 2 on the prompt with a KV cache of all blocks and ``decode_len`` free slots.

    Returns:
      (cache, logits [B, V] float32 at the last prompt token, position [B] int32 of the next
      token, which goes into slot ``T2`` of the cache).
    """
    c = self.config
    x, valid, positions, _ = self._s2_sequence(obs)
    b, t2 = valid.shape
    cache = llama.init_cache(c.llm, b, t2 + decode_len, c.llm.depth, self.dtype)
    cache = llama.write_valid(cache, valid)
    h, cache = self.llm.run_blocks(x, positions, llama.cache_mask(cache.valid, 0, t2), 0,
                                   c.llm.depth, cache)
    n_valid = jnp.sum(valid, axis=1).astype(jnp.int32)
    last = jnp.take_along_axis(h, (n_valid - 1)[:, None, None], axis=1)
    return cache, self.llm.logits(last)[:, 0], n_valid

  def s2_decode_step(self, cache, tokens, positions):
    """One greedy-decoding step: tokens [B] int32 at positions [B] -> (logits [B, V], cache)."""
    c = self.config
    b = tokens.shape[0]
    x = self.llm.embed_tokens(tokens[:, None]).astype(self.dtype)
    cache = llama.write_valid(cache, _ones_bool(b, 1))
    h, cache = self.llm.run_blocks(x, positions[:, None], llama.cache_mask(cache.valid,
                                                                           cache.index, 1),
                                   0, c.llm.depth, cache)
    return self.llm.logits(h)[:, 0], cache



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


@interface.register
class Autoregressive(interface.Variant):
  """OpenVLA-like: System 2 decodes ``H * A`` action tokens; nothing is cached between calls."""
  name = "autoregressive"
  module_cls = AutoregressiveVLA
  has_system1 = False
  system1_reads_obs = False

  def aux_keys(self) -> tuple[str, ...]:
    return ()

  def loss(self, params, batch, rng):
    if not self.config.loss.use_slow:
      raise ValueError("config.model.loss.use_slow=False with variant='autoregressive' leaves "
                       "no loss: the autoregressive baseline learns only from L_slow")
    return super().loss(params, batch, rng)

  def system2(self, params, obs: Obs, rng: jax.Array | None = None) -> interface.Aux:
    del params, obs, rng  # the decoder runs in system1: there is no latent to cache
    return {}

  def system1(self, params, obs: Obs, aux: interface.Aux, rng: jax.Array) -> interface.Chunk:
    del aux
    return self.decode_actions(params, obs, rng)

  def refresh(self, params, obs: Obs, rng: jax.Array) -> tuple[interface.Chunk, interface.Aux]:
    return self.decode_actions(params, obs, rng), {}

  def decode_actions(self, params, obs: Obs, rng: jax.Array | None = None) -> interface.Chunk:
    """Greedy decoding of ``H * A`` action tokens from System 2.

    A model trained with the language plan among its targets (``loss.plan_tokens``) writes the
    plan first, as it was trained to, then the action tokens (:func:`greedy_action_tokens`, at
    most ``text.max_len`` plan tokens); otherwise every step is restricted to the action ids.
    Runs one prefill and one-token steps on a fixed-size KV cache.

    Returns:
      [B, H, A] float32 normalised actions (bin centres).
    """
    c = self.config
    n = c.action_chunk * c.action_dim
    vocab, bins = c.llm.vocab_size, c.action_tokens.n_bins
    text_steps = int(c.text.max_len) if c.loss.get("plan_tokens", False) else 0
    cache, logits, position = self.apply(params, obs, text_steps + n,
                                         method=AutoregressiveVLA.s2_prefill, rng=rng)

    def decode(cache, tokens, positions):
      return self.apply(params, cache, tokens, positions,
                        method=AutoregressiveVLA.s2_decode_step)

    tokens = greedy_action_tokens(logits, decode, cache, position, n, vocab - bins, text_steps)
    tokenizer = tokenizers.ActionTokenizer(vocab, bins, c.action_tokens.low, c.action_tokens.high)
    actions = jnp.asarray(tokenizer.decode(tokens), jnp.float32)
    return actions.reshape(tokens.shape[0], c.action_chunk, c.action_dim)
