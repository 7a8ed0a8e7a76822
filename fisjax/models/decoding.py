"""Greedy decoding of System 2's action tokens, for any variant (all train System 2's LM head).

The OpenVLA-like baseline executes these tokens (fisjax/models/baselines/autoregressive.py);
for FiS they are what its System 2 would answer, which ``python -m fisjax.eval.offline``
compares with System 1. The KV-cached passes are the backbone's (``VLM.s2_prefill``,
``VLM.s2_decode_step``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
