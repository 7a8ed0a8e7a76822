"""Shared pieces of the inference and eval tests: a small policy config, statistics,
observations, a fast-compiling jit and a real (2-step) training run."""

from __future__ import annotations

import functools
import os
from unittest import mock

import jax
import numpy as np
from _model_testing import micro_config

import fisjax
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


def root() -> str:
  return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------------------------
# A real training run (real model, loss and RLDS loader), made once per test session.

#: Episodes of the shared run's hand-made sim dataset (tests/_data_fixtures.py sim_episode).
RUN_EPISODES = 8

#: The config of the shared run: the micro policy model reading that dataset.
RUN_CONFIG = '''
import sys
sys.path.insert(0, {tests!r})
import ml_collections
import _policy_fixtures as pfx

def get_config():
  config = pfx.policy_config()
  config.data.datasets = (ml_collections.ConfigDict(dict(
      name="fisjax_sim", data_dir={data_dir!r}, weight=1.0, mapping="fisjax_sim", version="",
      split="train", image_size=None)),)
  config.data.batch_size = 2
  config.data.prefetch = 0
  config.data.build_if_missing = False
  for k, v in dict(steps={steps}, warmup_steps=1, learning_rate=1e-3, log_every=1,
                   checkpoint_every={steps}, tensorboard=False, ema_decay=0.0,
                   compilation_cache_dir={cache!r}).items():
    config.train[k] = v
  return config
'''


def _fast_jit_train_step(step, state_shardings, mesh):
  """``fisjax.training.train_step.jit_train_step`` at XLA's CPU optimisation level 0: the micro
  model's real train step compiles in about a minute instead of several (same ops, same
  numerics up to float32 rounding)."""
  from fisjax.training import sharding
  return jax.jit(step, in_shardings=(state_shardings, sharding.batch_sharding(mesh)),
                 out_shardings=(state_shardings, sharding.replicated(mesh)), donate_argnums=(0,),
                 compiler_options={"xla_backend_optimization_level": 0})


def real_run(root: str, steps: int = 2) -> dict:
  """``steps`` steps of ``fisjax.training.train`` with the real FiS loss on a hand-made RLDS
  sim dataset (tests/_data_fixtures.py) at the micro model's sizes, in ``root``.

  Returns ``{"workdir", "config_file", "config", "params"}`` (``params`` the trainer's final
  in-memory params, on the host).
  """
  import _data_fixtures as dfx
  import training_toy

  from fisjax.data import rlds_writer
  from fisjax.training import train_step, trainer

  c = policy_config().model
  image, points = c.image_size, c.pointcloud.num_points
  data_dir = os.path.join(root, "data")
  rlds_writer.write_rlds_dataset(
      data_dir, DATASET, (dfx.sim_episode(i, image, points) for i in range(RUN_EPISODES)),
      rlds_writer.sim_features(image_size=image, num_points=points))
  config_file = os.path.join(root, "config.py")
  with open(config_file, "w") as f:
    f.write(RUN_CONFIG.format(tests=os.path.dirname(os.path.abspath(__file__)),
                              data_dir=data_dir, steps=steps, cache=training_toy.XLA_CACHE))
  config = fisjax.load_config(config_file)
  workdir = os.path.join(root, "workdir")
  with mock.patch.object(train_step, "jit_train_step", _fast_jit_train_step):
    out = trainer.train(config, workdir, progress=False)
  return {"workdir": workdir, "config_file": config_file, "config": config,
          "params": jax.device_get(out["state"]["params"])}
