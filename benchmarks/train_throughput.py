"""Train-step throughput of FiS-VLA: samples/s and LLM tokens/s of the jitted, sharded step.

    python benchmarks/train_throughput.py --config configs/tiny.py
    python benchmarks/train_throughput.py --config configs/tiny.py --config.data.batch_size=8 \
        --config.model.dtype=bfloat16 --steps 20

What is timed: the train step of fisjax/training (forward + backward of L_fast + L_slow,
clipping, AdamW, EMA if on) on one fixed batch of the docs/design.md training-batch shapes with
random contents, already on the devices. Not timed: compilation (reported apart), data loading
and host-to-device copies. Steps run back to back and the clock stops when the last one is done.

Tokens are LLM positions per sample, counted from the config as fisjax.losses builds them:
System 2's sequence (image patches of every view + the text length; all LLM blocks), System 1's
prefix once (the latent = System 2's positions, fresh image patches, point tokens, one state
token; the last ``s1_blocks`` blocks, cached) and ``repeated_diffusion_steps`` suffixes of one
timestep and ``action_chunk`` action tokens each (the same ``s1_blocks`` blocks).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fisjax  # isort: skip  (XLA flags before JAX starts)

import json
import time

import jax
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.")
_STEPS = flags.DEFINE_integer("steps", 10, "Timed steps.")
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed steps after compilation.")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed repetitions; the best and median are shown.")


def sequence_lengths(model) -> dict[str, int]:
  """LLM positions per sample: System 2, System 1's prefix and its R suffixes together."""
  patches = (model.image_size // model.vision.patch_size) ** 2
  views = len(model.cameras)
  s2 = (views * patches if "image" in model.system2_inputs else 0) + model.text.max_len
  prefix = s2 + int("state" in model.system1_inputs)  # latent (System 2's positions) + state
  if "image" in model.system1_inputs:
    prefix += views * patches
  if "point_cloud" in model.system1_inputs:
    prefix += model.pointcloud.num_groups[-1]
  suffixes = model.diffusion.repeated_diffusion_steps * (1 + model.action_chunk)
  return {"system2": s2, "system1_prefix": prefix, "system1_suffixes": suffixes,
          "per_sample": s2 + prefix + suffixes}


def synthetic_batch(config, batch_size: int, seed: int = 0) -> dict:
  """A host-local batch of the docs/design.md training-batch shapes and dtypes."""
  m = config.model
  rng = np.random.default_rng(seed)
  views, size, length = len(m.cameras), m.image_size, m.text.max_len
  images = lambda: rng.integers(0, 256, (batch_size, views, size, size, 3), dtype=np.uint8)
  token_mask = np.arange(length)[None] < rng.integers(length // 2, length + 1, (batch_size, 1))
  target_mask = token_mask & (np.arange(length)[None] >= length // 3)
  return {
      "s2_obs": {
          "images": images(),
          "tokens": rng.integers(0, m.llm.vocab_size, (batch_size, length), dtype=np.int32),
          "token_mask": token_mask,
          "target_mask": target_mask,
      },
      "s1_obs": {
          "images": images(),
          "point_cloud": rng.normal(size=(batch_size, m.pointcloud.num_points, 3)).astype(
              np.float32),
          "state": rng.uniform(-1, 1, (batch_size, m.state_dim)).astype(np.float32),
      },
      "actions": rng.uniform(-1, 1, (batch_size, m.action_chunk, m.action_dim)).astype(
          np.float32),
      "action_mask": np.ones((batch_size, m.action_chunk), bool),
  }


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  from fisjax import losses, models
  from fisjax.training import sharding, train_step

  config = _CONFIG.value
  mesh = sharding.make_mesh(config.train.mesh)
  batch_size = int(config.data.batch_size)
  training = train_step.make_training(config, models.init_params, losses.fis_loss, mesh)
  state = training.init(jax.random.PRNGKey(0))
  batch = sharding.make_global_batch(
      synthetic_batch(config, batch_size // jax.process_count(), jax.process_index()), mesh)

  t0 = time.perf_counter()
  compiled = training.step.lower(state, batch).compile()
  compile_s = time.perf_counter() - t0
  for _ in range(_WARMUP.value):
    state, metrics = compiled(state, batch)
  jax.block_until_ready(state)
  times = []
  for _ in range(_REPEATS.value):
    t0 = time.perf_counter()
    for _ in range(_STEPS.value):
      state, metrics = compiled(state, batch)
    jax.block_until_ready((state, metrics))
    times.append((time.perf_counter() - t0) / _STEPS.value)
  best, median = min(times), float(np.median(times))
  tokens = sequence_lengths(config.model)
  result = {
      **fisjax.utils.run_info(),
      "mesh": dict(mesh.shape),
      "batch_size": batch_size,
      "dtype": config.model.dtype,
      "params": fisjax.count_params(state["params"]),
      "compile_s": round(compile_s, 2),
      "step_ms_best": round(best * 1e3, 2),
      "step_ms_median": round(median * 1e3, 2),
      "samples_per_s": round(batch_size / median, 2),
      "tokens_per_sample": tokens,
      "tokens_per_s": round(batch_size * tokens["per_sample"] / median, 1),
      "loss": float(metrics["loss"]),
  }
  if jax.process_index() == 0:
    print(json.dumps(result, indent=1))
    print(f"| {result['date']} | {result['devices']} | {batch_size} | {config.model.dtype} | "
          f"{result['step_ms_median']} | {result['samples_per_s']} | {result['tokens_per_s']} | "
          f"{result['compile_s']} |")


if __name__ == "__main__":
  app.run(main)
