"""Collects the scripted experts' demonstrations into the sim RLDS dataset.

    python -m fisjax.datagen.collect --tasks all --episodes 100 --out data
    python -m fisjax.datagen.collect --tasks close_box,phone_on_base --episodes 20 --batch 8 \
        --out /tmp/d

writes ``<out>/fisjax_sim/1.0.0`` (docs/design.md, "The sim dataset"), which
``configs/tiny.py``'s data section reads. The batches of episodes come from
:mod:`fisjax.sim.episodes` (the env's jitted batched reset, expert and step, the programs that
evaluation runs too); only successful episodes are kept, ``--episodes`` per task.
``--action-noise SIGMA`` and ``--action-noise-relative R`` collect DART-style (see
:mod:`fisjax.sim.episodes`): noise on the executed translation, the expert's clean action
stored.

An episode of ``T`` steps holds, at step ``t``, the observation before the ``t``-th action, that
action (the expert's), the plan text of the expert's phase, and the reward of the transition
(1 on the last step, where the task succeeded). ``is_first`` is set at step 0, ``is_last`` and
``is_terminal`` at step ``T - 1``: its action reaches success, and no step after it is stored.

``driver`` (:class:`fisjax.sim.episodes.Driver`; ``python -m fisjax.datagen.dagger``) collects a
DAgger round: a trained policy leads each episode's first decisions and the expert labels every
state. ``episodes`` then counts rollouts per task, and the successful ones are kept (the
expert's labels from a state it could not recover from would teach nothing).

Resumable. Each batch is written as its own shard (``<out>/.collect.fisjax_sim/<task>/
<k>.npz``, atomically: written under a temporary name, then renamed), and a re-run with the
same settings skips the shards present, so an interrupted run continues where it stopped and
ends with the same episodes as an uninterrupted one (batch ``k`` of a task always uses the same
random keys). The dataset itself is written last, by :func:`fisjax.data.write_rlds_dataset`,
which renames a finished folder into place: an interrupted run never leaves a dataset that
reads as complete. The shards are removed once it is written.
"""

from __future__ import annotations

import fisjax  # noqa: F401  isort: skip  (sets the MJX XLA flag before JAX starts)

import argparse
import concurrent.futures
import contextlib
import dataclasses
import json
import os
import shutil
import sys
import threading
import time
from collections.abc import Iterator, Sequence

import numpy as np

from fisjax import config as config_lib
from fisjax.data import rlds, rlds_writer
from fisjax.sim import env as env_lib
from fisjax.sim import episodes as episodes_lib

DATASET = "fisjax_sim"
VERSION = "1.0.0"
#: A task whose expert needs more than this many attempts per wanted episode is an error.
MAX_ATTEMPTS_PER_EPISODE = 4

# ------------------------------------------------------------------------------------------------
# Shards on disk.

def staging_dir(out: str, name: str = DATASET) -> str:
  return os.path.join(os.fspath(out), f".collect.{name}")


def _check_settings(stage: str, settings: episodes_lib.Settings) -> None:
  path = os.path.join(stage, "settings.json")
  wanted = json.loads(json.dumps(dataclasses.asdict(settings)))  # tuples as JSON lists
  if os.path.exists(path):
    with open(path) as f:
      found = json.load(f)
    # A setting added since those shards were written has its default there.
    defaults = json.loads(json.dumps(dataclasses.asdict(episodes_lib.Settings())))
    found = {**defaults, **found}
    if found != wanted:
      diff = {k: (found.get(k), wanted[k]) for k in wanted if found.get(k) != wanted[k]}
      raise ValueError(
          f"collect: {stage} holds shards of an interrupted run with other settings "
          f"(setting: (stored, requested)) {diff}; re-run with the stored settings to resume, "
          "or delete that folder to start afresh")
    return
  os.makedirs(stage, exist_ok=True)
  _atomic_write(path, lambda f: f.write(json.dumps(wanted, indent=1).encode()))


