"""Two ways to write the same Dense layers for XLA:CPU, timed side by side (forward + backward).

    python benchmarks/cpu_layouts.py                 # the tiny config's System 1 shapes
    python benchmarks/cpu_layouts.py --batch 16 --tokens 2    # a denoising suffix

Rows: a jitted ``jax.grad`` of ``sum(sin(mlp(x)))`` with respect to the params and the input,
for the LLaMA SwiGLU MLP ``down(silu(gate(x)) * up(x))`` built from flax's ``nn.Dense`` on
``[B, T, D]`` and from ``fisjax.models.layers.Dense`` (the leading axes merged into one, a 2-D
matmul); timed in one process, the two interleaved over repeats, medians of medians. The two
outputs are compared too, so the ratio is between the same arithmetic.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fisjax  # noqa: F401  isort: skip  (XLA flags before JAX starts)

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from policy_pieces import median_ms

from fisjax.models import layers


def swiglu(dense_cls, hidden: int, width: int):
  class SwiGLU(nn.Module):
    @nn.compact
    def __call__(self, x):
      gate = dense_cls(hidden, use_bias=False, name="gate")(x)
      up = dense_cls(hidden, use_bias=False, name="up")(x)
      return dense_cls(width, use_bias=False, name="down")(nn.silu(gate) * up)
  return SwiGLU()


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--batch", type=int, default=16)
  parser.add_argument("--tokens", type=int, default=241, help="System 1's prefix at tiny: 241")
  parser.add_argument("--width", type=int, default=192)
  parser.add_argument("--hidden", type=int, default=512)
  parser.add_argument("--calls", type=int, default=10)
  parser.add_argument("--repeats", type=int, default=4)
  args = parser.parse_args()
  b, t, d = args.batch, args.tokens, args.width
  keys = jax.random.split(jax.random.PRNGKey(0), 2)
  x = jax.random.normal(keys[0], (b, t, d))

  mlps = {name: swiglu(cls, args.hidden, d) for name, cls in
          (("nn.Dense on [B, T, D]", nn.Dense), ("layers.Dense (2-D)", layers.Dense))}
  params = next(iter(mlps.values())).init(keys[1], x)
  outs = [np.asarray(jax.jit(m.apply)(params, x)) for m in mlps.values()]
  diff = float(np.max(np.abs(outs[0] - outs[1])))
  grads = {name: jax.jit(jax.grad(lambda p, x, m=m: jnp.sum(jnp.sin(m.apply(p, x))), (0, 1)))
           for name, m in mlps.items()}
  times = {name: [] for name in grads}
  for _ in range(args.repeats):
    for name, fn in grads.items():
      times[name].append(median_ms(fn, params, x, iters=args.calls))

  print(f"{jax.devices()[0].device_kind}, {os.cpu_count()} cpus, jax {jax.__version__}; "
        f"B={b} T={t} D={d} hidden={args.hidden}")
  print("| layer | form | forward + backward (ms) | ratio | max abs output difference |")
  print("| --- | --- | --- | --- | --- |")
  medians = {name: float(np.median(ts)) for name, ts in times.items()}
  first = next(iter(medians.values()))
  for name, ms in medians.items():
    print(f"| SwiGLU MLP | {name} | {ms:.1f} | {first / ms:.2f}x | {diff:.1e} |")

if __name__ == "__main__":
  main()
