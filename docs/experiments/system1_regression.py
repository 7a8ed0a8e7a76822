"""System 1 trained as a plain regression or a classification: what slows its fit?

    python docs/experiments/system1_regression.py train VARIANT --config configs/tiny.py ...
    python docs/experiments/system1_regression.py moves RUN_DIR

``train VARIANT``: train.py with one of the study's variants (``--config.model.variant=VARIANT``
is added). Diagnostics, never recipes: their samplers are not what they were trained for.

- ``fis_regression``: FiS with every L_fast draw at t = T-1 with zero noise, so System 1's action
  tokens carry no noise (x_t = sqrt(abar_{T-1}) x0, 5e-4 x0) and L_fast is the MSE of its x0
  estimate, a deterministic regression through the same blocks and head.
- ``fis_binned``: the same noise-free tokens, but System 1's head gives logits over the 255 bins
  of System 2's action tokens for each action dimension, and L_fast is their cross entropy
  against the clean action's bin (the objective of L_slow); it acts with the argmax bin's
  centre. Only the objective differs from ``fis_regression``.

``moves``: System 1's translation error on the run's own training batches by sub-task and move
length, as ``system1_diagnostics.py moves``, with System 1's output taken the way the run was
trained: its x0 estimate at t = T-1 from x_t = 0 for ``fis_regression``, the ddim4 sample for
FiS.
"""
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import system1_diagnostics

from fisjax import tokenizers
from fisjax.models import fis, interface, layers, vlm


@interface.register
class FiSRegression(fis.FiS):
  """FiS whose L_fast regresses the clean action from noise-free action tokens (module doc)."""
  name = "fis_regression"

  def fast_loss(self, params, s2, s1_obs, actions, action_mask, t, noise, rng_points=None):
    last = self.config.diffusion.num_timesteps - 1
    return super().fast_loss(params, s2, s1_obs, actions, action_mask, jnp.full_like(t, last),
                             jnp.zeros_like(noise), rng_points)

  def _noise_free_head(self, params, prefix, batch):
    """[B, H, head width] System 1's head on noise-free action tokens (x_t = 0, t = T-1)."""
    c = self.config
    x = jnp.zeros((batch, 1, c.action_chunk, c.action_dim), jnp.float32)
    t = jnp.full((batch, 1), c.diffusion.num_timesteps - 1, jnp.int32)
    return self.apply(params, prefix, t, x, method=fis.FiSVLA.system1_denoise)[:, 0]

  def _denoise(self, params, prefix, rng, batch):
    """The x0 estimate at t = T-1 from noise-free tokens (what L_fast trained), for system1
    and refresh alike."""
    del rng
    return self._noise_free_head(params, prefix, batch)


class FiSBinnedVLA(fis.FiSVLA):
  """FiS's module with an action head of ``action_dim x 255`` bin logits."""

  def setup(self):
    vlm.VLM.setup(self)  # the backbone; System 1's own parts below, its head wider
    c = self.config
    d, act = c.llm.width, c.get("s1_act", "gelu")
    self.timestep_embed = layers.TimestepEmbed(d, self.dtype)
    self.action_embed = layers.MLP((d, d), act=act, dtype=self.dtype)
    self.action_head = layers.MLP((d, c.action_dim * (c.action_tokens.n_bins - 1)), act=act,
                                  dtype=self.dtype, zero_last=True)


@interface.register
class FiSBinned(FiSRegression):
  """Noise-free System 1 trained by cross entropy over action bins (module doc)."""
  name = "fis_binned"
  module_cls = FiSBinnedVLA

  def _bins(self):
    c = self.config.action_tokens
    return tokenizers.ActionTokenizer(self.config.llm.vocab_size, c.n_bins, c.low, c.high)

  def _logits(self, params, prefix, batch):
    """[B, H, A, 255] float32 bin logits of the noise-free tokens."""
    c = self.config
    return self._noise_free_head(params, prefix, batch).reshape(
        batch, c.action_chunk, c.action_dim, -1)

  def fast_loss(self, params, s2, s1_obs, actions, action_mask, t, noise, rng_points=None):
    del t, noise
    c, bins = self.config, self._bins()
    b = actions.shape[0]
    prefix = self.apply(params, s2.latent, s2.latent_mask, s1_obs, 1 + c.action_chunk,
                        method=fis.FiSVLA.system1_prefix, rng=rng_points)
    logp = jax.nn.log_softmax(self._logits(params, prefix, b), axis=-1)
    edges = jnp.asarray(bins.bins, jnp.float32)
    target = jnp.clip(jnp.searchsorted(edges, jnp.clip(actions, bins.low, bins.high),
                                       side="right") - 1, 0, bins.n_bins - 2)
    nll = -jnp.take_along_axis(logp, target[..., None], axis=-1)[..., 0]
    weight = action_mask.astype(jnp.float32)[..., None]
    return jnp.sum(weight * nll) / (jnp.maximum(jnp.sum(action_mask), 1) * c.action_dim)

  def _denoise(self, params, prefix, rng, batch):
    del rng
    centres = jnp.asarray(self._bins().bin_centres)
    return centres[jnp.argmax(self._logits(params, prefix, batch), axis=-1)]


if __name__ == "__main__":
  if sys.argv[1] == "train":
    sys.argv = ["train.py", *sys.argv[3:], f"--config.model.variant={sys.argv[2]}"]
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "..", "..", "train.py"),
                   run_name="__main__")
  else:
    from fisjax.inference import policy as policy_lib
    system1_diagnostics.moves(policy_lib.load_policy(sys.argv[2]))
