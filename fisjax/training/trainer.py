"""The training loop: data -> sharded train step -> metrics and checkpoints, resuming where a
previous run of the same workdir stopped.

    summary = fisjax.training.train(config, "runs/tiny")

Every process of a multi-host job runs this same function (after
``fisjax.training.distributed.maybe_initialize``); each reads its own shard of the data, all take
part in every checkpoint, and only process 0 writes logs, the progress bar and the plot.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shlex
import sys
import time
import warnings
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fisjax.training import checkpoint as checkpoint_lib
from fisjax.training import logger as logger_lib
from fisjax.training import sharding as sharding_lib
from fisjax.training import train_step as train_step_lib


class NonFiniteError(FloatingPointError):
  """The loss or the gradients became NaN/Inf; training stopped without checkpointing."""


class ConfigError(ValueError):
  """The config is invalid (the message names the key, what was expected and what came). Raised
  before any data is read or collected, so a bad flag costs seconds, not a collection."""


class UnavailableError(RuntimeError):
  """Something this run needs (the dataset, a part of fisjax) is missing and cannot be made here."""


# ------------------------------------------------------------------------------------------------
# The dataset.

SIM_DATASET = "fisjax_sim"
#: A DAgger round's data (fisjax.training.dagger): made by a trained policy, never built here.
DAGGER_DATASET = "fisjax_sim_dagger"


def _version_dir(ds):
  """The dataset's ``<data_dir>/<name>/<version>`` folder, or None when it is not there."""
  from fisjax.data import rlds  # noqa: PLC0415
  return rlds.find_version_dir(ds.data_dir, ds.name, ds.get("version", None) or None)


def _dataset_present(ds) -> bool:
  return _version_dir(ds) is not None


def _jsonable(value):
  return json.loads(json.dumps(value))  # tuples -> lists, numpy scalars are not expected here


def sim_dataset_mismatches(config: ml_collections.ConfigDict, ds) -> dict[str, tuple[Any, Any]]:
  """``{config key: (dataset's value, config's value)}`` for each collection setting in which the
  sim dataset present under ``ds.data_dir`` differs from ``config``.

  Read from the ``metadata.json`` that :func:`fisjax.sim.collect.collect` writes. A dataset
  without it (written by another tool) is not checked: ``{}``. A setting an older collector did
  not record counts as :class:`fisjax.sim.collect.Settings`' default, which it then was.
  """
  from fisjax.sim import collect as collect_lib  # noqa: PLC0415
  path = _version_dir(ds)
  meta_path = None if path is None else os.path.join(str(path), "metadata.json")
  if meta_path is None or not os.path.exists(meta_path):
    return {}
  with open(meta_path) as f:
    meta = json.load(f)
  if not isinstance(meta, dict) or not isinstance(meta.get("settings"), dict):
    return {}
  stored = dataclasses.asdict(collect_lib.Settings())
  stored.update(meta["settings"])
  stored.update(tasks=meta.get("tasks"), episodes_per_task=meta.get("episodes_per_task"))
  wanted = dataclasses.asdict(collect_lib.settings_from_config(config))
  wanted.update(tasks=list(collect_lib.resolve_tasks(config.sim.tasks, warn=False)),
                episodes_per_task=int(config.data.episodes_per_task))
  # What the collector records -> the config key that sets it: the tasks, the episodes per task
  # and the Settings fields (collect.CONFIG_KEYS).
  keys = {"tasks": "sim.tasks", "episodes_per_task": "data.episodes_per_task",
          **collect_lib.CONFIG_KEYS}
  out = {}
  for key, config_key in keys.items():
    have, want = _jsonable(stored.get(key)), _jsonable(wanted[key])
    if have is None and key in ("tasks", "episodes_per_task"):
      continue  # not recorded: nothing to compare with
    if have != want:
      out[config_key] = (have, want)
  return out


def _train_flag(key: str, value) -> str:
  """The train.py flag (``--config.<key>=...``, ml_collections' config_flags) that gives ``key``
  the value ``value``, as one word that a POSIX shell passes on unchanged."""
  if key == "sim.tasks":
    text = ",".join(value)  # resolve_tasks splits the string at commas
  elif isinstance(value, str):
    text = value
  else:
    text = repr(value).replace(" ", "")
  if shlex.quote(text) != text:  # brackets, parentheses, quotes: double-quoted for the shell
    text = '"' + re.sub(r'(["\\$`])', r"\\\1", text) + '"'
  return f"--config.{key}={text}"


