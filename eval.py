"""Evaluates a trained policy in batched MJX environments (the paper's Table 1 protocol).

    python eval.py --config configs/tiny.py --workdir runs/tiny
    python eval.py --config configs/tiny.py --workdir runs/tiny --episodes 20 --seeds 3 --tasks all
    python eval.py --config configs/tiny.py --workdir runs/tiny --config.sim.domain.colours=True
    python eval.py --server ws://127.0.0.1:8000 --out runs/served_eval   # any openpi server

The model (architecture, normalisation statistics) comes from the workdir's checkpoint; the
``sim`` and ``eval`` sections from ``--config`` and its overrides. A ``--config.model.*``
override given on the command line is applied on top of the checkpoint's model config (for
inference-time settings such as ``slow_fast_ratio`` or ``diffusion.sample_timesteps``).
Each evaluation writes ``results.json``, ``results.md``, ``success.png`` and ``gifs/`` into a
folder of its own under ``--out`` (default ``<workdir>/eval``), named by step, tasks, episodes x
seeds, seed, domain variations and temporal ensembling (``step800_all_20x3_seed0``; a time
stamp is appended when the name is taken): no evaluation overwrites another. ``eval/index.md``
and ``index.json`` list them, ``eval/latest`` (a symlink) and ``eval/latest.txt`` name the
newest. The last line printed is ``mean success: <m> +- <s>``.

JAX's persistent compilation cache: ``~/.cache/fisjax/xla`` (``$XDG_CACHE_HOME/fisjax/xla``;
``--compilation_cache=DIR`` another of your own, ``--compilation_cache=`` none). A compilation
cache holds executables that JAX runs, so a cache inside the workdir
(``train.compilation_cache_dir`` set to ``{workdir}/...``) is used only with
``--workdir_compilation_cache``: evaluating a workdir someone else gave you then runs no code
from it. ``configs/tiny.py`` trains with the per-user cache too, so the env programs that its
dataset collection compiled load here.

With ``--server``, the policy answering there (``python -m fisjax.serve``, or any server of
openpi's websocket protocol) is evaluated instead of a checkpoint (fisjax/eval/remote.py), into
a new ``server_...`` folder under ``--out``; the model section comes from a fisjax server's
metadata, else from ``--config``.
"""

from __future__ import annotations

import fisjax  # isort: skip  (sets XLA flags before JAX starts)

import os
import sys

import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from fisjax import compile_cache
from fisjax import eval as eval_lib
from fisjax.eval import cli as eval_cli
from fisjax.inference import policy as policy_lib

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.",
                                          lock_config=False)
_WORKDIR = flags.DEFINE_string("workdir", "runs/tiny", "The training run to evaluate.")
_OUT = flags.DEFINE_string("out", None, "Folder of the evaluations (default: <workdir>/eval); "
                           "each goes into a new subfolder of it.")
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
_CACHE = flags.DEFINE_string(
    "compilation_cache", None, "JAX's persistent compilation cache directory (default "
    "$XDG_CACHE_HOME/fisjax/xla or ~/.cache/fisjax/xla; '' disables it). Only a directory that "
    "only you write to: the cache holds executables.")
_WORKDIR_CACHE = flags.DEFINE_bool(
    "workdir_compilation_cache", False, "Use the run's own cache (train.compilation_cache_dir, "
    "when it is inside the workdir) instead: only for a workdir you made yourself.")
_SERVER = flags.DEFINE_string("server", None, "ws://HOST:PORT of a policy server to evaluate "
                              "instead of the workdir's checkpoint.")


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
  config = _CONFIG.value
  workdir = os.path.abspath(_WORKDIR.value)
  if _SERVER.value:
    return _evaluate_server(config, workdir)
  try:
    policy = policy_lib.load_policy(workdir, step=_STEP.value, ema=_EMA.value)
  except (FileNotFoundError, KeyError, policy_lib.UnreadableCheckpointError) as e:
    print(f"eval.py: cannot load a policy from {workdir}: {e}", file=sys.stderr, flush=True)
    return 1
  overrides = {k: v for k, v in config_flags.get_override_values(flags.FLAGS["config"]).items()
               if k.startswith("model.")}
  if overrides:
    print(f"eval.py: model overrides on top of the checkpoint's config: {overrides}", flush=True)
    fisjax.apply_overrides(policy.config, overrides)
  config.model = policy.config.model  # the architecture the params were trained with
  _use_compilation_cache(config, workdir)
  tag = _domain_tag(config)
  try:
    root, out = _new_evaluation_dir(config, workdir, policy.step, tag)
  except ValueError as e:
    print(f"eval.py: {e}", file=sys.stderr, flush=True)
    return 1
  try:
    summary = eval_lib.evaluate(
        policy, config, out_dir=out, episodes=_EPISODES.value, seeds=_SEEDS.value,
        tasks=_TASKS.value, seed=_SEED.value, compile_workers=_COMPILE_WORKERS.value,
        progress=_PROGRESS.value, meta={"command": " ".join(sys.argv), "domain": tag or "none"})
  except ValueError as e:
    if not os.listdir(out):
      os.rmdir(out)  # the folder made above for this evaluation, still empty
    print(f"eval.py: {e}", file=sys.stderr, flush=True)
    return 1
  eval_lib.report.record_evaluation(root, out, summary)
  print(eval_lib.report.markdown_table(summary, eval_lib.evaluate_lib._method_name(policy)))
  print(f"eval: {summary['wall_s']:.0f} s wall; results in {out}")
  print(eval_lib.report.final_line(summary), flush=True)
  return 0


