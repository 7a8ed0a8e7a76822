"""Shared helpers for the model tests: a very small config and random observations/batches.

The "micro" config keeps every structural feature of the tiny one (two towers with class and
register tokens, point tokens through both, grouped-query attention, several blocks) at sizes
that compile in a few seconds on two shared cores.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import fisjax

#: ``jax.jit`` for tests: XLA's CPU backend at optimisation level 0. Measured on the 2 shared
#: cores: the gradient of the micro model's loss compiles in 5.6 s instead of ~40 s and runs in
#: 0.40 s instead of 0.37 s. Numerics are those of the same ops (float32 throughout).
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def micro_config(**overrides):
  """configs/tiny.py shrunk; ``overrides`` as fisjax.load_config takes them (model.* keys)."""
  base = {
      "model.image_size": 16,
      "model.action_chunk": 2,
      "model.vision.patch_size": 8,
      "model.vision.siglip": {"width": 24, "depth": 3, "heads": 2, "mlp_dim": 48},
      "model.vision.dino": {"width": 16, "depth": 3, "heads": 2, "mlp_dim": 32,
                            "layer_scale_init": 0.5},
      "model.pointcloud.num_points": 32,
      "model.pointcloud.num_groups": (16, 8, 4),
      "model.pointcloud.group_size": (4, 4, 4),
      "model.llm": {"width": 32, "depth": 3, "heads": 4, "kv_heads": 2, "mlp_dim": 48,
                    "max_seq_len": 64},
      "model.text.max_len": 12,
      "model.separate_head": {"width": 16, "depth": 1, "heads": 2, "mlp_dim": 32},
      "model.diffusion.repeated_diffusion_steps": 3,
  }
  base.update({k if k.startswith("model.") else f"model.{k}": v for k, v in overrides.items()})
  return fisjax.load_config("tiny", base)


def random_obs(model_config, batch: int, seed: int = 0, lengths=None, targets=None) -> dict:
  """Random observations of the contract's shapes.

  Args:
    lengths: per example, the number of real text tokens (default: all but 2 for the first,
      all but 4 for the others).
    targets: per example, how many of the last real tokens are targets (default 3).
  """
  c = model_config
  rng = np.random.default_rng(seed)
  length = c.text.max_len
  lengths = lengths or [length - 2] + [length - 4] * (batch - 1)
  targets = targets or [3] * batch
  token_mask = np.zeros((batch, length), bool)
  target_mask = np.zeros((batch, length), bool)
  for i, (n, k) in enumerate(zip(lengths, targets)):
    token_mask[i, :n] = True
    target_mask[i, n - k:n] = True
  s = c.image_size
  tokens = rng.integers(0, c.llm.vocab_size, (batch, length))
  return {
      "images": jnp.asarray(rng.integers(0, 256, (batch, len(c.cameras), s, s, 3), np.uint8)),
      "point_cloud": jnp.asarray(rng.uniform(-0.5, 0.5, (batch, c.pointcloud.num_points, 3)),
                                 jnp.float32),
      "state": jnp.asarray(rng.normal(size=(batch, c.state_dim)), jnp.float32),
      "tokens": jnp.asarray(np.where(token_mask, tokens, 0), jnp.int32),
      "token_mask": jnp.asarray(token_mask),
      "target_mask": jnp.asarray(target_mask),
  }


def random_batch(model_config, batch: int, seed: int = 0) -> dict:
  """A training batch as docs/design.md specifies (host NumPy arrays)."""
  c = model_config
  s2 = random_obs(c, batch, seed)
  s1 = random_obs(c, batch, seed + 1)
  rng = np.random.default_rng(seed + 2)
  action_mask = np.ones((batch, c.action_chunk), bool)
  action_mask[-1, -1] = False
  return {
      "s2_obs": {k: np.asarray(v) for k, v in s2.items()},
      "s1_obs": {k: np.asarray(s1[k]) for k in ("images", "point_cloud", "state")},
      "actions": rng.uniform(-1, 1, (batch, c.action_chunk, c.action_dim)).astype(np.float32),
      "action_mask": action_mask,
  }


def random_params(config, seed: int = 0) -> dict:
  """Random params of ``config``'s tree filled on the host (no init compile; tests only).

  ``jax.eval_shape(fisjax.init_params)`` gives the tree; NumPy fills it: norm scales and layer
  scales near 1, everything else N(0, 0.02) (biases included, so none are trivially zero) --
  except the action head's last layer, whose zero init would hide System 1's signal.
  """
  shapes = jax.eval_shape(lambda r: fisjax.init_params(config, r), jax.random.key(0))
  rng = np.random.default_rng(seed)

  def fill(path, s):
    name = jax.tree_util.keystr(path)
    if name.endswith("['scale']") or "['ls" in name:
      value = 1.0 + rng.normal(0, 0.1, s.shape)
    elif "action_head" in name:
      value = rng.normal(0, 0.2, s.shape)
    else:
      value = rng.normal(0, 0.02, s.shape)
    return jnp.asarray(value, s.dtype)

  return jax.tree_util.tree_map_with_path(fill, shapes)


def overfit_history(draws: int, steps: int, lr: float = 3e-3,
                    schedule: str = "squaredcos_cap_v2", stop=None) -> np.ndarray:
  """L_fast per step of the real train step (fis_loss, AdamW, clipping, warmup + cosine) on one
  fixed random batch of 4 at the micro sizes, with fresh diffusion timesteps and noise every
  step and ``draws`` of them per sample (``repeated_diffusion_steps``). ``stop(history)`` ends
  the run early when it returns True. Used by tests/test_overfit.py and benchmarks/overfit.py.
  """
  from fisjax import losses, models
  from fisjax.training import optimizer as optimizer_lib
  from fisjax.training import sharding, train_step

  # eps-prediction, the paper's objective, whatever configs/tiny.py predicts: the 10x criterion
  # (issue 2) and the numbers in tests/test_overfit.py are about it.
  config = micro_config(**{"diffusion.repeated_diffusion_steps": draws,
                           "diffusion.schedule": schedule, "diffusion.prediction": "epsilon"})
  for k, v in {"steps": steps, "warmup_steps": 10, "learning_rate": lr, "ema_decay": 0.0}.items():
    config.train[k] = v
  mesh = sharding.make_mesh(config.train.mesh)
  optimizer = optimizer_lib.make_optimizer(config.train)
  # losses.fis_loss draws new timesteps and noise from each step's rng.
  step = fast_jit(train_step.make_train_step(config, losses.fis_loss, optimizer, mesh))
  state = fast_jit(lambda r: train_step.init_train_state(config, models.init_params, optimizer, r))(
      jax.random.PRNGKey(0))
  batch = random_batch(config.model, 4, seed=0)
  history = []
  for _ in range(steps):
    state, metrics = step(state, batch)
    history.append(float(metrics["l_fast"]))
    if stop is not None and stop(history):
      break
  return np.asarray(history)