def _check_sim_dataset(config: ml_collections.ConfigDict, ds) -> None:
  """An error when the sim dataset present was collected with other settings than the config's:
  train.py would otherwise train on it silently (a changed setting does not rebuild it)."""
  diff = sim_dataset_mismatches(config, ds)
  if not diff:
    return
  lines = "; ".join(f"{k}: dataset {have!r}, config {want!r}" for k, (have, want) in diff.items())
  flags = " ".join(_train_flag(k, have) for k, (have, _) in diff.items())
  raise UnavailableError(
      f"dataset {ds.name!r} under {ds.data_dir!r} was collected with other settings than the "
      f"config's ({lines}). Either rebuild it for this config (delete "
      f"{os.path.join(ds.data_dir, ds.name)!r}, or point data_dir elsewhere, and train.py "
      f"collects it again), or train on it as it is by matching the config (train.py {flags}).")


def ensure_dataset(config: ml_collections.ConfigDict, log=print) -> None:
  """Builds the built-in sim dataset first if it is configured, missing and
  ``config.data.build_if_missing``; checks that a sim dataset present was collected with the
  config's settings (:func:`sim_dataset_mismatches`), and a DAgger round's the same way (one
  missing is an error naming the command that makes it). Other datasets are the user's; the
  loader reports them."""
  # A named mixture (config.data.mixture) replaces config.data.datasets: none is built here.
  for ds in (() if config.data.get("mixture", "") else config.data.datasets):
    if ds.name not in (SIM_DATASET, DAGGER_DATASET):
      continue
    if _dataset_present(ds):
      _check_sim_dataset(config, ds)
      continue
    if ds.name == DAGGER_DATASET:
      raise UnavailableError(
          f"dataset {ds.name!r} not found under data_dir={ds.data_dir!r}: a DAgger round's data "
          "comes from a trained policy; make it with `python -m fisjax.training.dagger "
          f"--workdir <a run trained on {SIM_DATASET!r}> --data-dir {ds.data_dir}`")
    if not config.data.build_if_missing:
      raise UnavailableError(
          f"dataset {ds.name!r} not found under data_dir={ds.data_dir!r} and "
          "config.data.build_if_missing is False; build it with `python -m fisjax.sim.collect "
          f"--tasks all --episodes {config.data.episodes_per_task} --out {ds.data_dir}`")
    if jax.process_index() == 0:
      from fisjax.sim import collect as collect_lib  # noqa: PLC0415
      if ds.get("version", None) not in (None, "", collect_lib.VERSION):
        raise UnavailableError(
            f"dataset {ds.name!r} version {ds.version!r} not found under {ds.data_dir!r}; the "
            f"collector writes version {collect_lib.VERSION} (set version='' to read it)")
      episodes = int(config.data.episodes_per_task)
      settings = collect_lib.settings_from_config(config)
      tasks = config.sim.tasks if isinstance(config.sim.tasks, str) else ",".join(config.sim.tasks)
      log(f"dataset {ds.name!r} not found under {ds.data_dir!r}: collecting it first with the "
          f"scripted experts ({episodes} successful episodes per task, "
          f"config.data.episodes_per_task; tasks={tasks!r}, mode={settings.mode!r}, "
          f"{settings.image_size} px images, {settings.num_points} points). The same as "
          f"`python -m fisjax.sim.collect --tasks {tasks} --episodes {episodes} "
          f"--out {ds.data_dir}`; an interrupted collection resumes on the next run.")
      t0 = time.time()
      result = collect_lib.collect(tasks, episodes, ds.data_dir, settings=settings,
                                   name=ds.name, log=log)
      log(f"dataset {ds.name!r} built in {time.time() - t0:.0f} s at {result['path']}")
    if jax.process_count() > 1:
      from jax.experimental import multihost_utils  # noqa: PLC0415
      multihost_utils.sync_global_devices(f"fisjax_dataset_{ds.name}")


def make_loader(config: ml_collections.ConfigDict, log=print):
  ensure_dataset(config, log)
  from fisjax import data as data_lib  # noqa: PLC0415
  return data_lib.make_train_loader(config, jax.process_index(), jax.process_count(), log=log)


def _default_model():
  try:
    from fisjax import losses  # noqa: PLC0415
    from fisjax.models import fis  # noqa: PLC0415
    return fis.init_params, losses.fis_loss, losses.validate_batch
  except (ImportError, AttributeError) as e:
    raise UnavailableError("the FiS model (fisjax.models.fis.init_params, fisjax.losses.fis_loss) "
                           f"is not available yet (issue 2): {type(e).__name__}: {e}") from e


# ------------------------------------------------------------------------------------------------
# Helpers.

def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
  if isinstance(d, dict):
    out = {}
    for k, v in d.items():
      out.update(_flatten(v, f"{prefix}{k}."))
    return out
  return {prefix[:-1]: d}


def _config_changes(saved: dict, current: dict) -> list[str]:
  a, b = _flatten(saved), _flatten(current)
  return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
          if a.get(k) != b.get(k)]


