"""Compile time of the runner's fast programs from shapes alone: plain leaves vs stacked params.

``Runner(stack_params=True)`` hands each program a few stacked buffers and slices the leaves
out inside it. On the H100 (2026-12-24) the stacked fis7b runner printed no step 290 s after it
was made, where the plain one compiled in ~50 s. This script lowers and compiles each kind of
control step (refresh, System 1 on the cached latent) for both, from abstract params
(``jax.ShapeDtypeStruct``, no memory), one kind after the other, and reports the seconds and
XLA's temp memory (also for ``stack_params="offsets"``, the stacked matrices read at offsets
passed as arguments), so the two compiles are compared in one process on one machine. Run it
again with other ``XLA_FLAGS`` (e.g. ``--xla_gpu_autotune_level=0``) to see what the
compiler's time goes to.

    python benchmarks/runner_compile.py --config configs/fis7b.py \
        --config.model.text.tokenizer=byte [--rows plain,stacked,offsets] [--json FILE]

Results in docs/benchmarks.md ("Dispatch").
"""

from __future__ import annotations

import fisjax  # isort: skip  (XLA flags before JAX starts)

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags
from synthetic import robot_obs, synthetic_stats  # benchmarks/, the script's own folder

_CONFIG = config_flags.DEFINE_config_file("config", "configs/fis7b.py", "Config file.")
_ROWS = flags.DEFINE_string("rows", "plain,stacked,offsets",
                            "Comma-separated: plain, stacked (static slices), offsets (the "
                            "stacked matrices at offsets passed as arguments).")
_RATIO = flags.DEFINE_integer("ratio", 4, "Slow/fast ratio n of the runner (1:n).")
_PARAMS_DTYPE = flags.DEFINE_string("params_dtype", "bfloat16",
                                    "dtype of the float params (as a GPU policy is served).")
_JSON = flags.DEFINE_string("json", "", "Write the rows here.")


def abstract_params(config, dtype) -> dict:
  """fis7b's params tree as ``ShapeDtypeStruct`` leaves, floats in ``dtype``."""
  shapes = jax.eval_shape(lambda: fisjax.init_params(config, jax.random.PRNGKey(0)))
  return jax.tree.map(
      lambda x: jax.ShapeDtypeStruct(x.shape, dtype if jnp.issubdtype(x.dtype, jnp.floating)
                                     else x.dtype), shapes)


def compile_row(runner, obs) -> dict:
  """Lower + compile seconds and temp GiB of each program of ``runner`` (abstract params)."""
  runner.reset("close the box")
  batched = jax.tree.map(lambda x: np.asarray(x)[None], {**obs, **runner._prompt})
  state = jax.eval_shape(lambda p: runner.loop.init(p, batched, runner._rng0), runner.params)
  row = {}
  for kind, (program, leaves) in runner._programs.items():
    t0 = time.perf_counter()
    lowered = program.lower(leaves, state, obs, runner._prompt_placed)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    memory = compiled.memory_analysis()
    row[kind] = {"buffers": len(jax.tree.leaves(leaves)), "lower_s": round(t1 - t0, 2),
                 "compile_s": round(t2 - t1, 2),
                 "temp_gib": round(getattr(memory, "temp_size_in_bytes", 0) / 2**30, 3)}
    print(f"  {kind}: {row[kind]}", flush=True)
  return row


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  from fisjax.inference import policy as policy_lib
  from fisjax.inference.runner import Runner

  config = _CONFIG.value
  rows = [r.strip() for r in _ROWS.value.split(",") if r.strip()]
  modes = {"plain": False, "stacked": "static", "offsets": "offsets"}
  if unknown := [r for r in rows if r not in modes]:
    raise ValueError(f"--rows: expected some of {list(modes)}, got {unknown}")
  params = abstract_params(config, jnp.dtype(_PARAMS_DTYPE.value))
  policy_fn = policy_lib.make_policy_fn(config, synthetic_stats(config.model))
  obs = robot_obs(config.model)
  result = {**fisjax.utils.run_info(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "llm_depth": int(config.model.llm.depth), "rows": {}}
  for name in rows:
    print(f"{name}:", flush=True)
    runner = Runner(policy_fn, params, slow_fast_ratio=_RATIO.value,
                    stack_params=modes[name])
    result["rows"][name] = compile_row(runner, obs)
  print(json.dumps(result, indent=1))
  if _JSON.value:
    with open(_JSON.value, "w") as f:
      json.dump(result, f, indent=1)


if __name__ == "__main__":
  app.run(main)
