"""The tiny model over-fits one fixed batch: L_fast falls at least 10x (issue 2).

The real train step (fisjax/training: fis_loss, AdamW, clipping, warmup + cosine) on configs/tiny.py
at the test's micro sizes (tests/_model_testing.py) and one fixed batch of the data contract.
"Fixed" includes the loss's randomness (diffusion timesteps and noise): the batch is then a
fixed regression problem that a model which learns must drive far below its initial ~1 (an
action head that predicts eps = 0 scores E[eps^2] = 1). Measured on 2 CPU cores: 10x in about
60 steps (then on to ~1e-7). With fresh noise and timesteps every step, as in training, the same
run only reaches ~2x in 300 steps (~0.45): eps-prediction at small t needs the memorised action
to a precision of sqrt(1 - alpha_bar_t), which takes far longer. Stops once 10x is reached.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from _model_testing import micro_config, random_batch
from _policy_fixtures import fast_jit
from fisjax import losses
from fisjax.models import fis
from fisjax.training import optimizer as optimizer_lib
from fisjax.training import sharding, train_step

MAX_STEPS = 300
WINDOW = 5  # steps averaged on each side


@pytest.mark.slow
def test_tiny_overfits_one_batch():
  config = micro_config()
  for k, v in {"steps": MAX_STEPS, "warmup_steps": 10, "learning_rate": 3e-3,
               "ema_decay": 0.0}.items():
    config.train[k] = v
  mesh = sharding.make_mesh(config.train.mesh)
  optimizer = optimizer_lib.make_optimizer(config.train)
  def fixed_noise_loss(params, model_config, batch, rng):
    del rng  # the same timesteps and noise every step: part of the fixed batch
    return losses.fis_loss(params, model_config, batch, jax.random.PRNGKey(1))

  step = fast_jit(train_step.make_train_step(config, fixed_noise_loss, optimizer, mesh))
  state = fast_jit(lambda r: train_step.init_train_state(config, fis.init_params, optimizer, r))(
      jax.random.PRNGKey(0))
  batch = random_batch(config.model, 4, seed=0)
  history = []
  for i in range(MAX_STEPS):
    state, metrics = step(state, batch)
    history.append(float(metrics["l_fast"]))
    if i >= 2 * WINDOW and np.mean(history[-WINDOW:]) * 10 <= np.mean(history[:WINDOW]):
      break
  first, last = np.mean(history[:WINDOW]), np.mean(history[-WINDOW:])
  print(f"\nL_fast {first:.4f} (first {WINDOW} steps) -> {last:.4f} (steps "
        f"{len(history) - WINDOW + 1}-{len(history)}): {first / last:.1f}x in {len(history)} steps")
  assert first > 0.5  # the untrained head really starts near E[eps^2] = 1
  assert last * 10 <= first, f"L_fast fell only {first / last:.1f}x in {MAX_STEPS} steps"