@jax.jit
def _all_finite(tree) -> jax.Array:
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
            if jnp.issubdtype(x.dtype, jnp.inexact)]
  return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def use_run_compilation_cache(config: ml_collections.ConfigDict, workdir: str) -> None:
  """:func:`use_compilation_cache` at the run's ``config.train.compilation_cache_dir``
  (``{workdir}`` replaced by ``workdir``, made absolute); nothing when that is ""."""
  template = config.train.compilation_cache_dir
  if template:
    use_compilation_cache(template.format(workdir=os.path.abspath(workdir)))


def use_compilation_cache(path: str) -> None:
  """Points JAX's persistent compilation cache at ``path`` (also mid-process): a restarted run
  then loads its compiled train step instead of compiling it again. The cache runs code it
  finds, so it must be a directory only you write to."""
  from jax.experimental.compilation_cache import compilation_cache as cc  # noqa: PLC0415
  path = os.path.abspath(os.path.expanduser(path))
  # JAX (0.10) points XLA's GPU autotune cache into the cache directory through the compile
  # options (xla_gpu_per_fusion_autotune_cache_dir), and that path enters every program's cache
  # key: a copy of a cache, or one workdir's cache read from another, never hits (on the CPU
  # too). Without that XLA-side cache the key depends on the program alone (and a hit skips
  # autotuning anyway). tests/test_training_units.py checks a hit from a copied directory.
  jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
  if jax.config.jax_compilation_cache_dir != path:
    cc.set_cache_dir(path)
    cc.reset_cache()


def _print0(*args, **kwargs):
  if jax.process_index() == 0:
    print(*args, **kwargs, flush=True)


# ------------------------------------------------------------------------------------------------

