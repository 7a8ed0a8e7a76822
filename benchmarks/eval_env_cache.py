"""Does eval.py load the env programs that train.py's dataset collection compiled?

    python benchmarks/eval_env_cache.py                       # 3 tasks, the tiny config's sizes
    python benchmarks/eval_env_cache.py --tasks close_box --image-size 16 --num-points 32 --batch 4

Two fresh processes share one compilation-cache directory, as ``train.py`` and ``eval.py``
share ``<workdir>/xla_cache``:

1. ``collect``: :func:`fisjax.datagen.collect.collect` of ``--episodes`` per task (what ``train.py``
   runs when the dataset is missing), with the cache on.
2. ``eval``: first a model's init is traced and compiled (standing in for the policy, which
   ``eval.py`` loads before its envs), then each task's env is prepared as
   ``fisjax.eval.evaluate`` prepares it (``_prepare_env``: ``sim.batched`` + ``sim.warm_up``).

Printed last: per task the seconds of the preparation, and per stage the cache's hits and misses
(``fisjax.utils.compilation_cache_counts``). Every env program loaded means 2 hits per task in
the eval stage (reset, step; the expert's compile is under the cache's 1 s threshold).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--tasks", default="close_box,close_laptop_lid,phone_on_base")
  p.add_argument("--episodes", type=int, default=2, help="successful episodes per task")
  p.add_argument("--batch", type=int, default=None, help="default: the config's eval.episodes")
  p.add_argument("--image-size", type=int, default=None, help="default: the config's")
  p.add_argument("--num-points", type=int, default=None, help="default: the config's")
  p.add_argument("--config", default=os.path.join(ROOT, "configs", "tiny.py"))
  p.add_argument("--stage", choices=("collect", "eval"), default=None, help=argparse.SUPPRESS)
  p.add_argument("--dir", default=None, help=argparse.SUPPRESS)
  return p.parse_args(argv)


def _config(args):
  import fisjax

  overrides = {}
  if args.batch is not None:
    overrides["eval.episodes"] = args.batch
  if args.image_size is not None:
    overrides.update({"sim.image_size": args.image_size, "model.image_size": args.image_size})
  if args.num_points is not None:
    n = args.num_points
    overrides.update({"sim.num_points": n, "model.pointcloud.num_points": n,
                      # tokenizer stages that fit n points (the tiny config's need 256)
                      "model.pointcloud.num_groups": (max(n // 4, 2), max(n // 8, 1),
                                                      max(n // 16, 1)),
                      "model.pointcloud.group_size": (min(16, n // 4),) * 3})
  return fisjax.load_config(args.config, overrides)


def stage(args) -> dict:
  import jax

  import fisjax
  from fisjax import compile_cache, utils

  compile_cache.use_compilation_cache(os.path.join(args.dir, "xla_cache"))
  utils.compilation_cache_counts()
  config = _config(args)
  t0 = time.perf_counter()
  prep = {}
  if args.stage == "collect":
    from fisjax.datagen import collect
    from fisjax.sim import episodes
    collect.collect(args.tasks, args.episodes, os.path.join(args.dir, "data"),
                    settings=episodes.settings_from_config(config), progress=False,
                    log=lambda *_: None)
  else:
    import importlib
    evaluate = importlib.import_module("fisjax.eval.evaluate")
    jax.block_until_ready(fisjax.init_params(config, jax.random.PRNGKey(0)))
    for task in args.tasks.split(","):
      prepared = evaluate._prepare_env(task, config, int(config.eval.episodes))
      prep[task] = prepared["compile_s"]
  return {"stage": args.stage, "seconds": time.perf_counter() - t0, "prepare_s": prep,
          "cache": utils.compilation_cache_counts()}


def main(argv=None) -> int:
  args = parse_args(argv)
  if args.stage is not None:
    print("RESULT " + json.dumps(stage(args)), flush=True)
    return 0
  results = []
  with tempfile.TemporaryDirectory(prefix="fisjax_eval_cache_") as d:
    for name in ("collect", "eval"):
      cmd = [sys.executable, os.path.abspath(__file__), "--stage", name, "--dir", d,
             *(argv if argv is not None else sys.argv[1:])]
      out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
      results.append(json.loads(out.split("RESULT ", 1)[1].splitlines()[0]))
  print(f"{'stage':<8} {'seconds':>8} {'cache hits':>10} {'misses':>7}")
  for r in results:
    print(f"{r['stage']:<8} {r['seconds']:>8.1f} {r['cache']['hits']:>10} "
          f"{r['cache']['misses']:>7}")
  print("eval-side env preparation (s): " + ", ".join(
      f"{t} {s:.1f}" for t, s in results[1]["prepare_s"].items()))
  return 0


if __name__ == "__main__":
  sys.exit(main())