def _use_compilation_cache(config, workdir) -> None:
  # Reuse the compiled env steps of the collection and of earlier evaluations: the per-user
  # cache, never a received workdir's unless asked (a cache holds executables).
  cache = eval_cli.compilation_cache_dir(config, workdir, _CACHE.value, _WORKDIR_CACHE.value)
  if cache:
    compile_cache.use_compilation_cache(cache)


def _new_evaluation_dir(config, workdir, step, tag, prefix=""):
  """``(root, out)``: a new folder under ``--out`` named by step, tasks, episodes x seeds, seed,
  domain and temporal ensembling (ValueError naming an unknown task)."""
  root = os.path.abspath(_OUT.value or os.path.join(workdir, "eval"))
  ev = config.eval
  requested = ev.tasks if _TASKS.value is None else _TASKS.value
  task_list, _ = eval_lib.evaluate_lib.resolve_tasks(requested)
  tasks = "all" if isinstance(requested, str) and requested.strip() == "all" else task_list
  name = prefix + eval_lib.report.evaluation_name(
      step, tasks, ev.episodes if _EPISODES.value is None else _EPISODES.value,
      ev.seeds if _SEEDS.value is None else _SEEDS.value, _SEED.value, tag,
      temporal_ensemble=bool(ev.temporal_ensemble))
  return root, eval_lib.report.new_evaluation_dir(root, name)


def _config_tree(tree):
  """A metadata dict -> ConfigDict, lists back to tuples (as the config files write them)."""
  if isinstance(tree, dict):
    return ml_collections.ConfigDict({k: _config_tree(v) for k, v in tree.items()})
  return tuple(_config_tree(v) for v in tree) if isinstance(tree, list) else tree


def _evaluate_server(config, workdir):
  from fisjax.eval import remote  # noqa: PLC0415

  try:
    controller = remote.RemoteController(_SERVER.value)
  except OSError as e:
    print(f"eval.py: {e}", file=sys.stderr, flush=True)
    return 1
  served = controller.model_config()
  if served:  # the served architecture (cameras, image size, points the envs must render)
    config.model = _config_tree(served)
  overrides = {k: v for k, v in config_flags.get_override_values(flags.FLAGS["config"]).items()
               if k.startswith("model.")}
  if overrides:
    fisjax.apply_overrides(config, overrides)
  _use_compilation_cache(config, workdir)
  tag = _domain_tag(config)
  try:
    root, out = _new_evaluation_dir(config, workdir, controller.metadata.get("step", 0), tag,
                                    prefix="server_")
  except ValueError as e:
    controller.close()
    print(f"eval.py: {e}", file=sys.stderr, flush=True)
    return 1
  method = f"server {_SERVER.value}" + (f" (fisjax step {controller.metadata.get('step')})"
                                        if controller.fisjax else "")
  try:
    summary = eval_lib.evaluate(
        None, config, out_dir=out, episodes=_EPISODES.value, seeds=_SEEDS.value,
        tasks=_TASKS.value, seed=_SEED.value, compile_workers=_COMPILE_WORKERS.value,
        progress=_PROGRESS.value, method=method, controller=controller,
        meta={"command": " ".join(sys.argv), "domain": tag or "none", "server": _SERVER.value,
              "server_metadata": {k: v for k, v in controller.metadata.items() if k != "model"}})
  except ValueError as e:
    print(f"eval.py: {e}", file=sys.stderr, flush=True)
    return 1
  finally:
    controller.close()
  eval_lib.report.record_evaluation(root, out, summary)
  print(eval_lib.report.markdown_table(summary, method))
  print(f"eval: {summary['wall_s']:.0f} s wall, {controller.requests} requests; results in {out}")
  print(eval_lib.report.final_line(summary), flush=True)
  return 0


if __name__ == "__main__":
  app.run(main, flags_parser=fisjax.config.flags_parser("eval.py", "configs/tiny.py"))