def _atomic_write(path: str, write) -> None:
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "wb") as f:
    write(f)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)  # atomic on a local filesystem: the shard is whole or absent


def _shard_path(stage: str, task: str, shard: int) -> str:
  return os.path.join(stage, task, f"{shard:05d}.npz")


def write_shard(path: str, episodes: dict) -> None:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  _atomic_write(path, lambda f: np.savez(f, **episodes))


def read_shard(path: str) -> dict:
  with np.load(path) as z:
    return {k: z[k] for k in z.files}


def _task_shards(stage: str, task: str) -> list[dict]:
  """The task's shards present, in order, up to the first missing one."""
  shards = []
  while os.path.exists(path := _shard_path(stage, task, len(shards))):
    shards.append(read_shard(path))
  return shards


# ------------------------------------------------------------------------------------------------
# Tasks in threads.

def default_workers(tasks: Sequence[str]) -> int:
  """Tasks collected at once by default: one per core, at most one per task."""
  # An MJX program runs on one core of XLA:CPU, so a core per task keeps every core busy.
  return max(1, min(os.cpu_count() or 1, len(tasks)))


class _Stopped(Exception):
  """A task given up because another one failed."""


class _TaskRuns:
  """The tasks of a collection run in worker threads: their env traces one at a time in task
  order (:meth:`turn`), their progress on one bar, a failure stopping the rest."""

  def __init__(self, tasks: Sequence[str], bar):
    self.tasks, self.bar = tuple(tasks), bar
    self._next = 0  # the task whose turn it is to trace
    self._turns = threading.Condition()
    self._bar_lock = threading.Lock()
    self._running: list[str] = []
    self._stop = threading.Event()

  @contextlib.contextmanager
  def turn(self, k: int):
    # JAX names a program's functions in the order its traces meet them and the compilation
    # cache keys on those names: traced as a one-worker run traces, eval.py loads the programs.
    with self._turns:
      self._turns.wait_for(lambda: self._next == k or self._stop.is_set())
      try:
        self.check_stop()
        yield
      finally:
        self._next = k + 1
        self._turns.notify_all()

  def check_stop(self) -> None:
    if self._stop.is_set():
      raise _Stopped()

  def update(self, task: str, n: int, rate: float | None = None) -> None:
    if self.bar is None:
      return
    with self._bar_lock:
      if task not in self._running:
        self._running.append(task)
        self.bar.set_description(", ".join(self._running))
      if rate is not None:
        self.bar.set_postfix(success=f"{rate:.2f}", refresh=False)
      self.bar.update(n)

  def finish(self, task: str) -> None:
    if self.bar is not None:
      with self._bar_lock:
        self._running.remove(task)

  def map(self, fn, workers: int) -> list:
    """``[fn(k, task) for k, task in enumerate(tasks)]``, ``workers`` tasks at a time; the first
    failure (in task order) is raised once the running tasks have stopped."""
    if workers == 1 or len(self.tasks) == 1:
      return [fn(k, task) for k, task in enumerate(self.tasks)]
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(workers, len(self.tasks)),
                                               thread_name_prefix="fisjax-collect") as pool:
      # Submitted in task order: a task has started only once every earlier one has, so the
      # task whose turn it is always runs (no deadlock in turn()).
      futures = [pool.submit(fn, k, task) for k, task in enumerate(self.tasks)]
      try:
        concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_EXCEPTION)
      finally:  # a failure or Ctrl-C: the others stop after their current batch
        if not all(f.done() for f in futures):
          self._stop.set()
          with self._turns:
            self._turns.notify_all()
          for f in futures:
            f.cancel()
    errors = [f.exception() for f in futures if not f.cancelled() and f.exception()]
    if errors:
      raise next((e for e in errors if not isinstance(e, _Stopped)), errors[0])
    return [f.result() for f in futures]


# ------------------------------------------------------------------------------------------------
# The dataset.

