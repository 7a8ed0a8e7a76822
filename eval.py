"""Evaluates a trained policy in batched MJX environments (the paper's Table 1 protocol).

    python eval.py --config configs/tiny.py --workdir runs/tiny
    python eval.py --config configs/tiny.py --workdir runs/tiny --episodes 20 --seeds 3 --tasks all
    python eval.py --config configs/tiny.py --workdir runs/tiny --config.sim.domain.colours=True

The model (architecture, normalisation statistics) comes from the workdir's checkpoint; the
``sim`` and ``eval`` sections from ``--config`` and its overrides. A ``--config.model.*``
override given on the command line is applied on top of the checkpoint's model config (for
inference-time settings such as ``slow_fast_ratio`` or ``diffusion.sample_timesteps``).
Writes ``results.json``, ``results.md``, ``success.png`` and ``gifs/`` into ``--out`` (default
``<workdir>/eval``, or ``<workdir>/eval_<domain>`` with domain variations); the last line
printed is ``mean success: <m> +- <s>``.
"""

from __future__ import annotations

import fisjax  # noqa: F401  isort: skip  (sets XLA flags before JAX starts)

import os
import sys

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.",
                                          lock_config=False)
_WORKDIR = flags.DEFINE_string("workdir", "runs/tiny", "The training run to evaluate.")
_OUT = flags.DEFINE_string("out", None, "Output folder (default: <workdir>/eval[_<domain>]).")
_EPISODES = flags.DEFINE_integer("episodes", None, "Episodes per seed (the vmapped batch); "
                                 "default config.eval.episodes.")
_SEEDS = flags.DEFINE_integer("seeds", None, "Seeds; default config.eval.seeds.")
_TASKS = flags.DEFINE_string("tasks", None, "'all' or comma-separated task names; default "
                             "config.eval.tasks.")
_STEP = flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest).")
_EMA = flags.DEFINE_bool("ema", False, "Evaluate the EMA params.")
_SEED = flags.DEFINE_integer("seed", 0, "Base seed of the resets and the policy's noise.")
_COMPILE_WORKERS = flags.DEFINE_integer(
    "compile_workers", 0, "Threads preparing upcoming tasks' envs during rollouts (0: each "
    "in turn, the fastest on 2 cores when the env programs come from the compilation cache).")
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar.")


def _domain_tag(config) -> str:
  d = config.sim.domain
  parts = [n for n in ("colours", "lighting") if d[n]]
  if d.distractors:
    parts.append(f"distractors{d.distractors}")
  return "_".join(parts)


def main(argv):
  del argv
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  from fisjax import eval as eval_lib  # noqa: PLC0415
  from fisjax import compile_cache  # noqa: PLC0415
  from fisjax.inference import policy as policy_lib  # noqa: PLC0415

  config = _CONFIG.value
  workdir = os.path.abspath(_WORKDIR.value)
  try:
    policy = policy_lib.load_policy(workdir, step=_STEP.value, ema=_EMA.value)
  except (FileNotFoundError, KeyError) as e:
    print(f"eval.py: cannot load a policy from {workdir}: {e}", file=sys.stderr, flush=True)
    return 1
  overrides = {k: v for k, v in config_flags.get_override_values(flags.FLAGS["config"]).items()
               if k.startswith("model.")}
  if overrides:
    print(f"eval.py: model overrides on top of the checkpoint's config: {overrides}", flush=True)
    fisjax.apply_overrides(policy.config, overrides)
  config.model = policy.config.model  # the architecture the params were trained with
  # Reuse the compiled env steps of the collection and of earlier evaluations.
  compile_cache.use_run_compilation_cache(config, workdir)
  tag = _domain_tag(config)
  out = _OUT.value or os.path.join(workdir, "eval" + (f"_{tag}" if tag else ""))
  try:
    summary = eval_lib.evaluate(
        policy, config, out_dir=out, episodes=_EPISODES.value, seeds=_SEEDS.value,
        tasks=_TASKS.value, seed=_SEED.value, compile_workers=_COMPILE_WORKERS.value,
        progress=_PROGRESS.value, meta={"command": " ".join(sys.argv), "domain": tag or "none"})
  except ValueError as e:
    print(f"eval.py: {e}", file=sys.stderr, flush=True)
    return 1
  print(eval_lib.report.markdown_table(summary, eval_lib.evaluate_lib._method_name(policy)))
  print(f"eval: {summary['wall_s']:.0f} s wall; results in {out}")
  print(eval_lib.report.final_line(summary), flush=True)
  return 0


if __name__ == "__main__":
  app.run(main)
