"""The evaluation that ``eval.py`` runs: a trained policy over the suite's tasks.

::

    summary = fisjax.eval.evaluate(policy, config, out_dir="runs/tiny/eval")

Tasks: ``"all"`` evaluates every task the sim has implemented and reports the others as skipped
(with the reason); naming a task that is not implemented is an error before anything compiles.
Every task's env is built and its programs compiled first, then the policy's control step,
then the rollouts (``compile_workers`` moves the envs into background threads instead). With
the compilation cache on and ``episodes`` equal to the collection's batch, the env programs are
loaded instead: the dataset collection (``train.py``) compiled and cached them, and they are
traced here in the order the collection traced them (:func:`fisjax.sim.warm_up` says why the
order matters).
"""

from __future__ import annotations

import concurrent.futures
import datetime
import os
import platform
import sys
import threading
import time
from collections.abc import Sequence

import jax
import numpy as np

from fisjax import sim, utils
from fisjax.eval import report as report_lib
from fisjax.eval import rollout as rollout_lib
from fisjax.sim import tasks as sim_tasks


def resolve_tasks(tasks: str | Sequence[str]) -> tuple[list[str], dict[str, str]]:
  """``(tasks to run, {skipped task: reason})`` for ``"all"``, ``"a,b"`` or a list.

  Raises:
    ValueError: an unknown task, or an explicitly requested task that is not implemented yet.
  """
  implemented = set(sim_tasks.implemented())
  if isinstance(tasks, str):
    names = list(sim_tasks.TASKS) if tasks.strip() == "all" else [
        t.strip() for t in tasks.split(",") if t.strip()]
    explicit = tasks.strip() != "all"
  else:
    names, explicit = list(tasks), True
  if not names:
    raise ValueError("tasks: no task given (use 'all' or comma-separated names)")
  unknown = [t for t in names if t not in sim_tasks.TASKS]
  if unknown:
    raise ValueError(f"tasks: unknown {unknown}; valid tasks: {', '.join(sim_tasks.TASKS)}")
  missing = [t for t in names if t not in implemented]
  if explicit and missing:
    raise ValueError(f"tasks: {missing} not implemented in fisjax.sim yet (implemented: "
                     f"{', '.join(sorted(implemented))}); use --tasks all to skip them")
  skipped = {t: "not implemented in fisjax.sim yet" for t in missing}
  return [t for t in names if t in implemented], skipped


#: Held by whatever traces: the env preparation thread and the policy's first control step.
#: One trace at a time keeps each env program's trace order that of the dataset collection,
#: so that the compilation cache serves collection's programs (see fisjax.sim.warm_up).
_TRACE_LOCK = threading.Lock()


def _prepare_env(task: str, config, episodes: int) -> dict:
  """Builds a task's env and compiles its batched reset and step (warm-up calls)."""
  t0 = time.perf_counter()
  env = rollout_lib.make_env(task, config)
  # The same programs as the dataset collection's (sim.batched): with the compilation cache on
  # and episodes == the collection batch, these load instead of compiling.
  fns = sim.batched(env)
  with _TRACE_LOCK:
    sim.warm_up(fns, episodes)
  reset, step = fns.reset, fns.step
  return {"env": env, "reset": reset, "step": step, "compile_s": time.perf_counter() - t0}


def _progress(items, desc):
  from tqdm.auto import tqdm  # noqa: PLC0415
  return tqdm(items, desc=desc, unit="task", dynamic_ncols=True, file=sys.stdout)


def machine_info() -> dict:
  return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
          "cpu_count": os.cpu_count(), "python": sys.version.split()[0],
          "jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}


