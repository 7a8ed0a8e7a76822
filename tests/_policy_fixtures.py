"""Shared pieces of the inference and eval tests: a small policy config, statistics, a real
(short) training run through the trainer, observations, and a fast-compiling jit."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

import fisjax
from _model_testing import micro_config
from fisjax.data import normalization

#: ``jax.jit`` at XLA's CPU optimisation level 0: the micro model's policy compiles several
#: times faster, with the numerics of the same ops (see tests/_model_testing.py).
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

DATASET = "fisjax_sim"


def policy_config(**overrides):
  """The micro model with a prompt long enough for the sim's instructions."""
  base = {"text.max_len": 40, "llm.max_seq_len": 128, "action_chunk": 2}
  base.update(overrides)
  return micro_config(**base)


def norm_stats(seed: int = 0) -> dict:
  """Statistics as ``fisjax.data`` computes them, from random actions and states."""
  rng = np.random.default_rng(seed)
  actions = np.concatenate([rng.normal(0, [0.02, 0.03, 0.01, 0.1, 0.2, 0.05], (500, 6)),
                            rng.integers(0, 2, (500, 1))], axis=1)
  states = np.concatenate([rng.normal([0.5, 0.0, 0.3, 0, 0, 0], 0.1, (500, 6)),
                           rng.uniform(0, 1, (500, 1))], axis=1)
  mask = np.arange(7) < 6
  return {DATASET: {"action": normalization.compute_stats(actions, mask),
                    "state": normalization.compute_stats(states, mask)}}


def robot_obs(model_config, batch: int | None, seed: int = 0, instruction: str = "close the box",
              policy=None) -> dict:
  """A robot-unit observation in the policy's format (``batch=None``: unbatched)."""
  c = model_config
  rng = np.random.default_rng(seed)
  lead = () if batch is None else (batch,)
  s = c.image_size
  obs = {
      "images": {cam: rng.integers(0, 256, lead + (s, s, 3), np.uint8) for cam in c.cameras},
      "point_cloud": rng.uniform(-0.5, 0.5, lead + (c.pointcloud.num_points, 3)).astype(
          np.float32),
      "state": np.concatenate([rng.normal(0.3, 0.1, lead + (6,)),
                               rng.uniform(0, 1, lead + (1,))], -1).astype(np.float32),
  }
  if policy is not None:
    prompt = policy.tokenize(instruction if batch is None else [instruction] * batch)
    obs.update(prompt)
  return obs


class SyntheticLoader:
  """The loader interface the trainer needs (``norm_stats``, ``state``, ``restore``), with
  batches of one dummy array: the test's loss only regularises the params."""

  def __init__(self, batch_size: int, stats: dict):
    self.batch_size, self.norm_stats, self.position = batch_size, stats, 0

  def __iter__(self):
    return self

  def __next__(self):
    self.position += 1
    return {"x": np.full((self.batch_size, 1), self.position, np.float32)}

  def state(self):
    return {"position": self.position}

  def restore(self, state):
    self.position = int(state["position"])


def l2_loss(params, model_config, batch, rng):
  """A cheap loss of the real FiS params (its train step compiles in seconds): moves every
  parameter, so a restored checkpoint differs from the init."""
  del model_config, rng
  sq = sum(jnp.mean(jnp.square(p - 0.01)) for p in jax.tree.leaves(params))
  loss = sq + 0.0 * jnp.mean(batch["x"])
  return loss, {"l_fast": sq, "l_slow": jnp.float32(0.0)}


def train_run(workdir: str, config, steps: int = 2) -> dict:
  """A real ``steps``-step training run of the FiS params through ``fisjax.training.train``."""
  from fisjax.models import fis  # noqa: PLC0415
  from fisjax.training import trainer  # noqa: PLC0415

  config = config.copy_and_resolve_references()
  config.data.batch_size = 2
  for k, v in {"steps": steps, "warmup_steps": 1, "learning_rate": 1e-2, "log_every": 1,
               "checkpoint_every": steps, "tensorboard": False, "ema_decay": 0.0,
               "compilation_cache_dir": ""}.items():
    config.train[k] = v
  return trainer.train(config, workdir, init_fn=fis.init_params, loss_fn=l2_loss,
                       loader=SyntheticLoader(2, norm_stats()), progress=False)


def root() -> str:
  return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
