"""The training loop: data -> sharded train step -> metrics and checkpoints, resuming where a
previous run of the same workdir stopped.

    summary = fisjax.training.train(config, "runs/tiny")

Every process of a multi-host job runs this same function (after
``fisjax.training.distributed.maybe_initialize``); each reads its own shard of the data, all take
part in every checkpoint, and only process 0 writes logs, the progress bar and the plot.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.experimental import multihost_utils

from fisjax import compile_cache
from fisjax import data as data_lib
from fisjax.data import rlds
from fisjax.training import checkpoint as checkpoint_lib
from fisjax.training import guard, init_weights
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
#: A DAgger round's data (fisjax.datagen.dagger): made by a trained policy, never built here.
DAGGER_DATASET = "fisjax_sim_dagger"


def _dataset_present(ds) -> bool:
  return rlds.entry_version_dir(ds) is not None


def missing_dataset_error(config: ml_collections.ConfigDict, ds) -> UnavailableError:
  """The error for the built-in dataset ``ds`` (:data:`SIM_DATASET` or :data:`DAGGER_DATASET`)
  missing under its ``data_dir``: it names the command that makes it."""
  where = f"dataset {ds.name!r} not found under data_dir={ds.data_dir!r}"
  if ds.name == DAGGER_DATASET:
    return UnavailableError(
        f"{where}: a DAgger round's data comes from a trained policy; make it with `python -m "
        f"fisjax.datagen.dagger --workdir <a run trained on {SIM_DATASET!r}> --data-dir "
        f"{ds.data_dir}`")
  command = (f"`python -m fisjax.datagen.collect --tasks all --episodes "
             f"{config.data.episodes_per_task} --out {ds.data_dir}`")
  if not config.data.build_if_missing:
    return UnavailableError(f"{where} and config.data.build_if_missing is False; build it with "
                            f"{command}")
  return UnavailableError(
      f"{where}: train.py collects it first (config.data.build_if_missing, through "
      "fisjax.datagen.ensure_sim_dataset, which train() runs as its prepare_data); the trainer "
      f"itself does not. Build it with {command}")


def check_datasets(config: ml_collections.ConfigDict) -> None:
  """Raises :func:`missing_dataset_error` for the first built-in sim dataset the config names
  and its data directory lacks. The trainer never collects one (train.py's ``prepare_data``,
  :func:`fisjax.datagen.ensure_sim_dataset`, does); other datasets are the user's, and the
  loader reports them."""
  # A named mixture (config.data.mixture) replaces config.data.datasets: none is built here.
  for ds in (() if config.data.get("mixture", "") else config.data.datasets):
    if ds.name in (SIM_DATASET, DAGGER_DATASET) and not _dataset_present(ds):
      raise missing_dataset_error(config, ds)


def make_loader(config: ml_collections.ConfigDict, log=print, prepare_data=None):
  """The default training loader; ``prepare_data(config, log)`` first (see :func:`train`), then
  :func:`check_datasets`."""
  if prepare_data is not None:
    prepare_data(config, log)
  check_datasets(config)
  return data_lib.make_train_loader(config, jax.process_index(), jax.process_count(), log=log)


def _default_model():
  try:
    from fisjax import losses, models  # noqa: PLC0415
    return models.init_params, losses.fis_loss, losses.validate_batch
  except (ImportError, AttributeError) as e:
    raise UnavailableError("the FiS model (fisjax.models.init_params, fisjax.losses.fis_loss) "
                           f"is not available yet (issue 2): {type(e).__name__}: {e}") from e


# ------------------------------------------------------------------------------------------------
# Helpers.

def _config_changes(saved: dict, current: dict) -> list[str]:
  a, b = guard.flatten(saved), guard.flatten(current)
  return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
          if a.get(k) != b.get(k)]


def _check_batch_config(config: ml_collections.ConfigDict) -> None:
  """The batch settings, before any data is decoded (ValueError naming the key)."""
  batch, accum = config.data.batch_size, config.train.grad_accum_steps
  for key, value in (("data.batch_size", batch), ("train.grad_accum_steps", accum)):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
      raise ValueError(f"config.{key} must be an integer >= 1, got {value!r}")
  if batch % accum:
    raise ValueError(f"config.data.batch_size={batch} must be a multiple of "
                     f"config.train.grad_accum_steps={accum} (each step averages {accum} "
                     "micro-batches of equal size)")


def _resume_check(ckpt: checkpoint_lib.Checkpointer, config_json: dict):
  """``check_config(step, saved_config)`` for ``restore_latest``: refuses a changed config."""
  def check(step: int, saved: dict) -> None:
    guard.check_resume_config(ckpt.step_dir(step), saved, config_json)
  return check


@jax.jit
def _all_finite(tree) -> jax.Array:
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
            if jnp.issubdtype(x.dtype, jnp.inexact)]
  return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _print0(*args, **kwargs):
  if jax.process_index() == 0:
    print(*args, **kwargs, flush=True)


def _load_init_weights(config, training, init_fn, workdir: str):
  """The model params of ``config.init.weights`` in the run's shardings; prints the load
  report's short block and writes ``<workdir>/init_report.json``."""
  rng = jax.random.split(jax.random.PRNGKey(int(config.seed)))[0]  # init_train_state's init_rng
  base = jax.eval_shape(lambda r: init_fn(config, r), rng)
  shardings = training.shardings["params"]
  target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), base,
                        {k: v for k, v in shardings.items() if k in base})
  try:
    params, report = init_weights.load(config, target, rng)
  except ValueError as e:
    raise ConfigError(str(e)) from e
  if jax.process_index() == 0:
    path = init_weights.write_report(workdir, report)
    _print0(init_weights.summary_block(report, path, init_weights.sources(config)))
  return params


