"""A cheap counter-based PRNG for parameter initialisation only.

Why: XLA on the CPU compiles JAX's threefry random bits slowly, and every parameter initialiser
is one such draw. Measured on our 2 shared cores (jax 0.10.2, ``--xla_cpu_use_fusion_emitters=
false``): one ``jax.random.normal`` compiles in ~0.8 s, twenty of them in one program in 30-180 s,
and ``init`` of the tiny config took 55-75 s to compile, almost all of it random bits ("rbg" was
no better). A few integer multiply/xor/shift rounds per element (the "lowbias32" integer hash of
C. Wellons) compile in milliseconds: the same init compiles in ~9 s, forward pass included.

The bits are statistically fine for initial weights (they pass through Flax's own initialisers:
normal, truncated normal, variance scaling, ...), NOT meant for sampling noise in training or
inference, which keep the user's PRNG. :func:`init_key` turns any user key into a key of this
implementation deterministically, so ``init_params(config, key)`` is reproducible.
"""

from __future__ import annotations

import jax
import jax.extend.random as jex_random
import jax.numpy as jnp
import numpy as np


def _mix(x: jax.Array) -> jax.Array:
  """lowbias32: a bijective uint32 -> uint32 hash with good avalanche."""
  x = x ^ (x >> 16)
  x = x * jnp.uint32(0x7FEB352D)
  x = x ^ (x >> 15)
  x = x * jnp.uint32(0x846CA68B)
  return x ^ (x >> 16)


def _bits32(key: jax.Array, n: int) -> jax.Array:
  counter = jnp.arange(n, dtype=jnp.uint32)
  return _mix(_mix(counter ^ key[0]) + key[1])


def _seed(seed: jax.Array) -> jax.Array:
  s = jnp.asarray(seed).astype(jnp.uint32)
  return jnp.stack([_mix(s ^ jnp.uint32(0x9E3779B9)), _mix(s + jnp.uint32(0x85EBCA6B))])


def _split(key: jax.Array, shape) -> jax.Array:
  n = int(np.prod(shape))
  return _bits32(key ^ jnp.uint32(0x68E31DA4), 2 * n).reshape(tuple(shape) + (2,))


def _fold_in(key: jax.Array, data) -> jax.Array:
  d = jnp.asarray(data).astype(jnp.uint32)
  return jnp.stack([_mix(key[0] ^ _mix(d)), _mix(key[1] + d * jnp.uint32(0x27D4EB2D))])


def _random_bits(key: jax.Array, bit_width: int, shape) -> jax.Array:
  n = int(np.prod(shape))
  if bit_width == 64:
    b = _bits32(key, 2 * n).reshape(n, 2).astype(jnp.uint64)
    return ((b[:, 0] << 32) | b[:, 1]).reshape(shape)
  dtype = {8: jnp.uint8, 16: jnp.uint16, 32: jnp.uint32}[bit_width]
  return (_bits32(key, n) >> (32 - bit_width)).astype(dtype).reshape(shape)


INIT_PRNG = jex_random.define_prng_impl(
    key_shape=(2,), seed=_seed, split=_split, random_bits=_random_bits, fold_in=_fold_in,
    name="fisjax_init_hash", tag="fih")


def init_key(rng: jax.Array) -> jax.Array:
  """A key of the cheap init PRNG derived from any JAX key (typed or raw uint32)."""
  if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
    data = jax.random.key_data(rng)
  else:
    data = jnp.asarray(rng)
  words = data.astype(jnp.uint32).reshape(-1)
  acc = jnp.array([0x243F6A88, 0x85A308D3], jnp.uint32)
  for i in range(words.shape[0]):
    acc = _fold_in(acc, words[i])
  return jax.random.wrap_key_data(acc, impl=INIT_PRNG)