def evaluate(policy, config, *, out_dir: str | None = None, episodes: int | None = None,
             seeds: int | None = None, tasks: str | Sequence[str] | None = None,
             seed: int = 0, record: int | None = None, compile_workers: int = 0,
             progress: bool = True, method: str | None = None, meta: dict | None = None,
             log=print, controller=None, workers: int | None = None) -> dict:
  """Rolls ``policy`` out on the requested tasks and (if ``out_dir``) writes the report.

  Args:
    policy: a :class:`fisjax.inference.policy.Policy` (``load_policy``); None with
      ``controller``.
    config: the evaluation config: ``sim`` (mode, image size, domain variations) and ``eval``
      (episodes, seeds, tasks, gifs_per_task, temporal_ensemble, ...); ``model`` must be the
      policy's.
    out_dir: where ``results.json``, ``results.md``, ``success.png`` and ``gifs/`` go; a folder
      that holds an evaluation already is refused (``report.new_evaluation_dir`` makes a new one;
      ``report.record_evaluation`` indexes it).
    episodes, seeds, tasks, record: default ``config.eval.episodes``, ``.seeds``, ``.tasks``,
      ``.gifs_per_task``.
    seed: base PRNG seed of resets and policy noise.
    compile_workers: background threads preparing upcoming tasks' envs; 0 (the default)
      prepares them all first. A thread only pays where the env programs are compiled rather than
      loaded and cores are spare: on 2 cores with the programs cached, one thread made the env
      steps 1.9x slower and the evaluation 1.6x (docs/benchmarks.md, "Evaluation"). With more
      than one, their traces are serialised by a lock in an order of their own, and programs
      traced out of the collection's order miss the cache.
    progress: a tqdm bar over control steps.
    method: the row name of the table.
    meta: extra entries for ``results.json``.
    controller: acts instead of the policy's :class:`~fisjax.eval.rollout.PolicyController`
      (e.g. a :class:`~fisjax.eval.remote.RemoteController`: ``eval.py --server``).
    workers: tasks rolled out at once, a thread each, sharing the policy's compiled control step;
      default ``config.eval.workers`` (1 where absent); 1 with a controller that is not
      ``thread_safe``. The per-episode results are the same for any number; the speed in the
      report is then that of calls sharing the cores.

  Returns:
    The summary (see :func:`fisjax.eval.report.summarize`).
  """
  if out_dir is not None and os.path.exists(os.path.join(out_dir, "results.json")):
    raise FileExistsError(f"{out_dir} holds an evaluation already (results.json); it is not "
                          "overwritten: write into a new folder (report.new_evaluation_dir)")
  ev = config.eval
  episodes = int(ev.episodes if episodes is None else episodes)
  seeds = int(ev.seeds if seeds is None else seeds)
  record = int(ev.gifs_per_task if record is None else record)
  task_list, skipped = resolve_tasks(ev.tasks if tasks is None else tasks)
  if episodes < 1 or seeds < 1:
    raise ValueError(f"episodes and seeds must be >= 1, got {episodes} and {seeds}")
  for t, why in skipped.items():
    log(f"eval: skipping task {t!r}: {why}")
  if not task_list:
    raise ValueError("eval: none of the requested tasks is implemented in fisjax.sim yet")

  t_start = time.perf_counter()
  cache_before = utils.compilation_cache_counts()
  loop_options = {"temporal_ensemble": bool(ev.temporal_ensemble)}
  if "ensemble_weight" in ev:
    loop_options["ensemble_weight"] = float(ev.ensemble_weight)
  if controller is None:
    policy_fn = policy.policy_fn(dataset=sim_stats_dataset(policy))
    controller = rollout_lib.PolicyController(policy_fn, policy.params, trace_lock=_TRACE_LOCK,
                                              **loop_options)
  elif loop_options["temporal_ensemble"]:
    raise ValueError("eval.temporal_ensemble: a remote policy's chunks are executed open loop; "
                     "run without --config.eval.temporal_ensemble")

  pool = None
  if compile_workers > 0:
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=compile_workers,
                                                 thread_name_prefix="fisjax-env-compile")
    pending = [pool.submit(_prepare_env, t, config, episodes) for t in task_list]
  else:
    # Every env first, in the collection's order, before the policy traces: only then does
    # each env program trace as it did in the collection (sim.warm_up). ~2 MB of code each.
    pending = [_prepare_env(task, config, episodes) for task in
               (_progress(task_list, "eval: preparing envs") if progress else task_list)]

  if workers is None:
    workers = int(ev.get("workers", 1))
  if int(workers) != workers or workers < 1:
    raise ValueError(f"eval.workers must be an integer >= 1, got {workers!r}")
  if not getattr(controller, "thread_safe", False):
    workers = 1  # one holding per-rollout state (a server connection) serves one task at a time
  bar = None
  if progress:
    from tqdm.auto import tqdm  # noqa: PLC0415
    bar = tqdm(total=len(task_list) * seeds, unit="seed", dynamic_ncols=True, file=sys.stdout,
               desc="eval")
  bar_lock = threading.Lock()
  running: list[str] = []

  def describe(task, state):
    """The bar names the tasks running; ``state``: "compiling", "running" or "done"."""
    if bar is None:
      return
    with bar_lock:
      if task in running:
        running.remove(task)
      if state != "done":
        running.append(task)
      bar.set_description("eval " + ", ".join(running)
                          + (" (compiling)" if state == "compiling" else ""))

  def run_task(k: int, task: str):
    describe(task, "compiling" if pool is not None else "running")
    prepared = pending[k].result() if pool is not None else pending[k]
    describe(task, "running")

    def on_seed(s, success):
      if bar is not None:
        with bar_lock:
          bar.set_postfix(success=f"{np.mean(success):.2f}", refresh=False)
          bar.update(1)

    # The controller's carry is the rollout's own and its jitted step is pure: threads share it.
    r = rollout_lib.rollout_task(
        prepared["env"], controller, episodes=episodes, seeds=seeds, seed=seed,
        record=record, reset=prepared["reset"], step=prepared["step"],
        on_seed=on_seed)
    r.compile_time += prepared["compile_s"]
    prepared.clear()  # drop the env's compiled functions once its rollouts are done
    pending[k] = None
    describe(task, "done")
    return r

  rollouts = None
  try:
    if workers == 1 or len(task_list) == 1:
      results = [run_task(k, task) for k, task in enumerate(task_list)]
    else:
      # An MJX step or the policy's control step runs on one core of XLA:CPU: two tasks' rollouts
      # at once keep two cores busy.
      rollouts = concurrent.futures.ThreadPoolExecutor(
          max_workers=min(workers, len(task_list)), thread_name_prefix="fisjax-eval")
      futures = [rollouts.submit(run_task, k, task) for k, task in enumerate(task_list)]
      results = [f.result() for f in futures]
  finally:
    if rollouts is not None:
      rollouts.shutdown(wait=True, cancel_futures=True)
    if bar is not None:
      bar.close()
    if pool is not None:
      pool.shutdown(wait=False, cancel_futures=True)

  mc = config.model if policy is None else policy.config.model
  info = {
      "checkpoint": None if policy is None else policy.path,
      "step": None if policy is None else policy.step, "episodes_per_seed": episodes,
      "seeds": seeds, "seed": seed, "wall_s": time.perf_counter() - t_start,
      "date": datetime.datetime.now().isoformat(timespec="seconds"),
      "machine": machine_info(),
      "model": {"variant": mc.variant, "s1_blocks": mc.s1_blocks,
                "slow_fast_ratio": mc.slow_fast_ratio, "action_chunk": mc.action_chunk,
                "system1_inputs": list(mc.system1_inputs),
                "system2_inputs": list(mc.system2_inputs),
                "sample_timesteps": mc.diffusion.sample_timesteps},
      "sim": config.sim.to_dict(),
      "temporal_ensemble": loop_options["temporal_ensemble"], "workers": workers,
      # Programs loaded from the persistent compilation cache (e.g. the env programs of the
      # dataset collection) and programs compiled.
      "compilation_cache": {k: v - cache_before[k]
                            for k, v in utils.compilation_cache_counts().items()},
  }
  cc = info["compilation_cache"]
  log(f"eval: compilation cache: {cc['hits']} programs loaded, {cc['misses']} compiled")
  info.update(meta or {})
  summary = report_lib.summarize(results, batch=episodes, skipped=skipped, meta=info,
                                 all_tasks=sim_tasks.TASKS)
  if out_dir is not None:
    summary["files"] = report_lib.write_report(summary, results, out_dir,
                                               method or _method_name(policy))
  return summary


def _method_name(policy) -> str:
  if policy is None:
    return "remote policy"
  mc = policy.config.model
  return f"fisjax {mc.variant} (step {policy.step})"


def sim_stats_dataset(policy) -> str | None:
  """The statistics to act with: the sim dataset's when the run trained on several."""
  stats = policy.norm_stats
  if "action" in stats or len(stats) <= 1:
    return None
  for ds in policy.config.data.datasets:
    if ds.get("mapping", "") == "fisjax_sim" and ds.name in stats:
      return ds.name
  raise ValueError(f"the run's statistics cover several datasets {sorted(stats)} and none is "
                   "the sim's (mapping 'fisjax_sim'): the sim cannot pick one")
