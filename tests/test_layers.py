"""fisjax.models.layers: the 2-D Dense and the CPU attention core against independent references."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fisjax.models import layers


@pytest.mark.parametrize("shape", [(8,), (5, 8), (3, 5, 8), (2, 3, 5, 8)])
def test_dense_matches_flax_dense(shape):
  x = jax.random.normal(jax.random.PRNGKey(0), shape)
  ours, theirs = layers.Dense(4), nn.Dense(4)
  params = theirs.init(jax.random.PRNGKey(1), x)
  assert jax.tree.structure(ours.init(jax.random.PRNGKey(1), x)) == jax.tree.structure(params)
  y = ours.apply(params, x)
  assert y.shape == (*shape[:-1], 4)
  x64 = np.asarray(x, np.float64)
  kernel = np.asarray(params["params"]["kernel"], np.float64)
  bias = np.asarray(params["params"]["bias"], np.float64)
  np.testing.assert_allclose(y, x64 @ kernel + bias, rtol=1e-5, atol=1e-6)
  # Same gradients as flax's Dense (the reshape only changes which matmul XLA is given).
  loss = lambda m: lambda p: jnp.sum(jnp.sin(m.apply(p, x)))  # noqa: E731
  for a, b in zip(jax.tree.leaves(jax.grad(loss(ours))(params)),
                  jax.tree.leaves(jax.grad(loss(theirs))(params))):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def _attention_f64(q, k, v, mask):
  """Softmax attention in float64 NumPy, one head at a time; GQA by head index // group."""
  q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
  b, t, n, hd = q.shape
  group = n // k.shape[2]
  out = np.zeros((b, t, n, hd))
  for i in range(b):
    for h in range(n):
      logits = q[i, :, h] @ k[i, :, h // group].T / np.sqrt(hd)
      if mask is not None:
        logits = np.where(mask[i], logits, -1e30)
      w = np.exp(logits - logits.max(-1, keepdims=True))
      out[i, :, h] = (w / w.sum(-1, keepdims=True)) @ v[i, :, h // group]
  return out


@pytest.mark.parametrize("heads,kv_heads", [(4, 4), (4, 2), (3, 1)])
def test_heads_major_attention_matches_float64_reference(heads, kv_heads):
  ks = jax.random.split(jax.random.PRNGKey(2), 4)
  q = jax.random.normal(ks[0], (2, 6, heads, 8))
  k = jax.random.normal(ks[1], (2, 7, kv_heads, 8))
  v = jax.random.normal(ks[2], (2, 7, kv_heads, 8))
  mask = np.array(jax.random.bernoulli(ks[3], 0.6, (2, 6, 7)))
  mask[0, 0] = False  # a query that sees nothing: a uniform average, not NaN
  for m in (mask, None):
    out = layers._heads_major_attention(q, k, v, None if m is None else jnp.asarray(m))
    assert out.shape == q.shape and out.dtype == q.dtype
    np.testing.assert_allclose(out, _attention_f64(q, k, v, m), rtol=1e-5, atol=1e-5)
  # Gradients as jax.nn.dot_product_attention's XLA path (what the GPU uses).
  m4 = jnp.asarray(mask)[:, None]
  ours = jax.grad(lambda *a: jnp.sum(jnp.sin(layers._heads_major_attention(*a, jnp.asarray(mask)))),
                  argnums=(0, 1, 2))(q, k, v)
  ref = jax.grad(lambda *a: jnp.sum(jnp.sin(jax.nn.dot_product_attention(*a, mask=m4))),
                 argnums=(0, 1, 2))(q, k, v)
  for a, b in zip(ours, ref):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_heads_major_attention_bfloat16_keeps_dtype():
  q = jax.random.normal(jax.random.PRNGKey(3), (1, 5, 2, 16)).astype(jnp.bfloat16)
  out = layers._heads_major_attention(q, q, q, None)
  assert out.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(out, np.float32), _attention_f64(q, q, q, None),
                             rtol=0.05, atol=0.05)