def _episodes(stage: str, tasks: Sequence[str], episodes: int | None,
              settings: episodes_lib.Settings) -> Iterator[dict]:
  """The first ``episodes`` (None: all) successful episodes of each task, as the RLDS writer
  takes them."""
  for task in tasks:
    env = episodes_lib.make_env(task, settings)
    keys = episodes_lib.obs_keys(settings.cameras)
    intrinsics = np.asarray(env.cameras[0].intrinsics, np.float32)
    plan = np.asarray(env.task.plan, object)
    shards = _task_shards(stage, task)
    left = sum(len(s["lengths"]) for s in shards) if episodes is None else episodes
    wanted = left
    for shard in shards:
      starts = np.concatenate([[0], np.cumsum(shard["lengths"])])
      for e in range(min(left, len(shard["lengths"]))):
        sl = slice(starts[e], starts[e + 1])
        n = sl.stop - sl.start
        last = np.arange(n) == n - 1
        yield {
            "steps": {
                "observation": {k: shard[f"steps/obs/{k}"][sl] for k in keys},
                "action": shard["steps/action"][sl],
                "language_instruction": env.task.instructions[int(shard["instruction"][e])],
                "plan": list(plan[shard["steps/phase"][sl]]),
                "reward": shard["steps/reward"][sl].astype(np.float32),
                "discount": np.ones(n, np.float32),
                "is_first": np.arange(n) == 0,
                "is_last": last,
                "is_terminal": last,
            },
            "episode_metadata": {"task": task, "intrinsics": intrinsics,
                                 "extrinsics": shard["extrinsics"][e]},
        }
      left -= min(left, len(shard["lengths"]))
    if left:
      raise AssertionError(f"collect: task {task!r} has {wanted - left} of {wanted} episodes")


def _table(stats: dict[str, dict]) -> str:
  rows = [f"{'task':<20} {'attempts':>8} {'successes':>9} {'success':>8} {'kept':>5} "
          f"{'time (s)':>8}"]
  for task, s in stats.items():
    rows.append(f"{task:<20} {s['attempts']:>8} {s['successes']:>9} {s['rate']:>8.3f} "
                f"{s['kept']:>5} {s['seconds']:>8.1f}")
  return "\n".join(rows)


