"""Time of each jitted piece of the batched policy, per action head (``model.variant``).

    PYTHONPATH=$PWD python benchmarks/policy_pieces.py --config configs/tiny.py --batch 20

What the evaluation's control loop calls, on one fixed model-level observation of ``--batch``
envs (random params of the config's shapes: speed does not depend on the values):

- ``refresh``: both systems on the newest observation, encoders once (``sampling.refresh_fn``;
  what a refreshing step runs; for ``separate_head`` System 2 + its head).
- ``system2``: System 2 alone (``sampling.system2_fn``).
- ``system1``: System 1 alone on a cached latent (``sampling.system1_fn``): for ``fis`` fresh
  vision + point tokens + the prefix + the denoising steps; for ``separate_head`` its diffusion
  head on System 2's cached cognition feature (the runner schedules both variants alike).
- ``point tokens`` and ``vision``: the observation encoders of System 1 alone (``fis`` only).
- ``model_obs from depth``: ``PolicyFn.model_obs`` on the robot observation the evaluation
  gives (images, state, the camera's depth: the cloud is back-projected and sampled to
  ``num_points``; ``fis`` only; not in ``control step``).
- ``control step at 1:n``: ``(refresh + (n - 1) * system1) / n``, the mean cost of a step at the
  config's ``slow_fast_ratio`` (``autoregressive`` decodes at every step).

All rows in one process, medians of ``--iters`` calls after 3 warm-up calls, each followed by
``block_until_ready``: compare them as ratios. Written to explain why the CogACT-like head ran
3.5x faster than FiS in the evaluation on 2 CPU cores (docs/experiments/baselines.md). The
variants run one after the other: on a machine whose speed drifts, compare pieces within a
column more than across columns.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fisjax  # isort: skip  (XLA flags before JAX starts)

import copy
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.")
_BATCH = flags.DEFINE_integer("batch", 20, "Envs per call (the evaluation's episodes per seed).")
_ITERS = flags.DEFINE_integer("iters", 10, "Timed calls per piece.")
_VARIANTS = flags.DEFINE_list("variants", ["fis", "separate_head", "autoregressive"],
                              "model.variant values to time.")


def model_obs(m, batch: int, seed: int = 0) -> dict:
  """A model-level observation of ``batch`` envs: what ``PolicyFn.model_obs`` hands the model."""
  rng = np.random.default_rng(seed)
  s, length = m.image_size, m.text.max_len
  mask = np.zeros((batch, length), bool)
  mask[:, :20] = True  # a 20-token prompt
  return {"images": jnp.asarray(rng.integers(0, 256, (batch, len(m.cameras), s, s, 3), np.uint8)),
          "point_cloud": jnp.asarray(rng.uniform(-0.5, 0.5, (batch, m.pointcloud.num_points, 3)),
                                     jnp.float32),
          "state": jnp.asarray(rng.uniform(-1, 1, (batch, m.state_dim)), jnp.float32),
          "tokens": jnp.asarray(np.where(mask, rng.integers(3, 200, mask.shape), 0), jnp.int32),
          "token_mask": jnp.asarray(mask)}


def median_ms(fn, *args, iters: int) -> float:
  for _ in range(3):
    jax.block_until_ready(fn(*args))
  times = []
  for _ in range(iters):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return 1e3 * float(np.median(times))


def time_variant(config, variant: str, batch: int, iters: int) -> dict:
  from fisjax import models, sampling
  from fisjax.models import fis

  config = copy.deepcopy(config)
  config.model.variant = variant
  m = config.model
  params = fisjax.init_params(config, jax.random.PRNGKey(0))
  obs = model_obs(m, batch)
  key = jax.random.PRNGKey(1)
  rows = {}
  if variant == "autoregressive":
    decode = jax.jit(lambda p, o, k: models.get(m).decode_actions(p, o, k))
    rows["refresh"] = median_ms(decode, params, obs, key, iters=iters)
    rows["control step at 1:n"] = rows["refresh"]
    return rows
  refresh = jax.jit(lambda p, o, k: sampling.refresh_fn(p, m, k, o))
  system2 = jax.jit(lambda p, o, k: sampling.system2_fn(p, m, o, k))
  rows["refresh"] = median_ms(refresh, params, obs, key, iters=iters)
  rows["system2"] = median_ms(system2, params, obs, key, iters=iters)
  aux = system2(params, obs, key)
  system1 = jax.jit(lambda p, o, a, k: sampling.system1_fn(p, m, k, o, a))
  rows["system1"] = median_ms(system1, params, obs, aux, key, iters=iters)
  n = int(m.slow_fast_ratio)
  rows["control step at 1:n"] = (rows["refresh"] + (n - 1) * rows["system1"]) / n
  if variant != "fis":
    return rows
  model = fis.FiSVLA(m)
  for name, inputs in (("vision", ("image",)), ("point tokens", ("point_cloud",)),
                       ("vision + point tokens", tuple(m.system1_inputs))):
    enc = jax.jit(lambda p, o, inputs=inputs: model.apply(
        {"params": p}, o, inputs, method=fis.FiSVLA._observation_tokens))
    rows[name] = median_ms(enc, params, obs, iters=iters)
  # The evaluation hands the policy the camera's depth: PolicyFn.model_obs turns it into the
  # cloud (and stacks the images, normalises the state) at every step.
  from fisjax.data import normalization
  from fisjax.inference import policy as policy_lib
  rng = np.random.default_rng(2)
  stats = {name: normalization.compute_stats(rng.uniform(-1, 1, (64, dim)), [True] * dim)
           for name, dim in (("action", m.action_dim), ("state", m.state_dim))}
  policy_fn = policy_lib.make_policy_fn(config, stats)
  s, cam = m.image_size, m.cameras[0]
  robot_obs = {"tokens": obs["tokens"], "token_mask": obs["token_mask"],
               "images": {c: obs["images"][:, i] for i, c in enumerate(m.cameras)},
               "state": obs["state"],
               "depth": {cam: jnp.asarray(rng.uniform(0.5, 1.5, (batch, s, s)), jnp.float32)},
               "intrinsics": {cam: jnp.broadcast_to(jnp.asarray(
                   [[s, 0, s / 2], [0, s, s / 2], [0, 0, 1]], jnp.float32), (batch, 3, 3))},
               "extrinsics": {cam: jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32),
                                                    (batch, 4, 4))}}
  rows["model_obs from depth"] = median_ms(jax.jit(policy_fn.model_obs), robot_obs, key,
                                           iters=iters)
  return rows


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  config = _CONFIG.value
  batch, iters = _BATCH.value, _ITERS.value
  results = {v: time_variant(config, v, batch, iters) for v in _VARIANTS.value}
  print({**fisjax.utils.run_info(), "batch": batch, "iters": iters,
         "slow_fast_ratio": int(config.model.slow_fast_ratio)})
  pieces = ["refresh", "system2", "system1", "vision", "point tokens", "vision + point tokens",
            "model_obs from depth", "control step at 1:n"]
  print("| piece (ms per batched call) | " + " | ".join(results) + " |")
  print("|---|" + "---|" * len(results))
  for piece in pieces:
    cells = [f"{r[piece]:.1f}" if piece in r else "-" for r in results.values()]
    print(f"| {piece} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
  app.run(main)
