"""The OpenVLA-like baseline: no System 1; actions are System 2's discretised action tokens.

Trained with ``L_slow`` alone; at inference the action tokens are decoded greedily with the KV
cache (:meth:`fisjax.models.interface.Variant.decode_actions`), after the language plan when it
was trained with one, and mapped back to bin centres. Parameters: the backbone's alone.
"""

from __future__ import annotations

import jax

from fisjax.models import interface
from fisjax.models.vlm import VLM, Obs


@interface.register
class Autoregressive(interface.Variant):
  """OpenVLA-like: System 2 decodes ``H * A`` action tokens; nothing is cached between calls."""
  name = "autoregressive"
  module_cls = VLM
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
