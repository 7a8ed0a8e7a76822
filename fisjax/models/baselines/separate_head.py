"""The CogACT-like baseline: a separate diffusion transformer head on System 2's cognition feature.

System 1 is not part of the VLM here: a small DiT (``diffusion_head``), conditioned on System
2's final, normed hidden state at the last prompt token (``S2Output.cognition``), with in-context
conditioning as CogACT's DiT: one condition token (cognition projection + timestep embedding)
before the H action tokens. Parameters: the backbone's and ``diffusion_head/...``.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from fisjax.models import interface, layers, objectives, sampler, vit
from fisjax.models.vlm import VLM, Obs, S2Output


class DiffusionHead(nn.Module):
  """CogACT-style diffusion transformer head (the ``separate_head`` baseline).

  ``[cond_proj(cognition) + timestep_embed(t) | action_embed(x_t)] + pos_embed`` -> ``depth``
  bidirectional pre-LN blocks -> LayerNorm -> ``out`` (zero-initialised) at the action tokens.
  """
  config: Any  # config.model.separate_head
  action_dim: int
  action_chunk: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, cognition, timesteps, noisy_actions):
    c = self.config
    cond = (layers.dense(c.width, self.dtype, "cond_proj")(cognition)
            + layers.TimestepEmbed(c.width, self.dtype, name="timestep_embed")(timesteps))
    x = layers.dense(c.width, self.dtype, "action_embed")(noisy_actions)
    x = jnp.concatenate([cond[:, None].astype(self.dtype), x], axis=1)
    pos = self.param("pos_embed", nn.initializers.normal(0.02),
                     (1, self.action_chunk + 1, c.width), jnp.float32)
    x = x + pos.astype(self.dtype)
    for i in range(c.depth):
      x = vit.ViTBlock(c.width, c.heads, c.mlp_dim, "gelu", 1e-6, None, self.dtype,
                       name=f"block_{i}")(x)
    x = layers.layer_norm(1e-6, self.dtype, "norm")(x[:, 1:])
    return layers.dense(self.action_dim, self.dtype, "out", zero=True)(x).astype(jnp.float32)



class SeparateHeadVLA(VLM):
  """The backbone plus the CogACT-like ``diffusion_head``."""

  def setup(self):
    super().setup()
    c = self.config
    self.diffusion_head = DiffusionHead(c.separate_head, c.action_dim, c.action_chunk,
                                        self.dtype)

  def separate_head(self, cognition: Float[Array, "b d"], timesteps,
                    noisy_actions: Float[Array, "b ... a"]) -> Float[Array, "b ... a"]:
    """CogACT-like head: [B, D], [B] (or [B, R]), [B, (R,) H, A] -> eps of the same shape."""
    single = noisy_actions.ndim == 3
    if single:
      timesteps, noisy_actions = timesteps[:, None], noisy_actions[:, None]
    b, r = noisy_actions.shape[:2]
    cog = jnp.repeat(cognition, r, axis=0)
    eps = self.diffusion_head(cog, timesteps.reshape(-1),
                              noisy_actions.reshape((b * r,) + noisy_actions.shape[2:]))
    eps = eps.reshape(noisy_actions.shape)
    return eps[:, 0] if single else eps


  def init_all(self, obs, timesteps, noisy_actions):
    """Runs every part the baseline uses, so ``init`` creates all parameters."""
    return self.separate_head(self.system2(obs).cognition, timesteps, noisy_actions)


@interface.register
class SeparateHead(interface.Variant):
  """CogACT-like: System 1 is a separate diffusion head on System 2's cognition feature."""
  name = "separate_head"
  module_cls = SeparateHeadVLA
  system1_reads_obs = False

  def aux_keys(self) -> tuple[str, ...]:
    return ("latent", "latent_mask", "cognition")

  def fast_loss(self, params, s2: S2Output, s1_obs: Obs, actions, action_mask, t, noise,
                rng_points=None) -> jax.Array:
    del s1_obs, rng_points  # the head reads only System 2's cognition feature

    def predict(x_t, model_t):
      return self.apply(params, s2.cognition, model_t, x_t, method=SeparateHeadVLA.separate_head)
    return objectives.denoising_loss(self.config, predict, actions, action_mask, t, noise)

  def system2(self, params, obs: Obs, rng: jax.Array | None = None) -> interface.Aux:
    return self.aux_of(self.teacher_forced(params, obs, rng))

  def system1(self, params, obs: Obs, aux: interface.Aux, rng: jax.Array) -> interface.Chunk:
    del obs  # the head reads only the cached cognition feature
    k_noise, _ = jax.random.split(rng)

    def eps_fn(x_t, model_t):
      return self.apply(params, aux["cognition"], model_t, x_t,
                        method=SeparateHeadVLA.separate_head)
    return sampler.sample_chunk(self.config, eps_fn, k_noise, aux["latent_mask"].shape[0])
