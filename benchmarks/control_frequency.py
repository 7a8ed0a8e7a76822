"""Control frequency of one robot: the synchronous runner at 1:1 against the asynchronous one
at 1:n.

    python benchmarks/control_frequency.py --config configs/tiny.py
    python benchmarks/control_frequency.py --config configs/tiny.py --steps 64 --ratio 4

What is timed: ``Runner.act(obs)`` back to back on one fixed observation (the
``fisjax.inference.runner`` API a real robot calls once per control step: validation, System 1
every step, System 2 on its schedule), after a warm-up that compiles every piece. Rows, in one
process and one run so that they compare as ratios on a noisy shared machine:

- ``sync 1:1``: System 2 and System 1 every step, in turn (a plain VLA with a diffusion head).
- ``sync 1:n``: the paper's schedule: System 2 every ``n`` steps, in the control thread.
- ``async 1:n``: System 2 in a background thread (second device if there is one), System 1
  never waits for it unless its latent would be older than ``max_staleness`` steps.
- ``sync 1:n, stacked params``: ``sync 1:n`` with ``stack_params=True`` (the programs read their
  params out of a few stacked buffers instead of one buffer per leaf).
- ``sync 1:n, offsets``: the same with ``stack_params="offsets"`` (the stacked matrices read at
  int32 offsets passed as arguments, so identical layers compile as one kernel).

Control Hz = ``act`` calls per second; actions/s = actions System 1 produced per second
(``action_chunk`` per call). Random params of the config's shapes (speed does not depend on the
values) and synthetic normalisation statistics.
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
from synthetic import robot_obs, synthetic_stats  # benchmarks/, the script's own folder

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.")
_STEPS = flags.DEFINE_integer("steps", 48, "Timed control steps per row (a multiple of ratio).")
_WARMUP = flags.DEFINE_integer("warmup", 8, "Untimed control steps per row (after compiling).")
_RATIO = flags.DEFINE_integer("ratio", None, "n of the 1:n rows; default model.slow_fast_ratio.")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed repetitions per row; the median is shown.")
_ROWS = flags.DEFINE_string("rows", "", "Comma-separated keys of the rows to run, in order: "
                            "sync1, sync, async, stacked (a key may repeat, to alternate rows); "
                            "default all four.")
_PARAMS_DTYPE = flags.DEFINE_string(
    "params_dtype", "", "Store the float params in this dtype (e.g. bfloat16, as a GPU policy "
    "would be served); default: as init_params makes them (float32).")


def time_runner(runner, obs, steps: int, warmup: int, repeats: int) -> dict:
  runner.reset("close the box")
  t0 = time.perf_counter()
  for _ in range(warmup):
    runner.act(obs)
  warm_s = time.perf_counter() - t0
  rates, s1_calls, waited, ages = [], 0, 0, []
  for _ in range(repeats):
    runner.reset("close the box")  # the schedule starts over; compiled functions are kept
    for _ in range(warmup):  # async: let the background thread reach its steady state
      runner.act(obs)
    start = len(runner.log)
    t0 = time.perf_counter()
    for _ in range(steps):
      runner.act(obs)
    rates.append(steps / (time.perf_counter() - t0))
    log = runner.log[start:]
    s1_calls += sum(e["system1"] for e in log)
    waited += sum(e["waited"] for e in log)
    ages += [e["step"] - e["latent_step"] for e in log if e["latent_step"] is not None]
  hz = float(np.median(rates))
  chunk = runner.loop.horizon
  return {"control_hz": round(hz, 2),
          "actions_per_s": round(hz * chunk * s1_calls / (steps * repeats), 2),
          "system1_per_step": round(s1_calls / (steps * repeats), 3),
          "waited_steps": waited, "max_latent_age": int(max(ages)) if ages else None,
          "rates": [round(r, 2) for r in rates], "warmup_s": round(warm_s, 2)}


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  from fisjax.inference import policy as policy_lib
  from fisjax.inference.runner import Runner

  config = _CONFIG.value
  m = config.model
  n = int(_RATIO.value or m.slow_fast_ratio)
  params = fisjax.init_params(config, jax.random.PRNGKey(0))
  if _PARAMS_DTYPE.value:
    dtype = jax.numpy.dtype(_PARAMS_DTYPE.value)
    params = jax.tree.map(
        lambda x: x.astype(dtype) if jax.numpy.issubdtype(x.dtype, jax.numpy.floating) else x,
        params)
  policy_fn = policy_lib.make_policy_fn(config, synthetic_stats(m))
  obs = robot_obs(m)
  rows = {}
  every = {"sync1": ("sync 1:1", dict(slow_fast_ratio=1)),
           "sync": (f"sync 1:{n}", dict(slow_fast_ratio=n)),
           "async": (f"async 1:{n}", dict(slow_fast_ratio=n, asynchronous=True)),
           "stacked": (f"sync 1:{n}, stacked params", dict(slow_fast_ratio=n, stack_params=True)),
           "offsets": (f"sync 1:{n}, offsets", dict(slow_fast_ratio=n, stack_params="offsets"))}
  keys = [k.strip() for k in _ROWS.value.split(",") if k.strip()] or list(every)
  if unknown := [k for k in keys if k not in every]:
    raise ValueError(f"--rows: expected keys of {sorted(every)}, got {unknown}")
  for i, (name, options) in enumerate(every[k] for k in keys):
    if name in rows:  # a repeated row keeps its own entry
      name = f"{name} (row {i + 1})"
    t0 = time.perf_counter()
    with Runner(policy_fn, params, **options) as runner:
      print(f"{name}: runner made in {time.perf_counter() - t0:.1f} s", flush=True)
      rows[name] = time_runner(runner, obs, _STEPS.value, _WARMUP.value, _REPEATS.value)
      if runner.asynchronous:
        rows[name]["max_staleness"] = runner.max_staleness
    print(name, rows[name], flush=True)
  base = rows[next(iter(rows))]["control_hz"]  # the first row run (sync 1:1 by default)
  for r in rows.values():
    r["speedup_vs_first"] = round(r["control_hz"] / base, 2)
  result = {
      **fisjax.utils.run_info(),
      "action_chunk": int(m.action_chunk),
      "params": fisjax.count_params(params),
      "rows": rows,
  }
  print(json.dumps(result, indent=1))
  print(f"| runner | control Hz | actions/s | x {next(iter(rows))} | max latent age | waits |")
  print("|---|---|---|---|---|---|")
  for name, r in rows.items():
    print(f"| {name} | {r['control_hz']} | {r['actions_per_s']} | {r['speedup_vs_first']} | "
          f"{r['max_latent_age']} | {r['waited_steps']} |")


if __name__ == "__main__":
  app.run(main)
