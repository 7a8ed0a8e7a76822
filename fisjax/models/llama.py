"""LLaMA-2 in Flax: blocks that can run any range ``[a, b)``, with a fixed-shape KV cache.

Written to equal Hugging Face's ``LlamaForCausalLM`` after weight mapping (issue 6 tests it):
RMSNorm (float32 statistics), rotary position embeddings in HF's ``rotate_half`` convention
(the two halves of each head, not interleaved pairs), SwiGLU MLP ``down(silu(gate(x)) * up(x))``,
causal attention with optional grouped-query heads (``kv_heads``), no biases anywhere.

Blocks are separate submodules ``block_{i}`` run by a Python loop, not ``nn.scan``: DESIGN.md
section 7 measured a scan over layers at 1.8x the time of unrolled layers at batch 1 on the GPU,
and System 1 needs to run blocks ``L-k .. L-1`` on their own.

Parameter names (what the weight converters map onto; Dense kernels are ``[in, out]``, the
transpose of torch's ``weight``)::

    embed/embedding                     [V, D]        model.embed_tokens.weight
    block_{i}/attn_norm/scale           [D]           layers.i.input_layernorm.weight
    block_{i}/attn/{q,k,v,o}/kernel     [D, N*Hd] ... layers.i.self_attn.{q,k,v,o}_proj.weight
    block_{i}/mlp_norm/scale            [D]           layers.i.post_attention_layernorm.weight
    block_{i}/mlp/{gate,up,down}/kernel               layers.i.mlp.{gate,up,down}_proj.weight
    final_norm/scale                    [D]           model.norm.weight
    lm_head/kernel                      [D, V]        lm_head.weight

Masks are boolean ``[B, T, S]`` ("query i may read key j"; see :mod:`fisjax.models.layers`);
positions are int32 ``[B, T]`` (RoPE angles), given by the caller, so that a sequence with
padding in the middle (System 1's latent) can keep contiguous positions.

KV cache (:class:`KVCache`): per block of the range, key/value buffers ``[B, S, K, Hd]`` of a
fixed size ``S``; a call with a cache writes its ``T`` new keys/values into slots
``[index, index + T)`` (``lax.dynamic_update_slice``, so shapes never change and everything
jits) and attends over the whole buffer under the caller's mask. Prefill = a call on an empty
cache at index 0; extend = a later call at the returned index. Keys carry their RoPE rotation.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from fisjax.models import layers


class KVCache(NamedTuple):
  """Keys and values of blocks ``[start, end)`` of the LLM, for a fixed number of slots.

  Attributes:
    k: tuple (one per block of the range) of [B, S, K, Hd] rotated keys (compute dtype).
    v: tuple of [B, S, K, Hd] values.
    valid: [B, S] bool, True on slots that hold a real (non-padding) token.
    index: int32 scalar, the next slot to write.
  """
  k: tuple
  v: tuple
  valid: jax.Array
  index: jax.Array

  @property
  def size(self) -> int:
    return self.valid.shape[1]


def init_cache(llm_config, batch: int, size: int, num_blocks: int, dtype) -> KVCache:
  """An empty cache of ``size`` slots for ``num_blocks`` blocks of ``llm_config``."""
  hd = llm_config.width // llm_config.heads
  shape = (batch, size, llm_config.kv_heads, hd)
  zeros = tuple(jnp.zeros(shape, dtype) for _ in range(num_blocks))
  return KVCache(k=zeros, v=zeros, valid=jnp.zeros((batch, size), bool),
                 index=jnp.zeros((), jnp.int32))


def cache_mask(cache_valid: jax.Array, index, num_new: int) -> jax.Array:
  """Causal mask of ``num_new`` queries written at slot ``index`` over a cache's slots.

  Args:
    cache_valid: [B, S] validity of the slots AFTER the new tokens were written.
    index: slot of the first new token.
    num_new: T.

  Returns:
    [B, T, S] bool: query i (slot index + i) sees valid slots j <= index + i.
  """
  slots = jnp.arange(cache_valid.shape[1])
  query_slots = index + jnp.arange(num_new)
  return (slots[None, :] <= query_slots[:, None])[None] & cache_valid[:, None, :]


def rotary(x: jax.Array, positions: jax.Array, theta: float) -> jax.Array:
  """Rotary position embedding, HF convention (``x * cos + rotate_half(x) * sin``).

  Args:
    x: [B, T, N, Hd] queries or keys.
    positions: [B, T] int32.
    theta: RoPE base (10000 for LLaMA-2).

  Returns:
    [B, T, N, Hd] in the dtype of ``x``; angles are computed in float32.
  """
  hd = x.shape[-1]
  inv_freq = 1.0 / (theta ** (jnp.arange(0, hd, 2, dtype=jnp.float32) / hd))
  angles = positions.astype(jnp.float32)[..., None] * inv_freq  # [B, T, Hd/2]
  angles = jnp.concatenate([angles, angles], axis=-1)[:, :, None, :]  # [B, T, 1, Hd]
  cos, sin = jnp.cos(angles).astype(x.dtype), jnp.sin(angles).astype(x.dtype)
  x1, x2 = x[..., : hd // 2], x[..., hd // 2:]
  return x * cos + jnp.concatenate([-x2, x1], axis=-1) * sin


class LlamaAttention(nn.Module):
  """Causal (masked) self-attention with RoPE and grouped-query heads. Params ``q, k, v, o``."""
  width: int
  heads: int
  kv_heads: int
  rope_theta: float
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, positions, mask, kv=None, index=None):
    b, t, _ = x.shape
    hd = self.width // self.heads
    q = layers.dense(self.heads * hd, self.dtype, "q", use_bias=False)(x)
    k = layers.dense(self.kv_heads * hd, self.dtype, "k", use_bias=False)(x)
    v = layers.dense(self.kv_heads * hd, self.dtype, "v", use_bias=False)(x)
    q = rotary(q.reshape(b, t, self.heads, hd), positions, self.rope_theta)
    k = rotary(k.reshape(b, t, self.kv_heads, hd), positions, self.rope_theta)
    v = v.reshape(b, t, self.kv_heads, hd)
    if kv is not None:
      k_buf, v_buf = kv
      k = jax.lax.dynamic_update_slice_in_dim(k_buf, k.astype(k_buf.dtype), index, axis=1)
      v = jax.lax.dynamic_update_slice_in_dim(v_buf, v.astype(v_buf.dtype), index, axis=1)
    out = layers.attention(q, k.astype(q.dtype), v.astype(q.dtype), mask)
    out = layers.dense(self.width, self.dtype, "o", use_bias=False)(out.reshape(b, t, -1))
    return out, (k, v)


class LlamaBlock(nn.Module):
  """``h = x + attn(attn_norm(x)); out = h + mlp(mlp_norm(h))``."""
  config: object  # config.model.llm
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, positions, mask, kv=None, index=None):
    c = self.config
    h = layers.RMSNorm(c.norm_eps, self.dtype, name="attn_norm")(x)
    h, kv = LlamaAttention(c.width, c.heads, c.kv_heads, c.rope_theta, self.dtype,
                           name="attn")(h, positions, mask, kv, index)
    x = x + h
    h = layers.RMSNorm(c.norm_eps, self.dtype, name="mlp_norm")(x)
    return x + SwiGLU(c.mlp_dim, c.width, self.dtype, name="mlp")(h), kv


class SwiGLU(nn.Module):
  """``down(silu(gate(x)) * up(x))``, no biases. Params ``gate, up, down``."""
  hidden: int
  width: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    gate = layers.dense(self.hidden, self.dtype, "gate", use_bias=False)(x)
    up = layers.dense(self.hidden, self.dtype, "up", use_bias=False)(x)
    return layers.dense(self.width, self.dtype, "down", use_bias=False)(nn.silu(gate) * up)


class Llama(nn.Module):
  """The LLaMA-2 decoder: ``embed``, ``block_{0..depth-1}``, ``final_norm``, ``lm_head``.

  Methods (all pure; call through ``apply(..., method=...)`` or from a parent module):
    embed_tokens(tokens [B, L] int32) -> [B, L, D]
    run_blocks(x, positions, mask, start, end, cache=None) -> (x, cache)
    logits(x [B, T, D]) -> [B, T, V] float32 (final norm, then the LM head)
    normed(x) -> final_norm(x)
    __call__(tokens, token_mask) -> logits of the plain language model (for parity tests)
  """
  config: object  # config.model.llm
  dtype: jnp.dtype = jnp.float32

  def setup(self):
    c = self.config
    self.embed = nn.Embed(c.vocab_size, c.width, dtype=self.dtype, param_dtype=jnp.float32,
                          embedding_init=nn.initializers.normal(0.02))
    block = layers.remat_block(LlamaBlock, c)  # config.train.remat (fisjax/training)
    for i in range(c.depth):
      setattr(self, f"block_{i}", block(c, self.dtype))
    self.final_norm = layers.RMSNorm(c.norm_eps, self.dtype)
    self.lm_head = layers.dense(c.vocab_size, self.dtype, None, use_bias=False)

  def embed_tokens(self, tokens: jax.Array) -> jax.Array:
    return self.embed(tokens)

  def run_blocks(self, x: jax.Array, positions: jax.Array, mask: jax.Array, start: int,
                 end: int, cache: KVCache | None = None):
    """Runs blocks ``start .. end-1`` on hidden states ``x``.

    Args:
      x: [B, T, D] hidden states entering block ``start``.
      positions: [B, T] int32 RoPE positions.
      mask: [B, T, T] bool without a cache; [B, T, S] over the cache slots with one (use
        :func:`cache_mask` or a custom one; the slots being written count as keys).
      start, end: the block range (Python ints).
      cache: optional :class:`KVCache` for exactly ``end - start`` blocks.

    Returns:
      (x [B, T, D] leaving block ``end - 1``, the updated cache or None).
    """
    if not 0 <= start <= end <= self.config.depth:
      raise ValueError(f"block range [{start}, {end}) outside 0..{self.config.depth}")
    if cache is not None and len(cache.k) != end - start:
      raise ValueError(f"cache holds {len(cache.k)} blocks, range [{start}, {end}) has "
                       f"{end - start}")
    ks, vs = [], []
    for j, i in enumerate(range(start, end)):
      kv = None if cache is None else (cache.k[j], cache.v[j])
      index = None if cache is None else cache.index
      x, (k, v) = getattr(self, f"block_{i}")(x, positions, mask, kv, index)
      ks.append(k)
      vs.append(v)
    if cache is None:
      return x, None
    return x, KVCache(k=tuple(ks), v=tuple(vs), valid=cache.valid,
                      index=cache.index + x.shape[1])

  def normed(self, x: jax.Array) -> jax.Array:
    return self.final_norm(x)

  def logits(self, x: jax.Array) -> jax.Array:
    return self.lm_head(self.final_norm(x)).astype(jnp.float32)

  def __call__(self, tokens: jax.Array, token_mask: jax.Array | None = None) -> jax.Array:
    """The plain causal LM: [B, L] tokens -> [B, L, V] next-token logits (positions 0..L-1)."""
    b, t = tokens.shape
    valid = jnp.ones((b, t), bool) if token_mask is None else token_mask
    positions = jnp.broadcast_to(jnp.arange(t, dtype=jnp.int32), (b, t))
    x, _ = self.run_blocks(self.embed_tokens(tokens), positions, layers.causal_mask(valid), 0,
                           self.config.depth)
    return self.logits(x)


def write_valid(cache: KVCache, new_valid: jax.Array) -> KVCache:
  """Marks the validity of ``T`` tokens about to be written at ``cache.index``."""
  valid = jax.lax.dynamic_update_slice_in_dim(cache.valid, new_valid, cache.index, axis=1)
  return cache._replace(valid=valid)