# ------------------------------------------------------------------------------------------------

@guard.one_writer  # a usable workdir, locked for this process (guard.WorkdirError otherwise)
def train(config: ml_collections.ConfigDict, workdir: str, *, init_fn=None, loss_fn=None,
          loader: Iterator | None = None, until_step: int | None = None,
          progress: bool = True,
          prepare_data: Callable[[ml_collections.ConfigDict, Callable], None] | None = None
          ) -> dict:
  """Trains ``config`` in ``workdir``, resuming from its latest checkpoint.

  Args:
    config: the full config (``configs/tiny.py``); ``config.train`` drives this loop. A fresh
      run with ``config.init.weights`` starts from those weights (fisjax/training/init_weights.py).
    workdir: checkpoints, ``metrics.jsonl``, TensorBoard events and the learning curve go here.
    init_fn: ``init_fn(config, rng) -> params``; defaults to ``fisjax.init_params``.
    loss_fn: ``loss_fn(params, model_config, batch, rng) -> (loss, metrics)``; defaults to
      ``fisjax.losses.fis_loss``.
    loader: an iterator of host-local NumPy batches with ``norm_stats``, ``state()`` and
      ``restore(state)``; defaults to ``fisjax.data.make_train_loader`` (a built-in sim dataset
      missing is an :class:`UnavailableError` naming the command that makes it).
    until_step: stop (with a checkpoint) after this many steps instead of ``config.train.steps``;
      the schedule still spans ``config.train.steps``. For staged runs and resume tests.
    progress: show the tqdm progress bar (process 0 only).
    prepare_data: ``prepare_data(config, log)``, run after the config's checks and before the
      default loader is made (so a bad config fails before any data is made): train.py passes
      :func:`fisjax.datagen.ensure_sim_dataset`, which collects a missing sim dataset.

  Returns:
    ``{"start_step", "step", "wall_time", "final_loss", "workdir", "state"}`` (``state`` the final
    train state, sharded over the mesh).

  Raises:
    ConfigError: the config is invalid (found before any data is read).
    fisjax.training.guard.WorkdirError: the workdir is a file, not writable or in use by another
      trainer, or its checkpoint was written with another config (the keys are listed; only
      ``guard.RESUME_SAFE_KEYS`` may change) or is a policy-only export. Nothing is changed.
    NonFiniteError: the loss or gradients of some step were NaN/Inf. The message names the step
      and the metrics; no checkpoint of that state (or any later one) is written.
  """
  t_start = time.time()
  tc = config.train
  workdir = os.path.abspath(workdir)
  os.makedirs(workdir, exist_ok=True)
  compile_cache.use_run_compilation_cache(config, workdir)
  validate_batch = None
  if init_fn is None or loss_fn is None:
    default_init, default_loss, default_validate = _default_model()
    if loss_fn is None:
      validate_batch = default_validate  # shapes and dtypes, outside jit, before compiling
    init_fn, loss_fn = init_fn or default_init, loss_fn or default_loss

  # The mesh, the optimizer and the abstract model first: they check the config (the schedule's
  # warmup, the model's sizes), and the loader may spend minutes collecting the dataset.
  try:
    _check_batch_config(config)
    time_limit = tc.get("time_limit_s", 0.0)
    if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float)) or not (
        time_limit >= 0):
      raise ValueError(f"config.train.time_limit_s must be a number of seconds >= 0 (0: no "
                       f"limit), got {time_limit!r}")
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
  ckpt = checkpoint_lib.Checkpointer(workdir, keep=int(tc.keep_checkpoints))
  # Pretrained weights (config.init.weights) for a fresh run only, checked before the data.
  pretrained = None
  if init_weights.sources(config) and ckpt.latest_step() is None:
    pretrained = _load_init_weights(config, training, init_fn, workdir)
  own_loader = loader is None
  if own_loader:
    loader = make_loader(config, _print0, prepare_data)

  config_json = json.loads(config.to_json_best_effort())
  restored = ckpt.restore_latest(training.abstract_state,
                                 check_config=_resume_check(ckpt, config_json))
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
            + (f"; config changes since: {changes}" if changes else "")
            + ("; config.init.weights is not read (the checkpoint holds the params)"
               if init_weights.sources(config) else ""))
  elif pretrained is not None:
    state = training.init_from(jax.random.PRNGKey(int(config.seed)), pretrained)
    del pretrained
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

  def out_of_time() -> bool:  # every process decides as process 0 does
    stop = time_limit > 0 and time.time() - t_start > time_limit
    if jax.process_count() > 1:
      stop = bool(multihost_utils.broadcast_one_to_all(np.int32(stop)))
    return stop

  step = start
  stopped_early = False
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
      logged = step % int(tc.log_every) == 0 or checkpoint_now
      if logged:
        flush(step)
      if logged and step < end and out_of_time():
        checkpoint_now = stopped_early = True
      if checkpoint_now:
        save(step)
      if bar is not None:
        bar.update(1)
      if stopped_early:
        break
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
  if stopped_early:
    _print0(f"fisjax train: stopped at step {step} of {end} by train.time_limit_s={time_limit:g} "
            f"(the learning-rate schedule spans train.steps={tc.steps}); the checkpoint of step "
            f"{step} is written, and running again resumes from it")
  _print0(f"fisjax train: step {step}/{tc.steps} ({step - start} this run) in {wall:.1f} s wall, "
          f"final loss {final_loss:.5f}, workdir {workdir}")
  return {"start_step": start, "step": step, "wall_time": wall, "final_loss": final_loss,
          "workdir": workdir, "state": state, "stopped_early": stopped_early}
