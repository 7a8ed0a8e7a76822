"""How fast the model over-fits one fixed batch with fresh diffusion noise, by noise draws.

    python benchmarks/overfit.py --draws 3,8,16 --steps 300 --lr 3e-3

The real train step (fisjax/training: ``fis_loss``, AdamW, clipping, warmup + cosine) at the
tests' micro sizes (``tests/_model_testing.py``) on one fixed random batch of 4, with fresh
timesteps and noise at every step (as in training). Prints, per ``repeated_diffusion_steps``
value, L_fast averaged over the 10 steps before every 50th step. ``tests/test_overfit.py`` asserts
the 10x fall this measures; docs/benchmarks.md has the table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

import fisjax  # noqa: E402,F401  isort: skip  (XLA flags before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402
from _model_testing import fast_jit, micro_config, random_batch  # noqa: E402

from fisjax import losses  # noqa: E402
from fisjax.models import fis  # noqa: E402
from fisjax.training import optimizer as optimizer_lib  # noqa: E402
from fisjax.training import sharding, train_step  # noqa: E402


def run(draws: int, steps: int, lr: float, schedule: str) -> np.ndarray:
  config = micro_config(**{"diffusion.repeated_diffusion_steps": draws,
                           "diffusion.schedule": schedule})
  for k, v in {"steps": steps, "warmup_steps": 10, "learning_rate": lr, "ema_decay": 0.0}.items():
    config.train[k] = v
  mesh = sharding.make_mesh(config.train.mesh)
  optimizer = optimizer_lib.make_optimizer(config.train)
  step = fast_jit(train_step.make_train_step(config, losses.fis_loss, optimizer, mesh))
  state = fast_jit(lambda r: train_step.init_train_state(config, fis.init_params, optimizer, r))(
      jax.random.PRNGKey(0))
  batch = random_batch(config.model, 4, seed=0)
  history = []
  for _ in range(steps):
    state, metrics = step(state, batch)
    history.append(float(metrics["l_fast"]))
  return np.asarray(history)


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--draws", default="3,8,16", help="repeated_diffusion_steps values")
  p.add_argument("--steps", type=int, default=300)
  p.add_argument("--lr", type=float, default=3e-3)
  p.add_argument("--schedule", default="squaredcos_cap_v2", choices=("squaredcos_cap_v2", "linear"))
  args = p.parse_args()
  print(fisjax.utils.run_info())
  print(f"lr {args.lr}, {args.schedule} schedule; L_fast = mean of the 10 steps before step s")
  marks = list(range(50, args.steps + 1, 50))
  print(f"{'draws':>5s} {'first 5':>8s} " + " ".join(f"{m:>7d}" for m in marks)
        + f" {'fall':>6s} {'s':>5s}")
  for d in (int(x) for x in args.draws.split(",")):
    t0 = time.perf_counter()
    h = run(d, args.steps, args.lr, args.schedule)
    at = [h[m - 10:m].mean() for m in marks]
    print(f"{d:5d} {h[:5].mean():8.3f} " + " ".join(f"{a:7.3f}" for a in at)
          + f" {h[:5].mean() / at[-1]:5.1f}x {time.perf_counter() - t0:5.0f}", flush=True)


if __name__ == "__main__":
  main()
