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

import fisjax  # noqa: E402  isort: skip  (XLA flags before JAX starts)
from _model_testing import overfit_history  # noqa: E402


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
    h = overfit_history(d, args.steps, args.lr, args.schedule)
    at = [h[m - 10:m].mean() for m in marks]
    print(f"{d:5d} {h[:5].mean():8.3f} " + " ".join(f"{a:7.3f}" for a in at)
          + f" {h[:5].mean() / at[-1]:5.1f}x {time.perf_counter() - t0:5.0f}", flush=True)


if __name__ == "__main__":
  main()
