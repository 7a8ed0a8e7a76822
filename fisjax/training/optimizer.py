"""AdamW with linear warmup + cosine decay, global-norm clipping and a weight-decay mask.

The paper trains with AdamW, mixed precision and gradient clipping; the authors' code
(``conf/vla.py``, ``train.sh``) uses a constant learning rate of 2e-5, no weight decay and
clipping at 1.0. Warmup + cosine is fisjax's default for training from scratch; a constant rate
is ``train.warmup_steps=0`` with ``train.end_learning_rate`` equal to ``train.learning_rate``.
Gradient accumulation is not an optax wrapper here: the train step
(``train_step.py``) averages the gradients of ``config.train.grad_accum_steps`` micro-batches
before one call of this optimizer, so that one train step is one optimizer update and the
schedule counts updates.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import jax
import ml_collections
import optax

#: Leaf names that never get weight decay, even when they are matrices: embedding tables,
#: position embeddings, learned tokens (CLS, registers) and the scales of norms / layer scale.
#: Decaying them pulls rarely seen tokens and norm gains towards zero, which is not the
#: regularisation AdamW's decay is meant to be (BERT/GPT/OpenVLA practice).
NO_DECAY_LEAF = re.compile(r"(embed|embedding|pos|cls|register|token|scale|bias|norm)", re.I)


def learning_rate_schedule(train: ml_collections.ConfigDict) -> Callable[[Any], Any]:
  """Linear warmup from 0 to ``train.learning_rate`` over ``train.warmup_steps``, then cosine
  decay to ``train.end_learning_rate`` at ``train.steps``."""
  warmup = int(train.warmup_steps)
  steps = int(train.steps)
  if steps < 1:
    raise ValueError(f"config.train.steps must be >= 1, got {steps}")
  if not 0 <= warmup < steps:
    raise ValueError(f"config.train.warmup_steps must be in [0, train.steps={steps}), got {warmup}")
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0, peak_value=float(train.learning_rate), warmup_steps=warmup,
      decay_steps=steps, end_value=float(train.end_learning_rate))


def weight_decay_mask(params: Any) -> Any:
  """True on the leaves AdamW decays: arrays of rank >= 2 (kernels of dense/conv layers, the LM
  head) whose leaf name does not match :data:`NO_DECAY_LEAF`. Biases, norm scales, embedding
  tables, position embeddings and learned tokens are not decayed."""

  def decays(path, x) -> bool:
    last = path[-1] if path else None
    name = str(getattr(last, "key", getattr(last, "name", "")))
    return len(getattr(x, "shape", ())) >= 2 and not NO_DECAY_LEAF.search(name)

  return jax.tree_util.tree_map_with_path(decays, params)


def make_optimizer(train: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """``clip_by_global_norm(train.grad_clip)`` then AdamW with :func:`learning_rate_schedule`.

  ``train.grad_clip <= 0`` disables clipping.
  """
  parts = []
  if float(train.grad_clip) > 0:
    parts.append(optax.clip_by_global_norm(float(train.grad_clip)))
  parts.append(optax.adamw(
      learning_rate=learning_rate_schedule(train), b1=float(train.adam_b1),
      b2=float(train.adam_b2), eps=float(train.adam_eps),
      weight_decay=float(train.weight_decay), mask=weight_decay_mask))
  return optax.chain(*parts)
