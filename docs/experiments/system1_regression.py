"""System 1 trained as a plain regression: does the noise in its action tokens slow its fit?

    python docs/experiments/system1_regression.py train --config configs/tiny.py --workdir DIR ...
    python docs/experiments/system1_regression.py moves RUN_DIR

``train``: train.py with the study's variant ``fis_regression`` (``--config.model.variant=
fis_regression`` is added): FiS with every L_fast draw at t = T-1 with zero noise, so System 1's
action tokens carry no noise (x_t = sqrt(abar_{T-1}) x0, 5e-4 x0) and L_fast is the MSE of its
x0 estimate, a deterministic regression through the same blocks and head. A diagnostic, never
a recipe: its sampler is not what it was trained for.

``moves``: System 1's translation error on the run's own training batches by sub-task and move
length, as ``system1_diagnostics.py moves``, with System 1's output taken the way the run was
trained: its x0 estimate at t = T-1 from x_t = 0 for ``fis_regression``, the ddim4 sample for
FiS.
"""
import os
import sys

import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import system1_diagnostics

from fisjax.models import fis, interface


@interface.register
class FiSRegression(fis.FiS):
  """FiS whose L_fast regresses the clean action from noise-free action tokens (module doc)."""
  name = "fis_regression"

  def fast_loss(self, params, s2, s1_obs, actions, action_mask, t, noise, rng_points=None):
    last = self.config.diffusion.num_timesteps - 1
    return super().fast_loss(params, s2, s1_obs, actions, action_mask, jnp.full_like(t, last),
                             jnp.zeros_like(noise), rng_points)

  def _denoise(self, params, prefix, rng, batch):
    """The x0 estimate at t = T-1 from noise-free tokens (what L_fast trained), for system1
    and refresh alike."""
    del rng
    c = self.config
    x = jnp.zeros((batch, 1, c.action_chunk, c.action_dim), jnp.float32)
    t = jnp.full((batch, 1), c.diffusion.num_timesteps - 1, jnp.int32)
    return self.apply(params, prefix, t, x, method=fis.FiSVLA.system1_denoise)[:, 0]


if __name__ == "__main__":
  if sys.argv[1] == "train":
    sys.argv = ["train.py", *sys.argv[2:], "--config.model.variant=fis_regression"]
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "..", "..", "train.py"),
                   run_name="__main__")
  else:
    from fisjax.inference import policy as policy_lib
    system1_diagnostics.moves(policy_lib.load_policy(sys.argv[2]))
