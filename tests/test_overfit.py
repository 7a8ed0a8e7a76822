"""The tiny model over-fits one fixed batch: L_fast falls at least 10x (issue 2).

The real train step (fisjax/training: fis_loss, AdamW, clipping, warmup + cosine) on configs/tiny.py
at the test's micro sizes (tests/_model_testing.py) and one fixed batch of the data contract, with
FRESH diffusion timesteps and noise at every step, as in training. The untrained action head
predicts eps ~ 0 and scores E[eps^2] ~ 1; a model that memorises the batch drives L_fast towards
0, but only slowly: eps-prediction at small t needs the memorised action to a precision of
sqrt(1 - alpha_bar_t). What makes it fast is the official recipe's own knob,
``repeated_diffusion_steps`` (noise draws per sample and step): measured on 2 CPU cores at
lr 3e-3, L_fast after 300 steps is 0.45 with 3 draws (2.2x; 10x takes ~500 steps), 0.049 with 8
(20x), 0.027 with 16 (37x; 10x by step ~150). The test uses 16 and stops once 10x is reached.
"""

from __future__ import annotations

import numpy as np
import pytest
from _model_testing import overfit_history

MAX_STEPS = 300
WINDOW = 5  # steps averaged on each side


@pytest.mark.slow
def test_tiny_overfits_one_batch():
  def reached(h):
    return len(h) > 2 * WINDOW and np.mean(h[-WINDOW:]) * 10 <= np.mean(h[:WINDOW])

  history = overfit_history(draws=16, steps=MAX_STEPS, lr=3e-3, stop=reached)
  first, last = np.mean(history[:WINDOW]), np.mean(history[-WINDOW:])
  print(f"\nL_fast {first:.4f} (first {WINDOW} steps) -> {last:.4f} (steps "
        f"{len(history) - WINDOW + 1}-{len(history)}): {first / last:.1f}x in {len(history)} steps")
  assert first > 0.5  # the untrained head really starts near E[eps^2] = 1
  assert last * 10 <= first, f"L_fast fell only {first / last:.1f}x in {MAX_STEPS} steps"