def collect(tasks: str | Sequence[str] = "all", episodes: int = 100, out: str = "data", *,
            settings: episodes_lib.Settings | None = None, name: str = DATASET,
            overwrite: bool = False, keep_shards: bool = False, progress: bool = True,
            driver: episodes_lib.Driver | None = None, workers: int | None = None,
            log=print) -> dict:
  """Collects ``episodes`` successful expert episodes per task into ``<out>/<name>/1.0.0``.

  Args:
    tasks: ``"all"`` (the implemented tasks), comma-separated names, or a sequence of names.
    episodes: successful episodes kept per task; with a ``driver``, rollouts per task (whole
      batches: rounded up to a multiple of ``settings.batch``; their successful episodes are
      kept, however many).
    out: the tfds data directory.
    settings: batch, seed, mode, image size, points, domain randomisation
      (:class:`fisjax.sim.episodes.Settings`).
    name: the dataset's name.
    overwrite: replace an existing dataset; otherwise an existing one is left as it is.
    keep_shards: keep the per-batch shards after the dataset is written.
    progress: show a tqdm progress bar.
    driver: a policy that leads each episode (DAgger, module docstring); None: the expert alone.
    workers: tasks collected at once, each in a thread of its own (:func:`default_workers` when
      None; 1 with a ``driver``). The dataset is the same for any number.
    log: where the table and messages go.

  Returns:
    ``{"path", "stats": {task: {"attempts", "successes", "rate", "kept", "seconds"}},
    "mean_success", "min_success", "seconds"}``.

  Raises:
    RuntimeError: a task's expert succeeded too rarely to give ``episodes`` episodes within
      ``MAX_ATTEMPTS_PER_EPISODE * episodes`` attempts.
  """
  t_start = time.time()
  settings = dataclasses.replace(settings or episodes_lib.Settings(),
                                 driver=driver.name if driver is not None else "")
  if int(episodes) != episodes or episodes < 1:
    raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
  tasks = episodes_lib.resolve_tasks(tasks)
  existing = rlds.find_version_dir(out, name, VERSION)
  if existing is not None and not overwrite:
    log(f"collect: {existing} exists already; nothing to do (pass overwrite=True / --overwrite "
        "to collect it again)")
    return {"path": str(existing), "stats": {}, "mean_success": float("nan"),
            "min_success": float("nan"), "seconds": 0.0}
  stage = staging_dir(out, name)
  _check_settings(stage, settings)

  workers = default_workers(tasks) if workers is None else int(workers)
  if workers < 1:
    raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
  if driver is not None:
    # The driver's policy traces on its first call, which must not meet an env's trace in
    # another thread (fisjax.sim.warm_up): a DAgger round runs its tasks one at a time.
    workers = 1
  bar = None
  if progress:
    from tqdm.auto import tqdm  # noqa: PLC0415
    bar = tqdm(total=episodes * len(tasks), unit="episode", dynamic_ncols=True, file=sys.stderr)
  # The reset keys' eager PRNG ops trace here, before any env, as in a one-worker run.
  episodes_lib.episode_keys(tasks[0], 0, settings)
  run = _TaskRuns(tasks, bar)

  def collect_task(k: int, task: str) -> dict:
    t0 = time.time()
    shards = _task_shards(stage, task)
    attempts = sum(int(s["attempts"]) for s in shards)
    successes = sum(int(s["successes"]) for s in shards)
    # What ``episodes`` counts: the rollouts with a driver, the successes without.
    counted = attempts if driver else successes
    run.update(task, min(counted, episodes))
    # The env built and its programs traced in task order, one task at a time; compiled in
    # parallel. A task with nothing left to collect passes its turn on.
    if counted < episodes:
      episodes_lib.warm_up(task, settings, lambda: run.turn(k))
    else:
      with run.turn(k):  # nothing left to collect: the turn passes on
        pass
    act = driver.act_for(task, episodes_lib.make_env(task, settings)) if driver else None
    while counted < episodes:
      run.check_stop()
      if driver is None and attempts >= MAX_ATTEMPTS_PER_EPISODE * episodes:
        raise RuntimeError(
            f"collect: the {task!r} expert succeeded in {successes} of {attempts} episodes "
            f"({successes / attempts:.1%}); {episodes} successes need more than "
            f"{MAX_ATTEMPTS_PER_EPISODE} attempts each. Fix the task's expert.")
      keys = episodes_lib.episode_keys(task, len(shards), settings)
      out_k = episodes_lib.rollout(task, settings, keys, act)
      shard = episodes_lib.successful_episodes(out_k)
      write_shard(_shard_path(stage, task, len(shards)), shard)
      shards.append({"attempts": shard["attempts"], "successes": shard["successes"]})
      before = counted
      attempts += int(shard["attempts"])
      successes += int(shard["successes"])
      counted = attempts if driver else successes
      run.update(task, min(counted, episodes) - before, successes / attempts)
    run.finish(task)
    return {"attempts": attempts, "successes": successes,
            "rate": successes / max(attempts, 1),
            "kept": successes if driver else episodes, "seconds": time.time() - t0}

  try:
    stats = dict(zip(tasks, run.map(collect_task, workers), strict=True))
  finally:
    if bar is not None:
      bar.close()

  rates = [s["rate"] for s in stats.values()]
  kept = sum(s["kept"] for s in stats.values())
  if kept == 0:
    raise RuntimeError(f"collect: no episode of {sum(s['attempts'] for s in stats.values())} "
                       f"succeeded ({driver.name if driver else 'the expert'} leading); "
                       "nothing to write")
  metadata = {"tasks": list(tasks), "settings": dataclasses.asdict(settings),
              "expert_success": {t: s["rate"] for t, s in stats.items()},
              "made_by": "python -m fisjax.datagen.collect"}
  if driver:
    metadata.update(rollouts_per_task=int(episodes), made_by="python -m fisjax.datagen.dagger",
                    episodes={t: s["kept"] for t, s in stats.items()})
  else:
    metadata.update(episodes_per_task=int(episodes))
  log(f"collect: writing {kept} episodes to {os.path.join(out, name, VERSION)}")
  path = rlds_writer.write_rlds_dataset(
      out, name, _episodes(stage, tasks, None if driver else episodes, settings),
      rlds_writer.sim_features(image_size=settings.image_size, num_points=settings.num_points,
                               cameras=settings.cameras,
                               state_dim=env_lib.state_dim(settings.privileged_state)),
      version=VERSION, metadata=metadata, overwrite=overwrite,
      description=(f"DAgger round of the fisjax MJX suite: {driver.name} leading, the scripted "
                   "expert labelling (fisjax.datagen.dagger)." if driver else
                   "Scripted-expert demonstrations of the fisjax MJX suite "
                   "(fisjax.datagen.collect)."))
  if not keep_shards:
    shutil.rmtree(stage, ignore_errors=True)
  seconds = time.time() - t_start
  log(_table(stats))
  log(f"collect: {kept} episodes of {len(tasks)} tasks in {seconds:.0f} s")
  log(f"expert success: mean={float(np.mean(rates)):.3f} min={float(np.min(rates)):.3f}")
  return {"path": str(path), "stats": stats, "mean_success": float(np.mean(rates)),
          "min_success": float(np.min(rates)), "seconds": seconds}


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m fisjax.datagen.collect",
      description="Collects the scripted experts' demonstrations into the sim RLDS dataset "
                  "(docs/design.md, 'The sim dataset'). Interrupted runs resume.")
  parser.add_argument("--tasks", default="all",
                      help="'all' (the implemented tasks) or comma-separated task names")
  parser.add_argument("--episodes", type=int, default=100, help="successful episodes per task")
  parser.add_argument("--out", default="data", help="tfds data directory")
  parser.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "..",
                                                       "configs", "tiny.py"),
                      help="config whose sim section gives mode, image size, points, domain")
  parser.add_argument("--batch", type=int, default=None,
                      help="environments per vmapped batch; default the config's eval.episodes "
                           "(eval.py then reuses the compiled env programs)")
  parser.add_argument("--seed", type=int, default=None, help="default: the config's seed")
  parser.add_argument("--mode", choices=env_lib.MODES, default=None,
                      help="default: the config's sim.mode (keyframe in configs/tiny.py)")
  parser.add_argument("--image-size", type=int, default=None, help="default: sim.image_size")
  parser.add_argument("--num-points", type=int, default=None, help="default: sim.num_points")
  parser.add_argument("--action-noise", type=float, default=None,
                      help="std (m) of DART noise on the executed translation; default "
                           "data.collect_action_noise")
  parser.add_argument("--action-noise-relative", type=float, default=None,
                      help="DART std added per metre of the expert's move; default "
                           "data.collect_action_noise_relative")
  parser.add_argument("--workers", type=int, default=None,
                      help="tasks collected at once, a thread each; default min(cores, tasks) "
                           "(the dataset is the same for any number)")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
  parser.add_argument("--keep-shards", action="store_true",
                      help="keep the per-batch shards after writing the dataset")
  args = parser.parse_args(argv)

  config = config_lib.load_config(args.config)
  overrides = {k: v for k, v in (("batch", args.batch), ("seed", args.seed), ("mode", args.mode),
                                 ("image_size", args.image_size),
                                 ("num_points", args.num_points),
                                 ("action_noise", args.action_noise),
                                 ("action_noise_relative", args.action_noise_relative))
               if v is not None}
  settings = episodes_lib.settings_from_config(config, **overrides)
  collect(args.tasks, args.episodes, args.out, settings=settings, overwrite=args.overwrite,
          keep_shards=args.keep_shards, workers=args.workers)
  return 0


if __name__ == "__main__":
  sys.exit(main())
