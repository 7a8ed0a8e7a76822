"""train.py's convenience: the built-in sim dataset collected first when it is missing, and a
present one checked against the config's collection settings.

    fisjax.datagen.ensure_sim_dataset(config)   # then fisjax.training.train(config, workdir)

``train.py`` hands :func:`ensure_sim_dataset` to :func:`fisjax.training.trainer.train` as its
``prepare_data``, which calls it after the config's checks and before the loader: a bad flag is
an error in seconds, not after a collection. The trainer itself never collects; without this
step a missing sim dataset is its :class:`~fisjax.training.trainer.UnavailableError` naming the
command that makes it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import time
from typing import Any

import jax
import ml_collections
from jax.experimental import multihost_utils

from fisjax.data import rlds
from fisjax.datagen import collect as collect_lib
from fisjax.sim import episodes
from fisjax.training import trainer


def _jsonable(value):
  return json.loads(json.dumps(value))  # tuples -> lists, numpy scalars are not expected here


def sim_dataset_mismatches(config: ml_collections.ConfigDict, ds) -> dict[str, tuple[Any, Any]]:
  """``{config key: (dataset's value, config's value)}`` for each collection setting in which the
  sim dataset present under ``ds.data_dir`` differs from ``config``.

  Read from the ``metadata.json`` that :func:`fisjax.datagen.collect.collect` writes. A dataset
  without it (written by another tool) is not checked: ``{}``. A setting an older collector did
  not record counts as :class:`fisjax.sim.episodes.Settings`' default, which it then was.
  A dataset with more cameras than the model reads is no mismatch (:func:`_cameras_cover`).
  """
  meta = rlds.read_metadata(ds.data_dir, ds.name, rlds.entry_version(ds))
  if meta is None or not isinstance(meta.get("settings"), dict):
    return {}
  stored = dataclasses.asdict(episodes.Settings())
  stored.update(meta["settings"])
  stored.update(tasks=meta.get("tasks"), episodes_per_task=meta.get("episodes_per_task"))
  wanted = dataclasses.asdict(episodes.settings_from_config(config))
  wanted.update(tasks=list(episodes.resolve_tasks(config.sim.tasks, warn=False)),
                episodes_per_task=int(config.data.episodes_per_task))
  # What the collector records -> the config key that sets it: the tasks, the episodes per task
  # and the Settings fields (episodes.CONFIG_KEYS).
  keys = {"tasks": "sim.tasks", "episodes_per_task": "data.episodes_per_task",
          **episodes.CONFIG_KEYS}
  out = {}
  for key, config_key in keys.items():
    have, want = _jsonable(stored.get(key)), _jsonable(wanted[key])
    if have is None and key in ("tasks", "episodes_per_task"):
      continue  # not recorded: nothing to compare with
    if key == "cameras" and _cameras_cover(have, want):
      continue
    if have != want:
      out[config_key] = (have, want)
  return out


def _cameras_cover(have, want) -> bool:
  """Whether a dataset collected with cameras ``have`` serves a model reading ``want``: each of
  the model's cameras is stored, and the first is the same (the stored cloud is the first
  camera's, and an env made with the model's cameras takes its cloud from the model's first)."""
  return (isinstance(have, list) and isinstance(want, list) and bool(want)
          and want[0] == have[0] and set(want) <= set(have))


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
  raise trainer.UnavailableError(
      f"dataset {ds.name!r} under {ds.data_dir!r} was collected with other settings than the "
      f"config's ({lines}). Either rebuild it for this config (delete "
      f"{os.path.join(ds.data_dir, ds.name)!r}, or point data_dir elsewhere, and train.py "
      f"collects it again), or train on it as it is by matching the config (train.py {flags}).")


def ensure_sim_dataset(config: ml_collections.ConfigDict, log=print) -> None:
  """Builds the built-in sim dataset first if it is configured, missing and
  ``config.data.build_if_missing``; checks that a sim dataset present was collected with the
  config's settings (:func:`sim_dataset_mismatches`), and a DAgger round's the same way (one
  missing is an error naming the command that makes it). Other datasets are the user's; the
  loader reports them.

  Every process of a multi-host job calls it; process 0 collects, the others wait for it.

  Raises:
    fisjax.training.trainer.UnavailableError: a dataset is missing and cannot be made here, or
      was collected with other settings than the config's.
  """
  for ds in (() if config.data.get("mixture", "") else config.data.datasets):  # mixtures: none
    if ds.name not in (trainer.SIM_DATASET, trainer.DAGGER_DATASET):
      continue
    if rlds.entry_version_dir(ds) is not None:
      _check_sim_dataset(config, ds)
      continue
    if ds.name == trainer.DAGGER_DATASET or not config.data.build_if_missing:
      raise trainer.missing_dataset_error(config, ds)  # it names the command that makes it
    if jax.process_index() == 0:
      if ds.get("version", None) not in (None, "", collect_lib.VERSION):
        raise trainer.UnavailableError(
            f"dataset {ds.name!r} version {ds.version!r} not found under {ds.data_dir!r}; the "
            f"collector writes version {collect_lib.VERSION} (set version='' to read it)")
      n = int(config.data.episodes_per_task)
      settings = episodes.settings_from_config(config)
      tasks = config.sim.tasks if isinstance(config.sim.tasks, str) else ",".join(config.sim.tasks)
      log(f"dataset {ds.name!r} not found under {ds.data_dir!r}: collecting it first with the "
          f"scripted experts ({n} successful episodes per task, "
          f"config.data.episodes_per_task; tasks={tasks!r}, mode={settings.mode!r}, "
          f"{settings.image_size} px images, {settings.num_points} points). The same as "
          f"`python -m fisjax.datagen.collect --tasks {tasks} --episodes {n} "
          f"--out {ds.data_dir}`; an interrupted collection resumes on the next run.")
      t0 = time.time()
      result = collect_lib.collect(tasks, n, ds.data_dir, settings=settings, name=ds.name,
                                   workers=int(config.data.get("collect_workers", 0)) or None,
                                   log=log)
      log(f"dataset {ds.name!r} built in {time.time() - t0:.0f} s at {result['path']}")
    if jax.process_count() > 1:
      multihost_utils.sync_global_devices(f"fisjax_dataset_{ds.name}")
