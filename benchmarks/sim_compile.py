"""Compile time against run time of a task's batched env, by XLA CPU optimisation level.

    python benchmarks/sim_compile.py --task close_box --batch 20 --levels default,0

What eval.py compiles per task: ``jax.jit(jax.vmap(env.reset))`` and ``jax.jit(jax.vmap(env.step))``
of the env as ``fisjax.eval.rollout.make_env`` builds it for ``configs/tiny.py`` (ray-cast camera
on). Each level in its own process would be cleaner; one process is what a user's run sees,
and the functions are re-jitted per level, so nothing is shared. Prints, per level: compile +
first call of reset and of step, and the median of 3 later steps.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import fisjax  # noqa: E402  isort: skip  (XLA flags before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from fisjax.eval import rollout  # noqa: E402


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--task", default="close_box")
  p.add_argument("--batch", type=int, default=20)
  p.add_argument("--levels", default="default,0", help="'default' or xla_backend_optimization_level")
  args = p.parse_args()
  config = fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py"))
  env = rollout.make_env(args.task, config)
  print(fisjax.utils.run_info())
  print(f"{'level':>8s} {'reset s':>8s} {'step s':>8s} {'step run s':>10s}")
  for level in args.levels.split(","):
    opts = {} if level == "default" else {"xla_backend_optimization_level": int(level)}
    reset = jax.jit(jax.vmap(env.reset), compiler_options=opts)
    step = jax.jit(jax.vmap(env.step), compiler_options=opts)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(jax.random.split(jax.random.PRNGKey(0), args.batch)))
    t1 = time.perf_counter()
    hold = rollout.hold_action(args.batch, env.action_dim)
    state = jax.block_until_ready(step(state, hold))
    t2 = time.perf_counter()
    runs = []
    for _ in range(4):
      t = time.perf_counter()
      state = jax.block_until_ready(step(state, hold))
      runs.append(time.perf_counter() - t)
    print(f"{level:>8s} {t1 - t0:8.1f} {t2 - t1:8.1f} {np.median(runs[1:]):10.2f}", flush=True)


if __name__ == "__main__":
  main()
