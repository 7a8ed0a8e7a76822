"""fisjax.models.layers.Dense against flax's Dense and a float64 NumPy reference."""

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
  loss = lambda m: lambda p: jnp.sum(jnp.sin(m.apply(p, x)))
  for a, b in zip(jax.tree.leaves(jax.grad(loss(ours))(params)),
                  jax.tree.leaves(jax.grad(loss(theirs))(params))):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
