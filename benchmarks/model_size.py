"""Parameter counts of a config, from shapes only (``jax.eval_shape``: nothing is allocated).

    python benchmarks/model_size.py --config configs/fis7b.py
    python benchmarks/model_size.py --config configs/tiny.py --depth 1

Prints the total, the System 1 share (its own MLPs; its transformer blocks are System 2's) and a
breakdown by parameter path (``fisjax.utils.param_breakdown``), as a Markdown table.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fisjax  # isort: skip  (XLA flags before JAX starts)

import jax
from absl import app, flags
from ml_collections import config_flags

from fisjax.utils import param_breakdown

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.")
_DEPTH = flags.DEFINE_integer("depth", 2, "Path levels of the breakdown.")

#: System 1's own parameters (docs/design.md, "The model"); everything else is System 2's.
SYSTEM1_OWN = ("state_encoder", "timestep_embed", "action_embed", "action_head", "diffusion_head")


def main(argv):
  del argv
  config = _CONFIG.value
  shapes = jax.eval_shape(lambda r: fisjax.init_params(config, r), jax.random.PRNGKey(0))
  total = fisjax.count_params(shapes)
  own = sum(fisjax.count_params(shapes[k]) for k in SYSTEM1_OWN if k in shapes)
  m = config.model
  shared = sum(fisjax.count_params(shapes["llm"][f"block_{i}"])
               for i in range(m.llm.depth - m.s1_blocks, m.llm.depth))
  print(f"{' '.join(sys.argv)}")
  print(f"total: {total:,} parameters ({total * 4 / 2**30:.2f} GiB float32)")
  print(f"System 1: {own:,} own (MLPs) + {shared:,} shared with System 2 (llm blocks "
        f"{m.llm.depth - m.s1_blocks}..{m.llm.depth - 1})")
  print("| path | parameters | share |")
  print("|---|---:|---:|")
  for name, n in sorted(param_breakdown(shapes, _DEPTH.value).items(), key=lambda kv: -kv[1]):
    print(f"| `{name}` | {n:,} | {100 * n / total:.2f}% |")


if __name__ == "__main__":
  app.run(main)