def train(config: ml_collections.ConfigDict, workdir: str, *, init_fn=None, loss_fn=None,
          loader: Iterator | None = None, until_step: int | None = None,
          progress: bool = True) -> dict:
  """Trains ``config`` in ``workdir``, resuming from its latest checkpoint.

  Args:
    config: the full config (``configs/tiny.py``); ``config.train`` drives this loop.
    workdir: checkpoints, ``metrics.jsonl``, TensorBoard events and the learning curve go here.
    init_fn: ``init_fn(config, rng) -> params``; defaults to ``fisjax.init_params``.
    loss_fn: ``loss_fn(params, model_config, batch, rng) -> (loss, metrics)``; defaults to
      ``fisjax.losses.fis_loss``.
    loader: an iterator of host-local NumPy batches with ``norm_stats``, ``state()`` and
      ``restore(state)``; defaults to ``fisjax.data.make_train_loader`` (building the sim
      dataset first if it is missing).
    until_step: stop (with a checkpoint) after this many steps instead of ``config.train.steps``;
      the schedule still spans ``config.train.steps``. For staged runs and resume tests.
    progress: show the tqdm progress bar (process 0 only).

  Returns:
    ``{"start_step", "step", "wall_time", "final_loss", "workdir", "state"}`` (``state`` the final
    train state, sharded over the mesh).

  Raises:
    ConfigError: the config is invalid (found before any data is read).
    NonFiniteError: the loss or gradients of some step were NaN/Inf. The message names the step
      and the metrics; no checkpoint of that state (or any later one) is written.
  """
  t_start = time.time()
  tc = config.train
  workdir = os.path.abspath(workdir)
  os.makedirs(workdir, exist_ok=True)
  use_run_compilation_cache(config, workdir)
  validate_batch = None
  if init_fn is None or loss_fn is None:
    default_init, default_loss, default_validate = _default_model()
    if loss_fn is None:
      validate_batch = default_validate  # shapes and dtypes, outside jit, before compiling
    init_fn, loss_fn = init_fn or default_init, loss_fn or default_loss

  # The mesh, the optimizer and the abstract model first: they check the config (the schedule's
  # warmup, the model's sizes), and the loader may spend minutes collecting the dataset.
  try:
    mesh = sharding_lib.make_mesh(tc.mesh)
    divisor = math.lcm(sharding_lib.batch_divisor(mesh), jax.process_count())
    if int(config.data.batch_size) % divisor:
      raise ValueError(
          f"config.data.batch_size={config.data.batch_size} (the global batch) must be a "
          f"multiple of {divisor}: the mesh {dict(mesh.shape)} splits the batch over "
          f"{sharding_lib.batch_divisor(mesh)} devices and {jax.process_count()} processes")
    training = train_step_lib.make_training(config, init_fn, loss_fn, mesh)
  except ValueError as e:
    raise ConfigError(str(e)) from e
  own_loader = loader is None
  if own_loader:
    loader = make_loader(config, _print0)

  config_json = json.loads(config.to_json_best_effort())
  ckpt = checkpoint_lib.Checkpointer(workdir, keep=int(tc.keep_checkpoints))
  restored = ckpt.restore_latest(training.abstract_state)
  if restored is not None:
    state = restored["state"]
    if restored["data_position"] is not None:
      loader.restore(restored["data_position"])
    stats = getattr(loader, "norm_stats", None)
    if stats is not None and checkpoint_lib.to_jsonable(restored["norm_stats"]) != \
        checkpoint_lib.to_jsonable(stats):
      warnings.warn(f"the data's normalisation statistics differ from those saved in "
                    f"{ckpt.step_dir(restored['step'])}: the dataset changed since; training goes "
                    "on with the data's, which the next checkpoints store", stacklevel=2)
    changes = _config_changes(restored["config"], config_json)
    _print0(f"resuming from {ckpt.step_dir(restored['step'])}"
            + (f"; config changes since: {changes}" if changes else ""))
  else:
    state = training.init(jax.random.PRNGKey(int(config.seed)))
  start = int(jax.device_get(state["step"]))
  end = int(tc.steps if until_step is None else min(until_step, tc.steps))

  step_fn = training.step
  is_main = jax.process_index() == 0
  log = logger_lib.MetricsLogger(workdir, bool(tc.tensorboard), resume_step=start) \
      if is_main else None
  bar = None
  if is_main and progress and end > start:
    from tqdm.auto import tqdm  # noqa: PLC0415
    bar = tqdm(total=end, initial=start, unit="step", dynamic_ncols=True, file=sys.stdout)

  pending: list[tuple[int, dict]] = []  # device metrics not yet looked at (keeps dispatch async)
  last_flush = (time.time(), start)
  final_loss = float("nan")

  def flush(step: int) -> None:
    nonlocal last_flush, final_loss
    values = [(s, jax.device_get(m)) for s, m in pending]
    pending.clear()
    for s, m in values:
      if m["finite"] < 1.0:
        bad = {k: float(v) for k, v in m.items() if k != "finite" and not math.isfinite(float(v))}
        latest = ckpt.latest_step()
        raise NonFiniteError(
            f"training stopped at step {s}: non-finite {sorted(bad) or 'values'} ({bad}); "
            f"metrics of that step: { {k: float(v) for k, v in m.items()} }. No checkpoint was "
            f"written for step {s} or later; the last checkpoint is "
            f"{ckpt.step_dir(latest) if latest is not None else 'none'}.")
    if not values:
      return
    now = time.time()
    record = {k: float(np.mean([m[k] for _, m in values])) for k in values[-1][1]
              if k not in ("finite", "lr")}
    record["lr"] = float(values[-1][1]["lr"])
    record["steps_per_sec"] = (step - last_flush[1]) / max(now - last_flush[0], 1e-9)
    record["wall_time"] = now - t_start
    last_flush = (now, step)
    final_loss = float(values[-1][1]["loss"])
    if log is not None:
      log.write(step, record)
    if bar is not None:
      bar.set_postfix(loss=f"{record['loss']:.4f}", refresh=False)

  def save(step: int) -> None:
    if not bool(jax.device_get(_all_finite(state["params"]))):
      raise NonFiniteError(f"training stopped at step {step}: the parameters hold NaN/Inf although "
                           "the loss and gradients were finite; no checkpoint was written.")
    ckpt.save(step, state, loader.state(), getattr(loader, "norm_stats", None), config_json)

  step = start
  try:
    while step < end:
      try:
        local_batch = next(loader)
      except StopIteration:
        raise RuntimeError(f"the data loader ran out at step {step} of {end}") from None
      if validate_batch is not None and step == start:
        validate_batch(local_batch, config.model)
      batch = sharding_lib.make_global_batch(local_batch, mesh)
      state, metrics = step_fn(state, batch)
      step += 1
      pending.append((step, metrics))
      checkpoint_now = step % int(tc.checkpoint_every) == 0 or step == end
      if step % int(tc.log_every) == 0 or checkpoint_now:
        flush(step)
      if checkpoint_now:
        save(step)
      if bar is not None:
        bar.update(1)
    flush(step)
  finally:
    if bar is not None:
      bar.close()
    ckpt.close()  # waits for a background save: a finished run's last checkpoint is on disk
    if own_loader and hasattr(loader, "close"):
      loader.close()
    if log is not None:
      log.close()

  wall = time.time() - t_start
  if is_main and end > start:
    logger_lib.plot_learning_curve(workdir)
  _print0(f"fisjax train: step {step}/{tc.steps} ({step - start} this run) in {wall:.1f} s wall, "
          f"final loss {final_loss:.5f}, workdir {workdir}")
  return {"start_step": start, "step": step, "wall_time": wall, "final_loss": final_loss,
          "workdir": workdir, "state": state}
