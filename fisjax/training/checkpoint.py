"""Checkpoints through orbax's ``CheckpointManager``: periodic and final saves, keep the last K,
resume from the latest complete one, fall back past a corrupted one.

Layout of ``<workdir>/checkpoints/<step>/`` (one orbax step directory)::

    state/        the train state pytree (params, opt_state, step, rng, ema_params), sharded arrays
    data/         JSON: {"process_count": P, "positions": [loader.state() of process 0..P-1]}
    norm_stats/   JSON: the normalisation statistics, arrays tagged with dtype and shape
    config/       JSON: the full config of the run

Atomicity is orbax's: a step is written into ``<step>.orbax-checkpoint-tmp`` and renamed to
``<step>`` only once every item of every process is on disk (on a local or NFS file system; on
object stores orbax marks completion with ``commit_success.txt``), so a kill during a save leaves a
temporary directory that :meth:`Checkpointer.latest_step` never reports (and that the next
manager removes, ``cleanup_tmp_directories``). A step directory that is complete but damaged
afterwards (a deleted or truncated file) fails to restore; :meth:`Checkpointer.restore_latest`
then warns naming it, moves it to ``<workdir>/checkpoints_corrupted/`` and uses the previous step.

``python -m fisjax.training.checkpoint --workdir RUN --out DIR`` (:func:`export_for_inference`)
writes the policy-only copy of a step, for shipping: ``state/`` then holds ``{"params"}`` alone.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from fisjax.models import lora

_JSON_ITEMS = ("data", "norm_stats", "config")


def _handlers(state_handler) -> dict:
  return {"state": state_handler, **{k: ocp.JsonCheckpointHandler() for k in _JSON_ITEMS}}


# ------------------------------------------------------------------------------------------------
# JSON encoding of nested dicts holding NumPy arrays (the normalisation statistics).

def to_jsonable(tree: Any) -> Any:
  """Nested dicts/lists of arrays and scalars -> JSON-able values; arrays keep dtype and shape."""
  if isinstance(tree, Mapping):
    return {str(k): to_jsonable(v) for k, v in tree.items()}
  if isinstance(tree, (list, tuple)):
    return [to_jsonable(v) for v in tree]
  if isinstance(tree, (np.ndarray, jax.Array)):
    a = np.asarray(tree)
    return {"__ndarray__": a.tolist(), "dtype": a.dtype.str, "shape": list(a.shape)}
  if isinstance(tree, np.generic):
    return tree.item()
  return tree


def from_jsonable(tree: Any) -> Any:
  """Inverse of :func:`to_jsonable` (tuples come back as lists)."""
  if isinstance(tree, Mapping):
    if "__ndarray__" in tree:
      return np.asarray(tree["__ndarray__"], dtype=np.dtype(tree["dtype"])).reshape(tree["shape"])
    return {k: from_jsonable(v) for k, v in tree.items()}
  if isinstance(tree, list):
    return [from_jsonable(v) for v in tree]
  return tree


def _allgather_json(value: Any) -> list[Any]:
  """``[value of process 0, value of process 1, ...]`` on every process (JSON-able values)."""
  if jax.process_count() == 1:
    return [value]
  data = np.frombuffer(json.dumps(value).encode(), np.uint8)
  lengths = multihost_utils.process_allgather(np.asarray([data.size], np.int32))
  padded = np.zeros(int(lengths.max()), np.uint8)
  padded[:data.size] = data
  gathered = multihost_utils.process_allgather(padded)
  return [json.loads(bytes(row[:n]).decode()) for row, n in zip(gathered, lengths.reshape(-1))]


def _all_processes_ok(ok: bool) -> bool:
  if jax.process_count() == 1:
    return ok
  return bool(multihost_utils.process_allgather(np.asarray([int(ok)], np.int32)).min())


class Checkpointer:
  """The train state and its companions (data position, normalisation stats, config) per step."""

  def __init__(self, workdir: str | os.PathLike, keep: int, async_save: bool = True):
    """
    Args:
      workdir: the run's directory; checkpoints go to ``<workdir>/checkpoints``.
      keep: ``config.train.keep_checkpoints``, the number of most recent steps kept.
      async_save: write in a background thread while training goes on (orbax's default).
    """
    self.workdir = os.path.abspath(os.fspath(workdir))
    self.directory = os.path.join(self.workdir, "checkpoints")
    options = ocp.CheckpointManagerOptions(
        max_to_keep=int(keep), create=True, cleanup_tmp_directories=True,
        enable_async_checkpointing=async_save)
    self._manager = ocp.CheckpointManager(
        self.directory, options=options, item_handlers=_handlers(ocp.StandardCheckpointHandler()))

  # ----------------------------------------------------------------------------------------------
  def all_steps(self) -> list[int]:
    """Complete steps on disk (temporary directories of unfinished saves are not steps)."""
    self._manager.reload()
    return sorted(self._manager.all_steps())

  def latest_step(self) -> int | None:
    steps = self.all_steps()
    return steps[-1] if steps else None

  def step_dir(self, step: int) -> str:
    return os.path.join(self.directory, str(step))

  def save(self, step: int, state: Any, data_position: Any, norm_stats: Any,
           config_json: Mapping[str, Any]) -> None:
    """Saves ``state`` as step ``step``; every process calls this (orbax's collective save).

    Args:
      data_position: this process's ``loader.state()``; positions of all processes are gathered
        so that each can restore its own.
      norm_stats: nested dict of arrays (``loader.norm_stats``).
      config_json: ``json.loads(config.to_json_best_effort())``.
    """
    positions = _allgather_json(data_position)
    args = ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        data=ocp.args.JsonSave({"process_count": jax.process_count(), "positions": positions}),
        norm_stats=ocp.args.JsonSave(to_jsonable(norm_stats or {})),
        config=ocp.args.JsonSave(dict(config_json)),
    )
    self._manager.save(int(step), args=args, force=True)

  def wait(self) -> None:
    """Blocks until a background save is on disk."""
    self._manager.wait_until_finished()

  def close(self) -> None:
    self._manager.wait_until_finished()
    self._manager.close()

  # ----------------------------------------------------------------------------------------------
  def restore(self, step: int, abstract_state: Any) -> dict:
    """Restores one step.

    Args:
      abstract_state: pytree of ``jax.ShapeDtypeStruct`` carrying the target ``sharding`` of every
        leaf (``jax.eval_shape`` of the init, with :func:`fisjax.training.sharding.state_shardings`):
        arrays are read straight into those shardings, on every process.

    Returns:
      ``{"step", "state", "data_position" (this process's, or None when the process count
      changed), "norm_stats", "config"}``.
    """
    out = self._manager.restore(int(step), args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        data=ocp.args.JsonRestore(),
        norm_stats=ocp.args.JsonRestore(),
        config=ocp.args.JsonRestore(),
    ))
    data = out["data"] or {}
    position = None
    if data.get("process_count") == jax.process_count():
      position = data["positions"][jax.process_index()]
    else:
      warnings.warn(
          f"checkpoint {self.step_dir(step)} was written by {data.get('process_count')} processes, "
          f"this run has {jax.process_count()}: the data position cannot be restored per process, "
          "so every process restarts its data stream.", stacklevel=2)
    return {"step": int(step), "state": out["state"], "data_position": position,
            "norm_stats": from_jsonable(out["norm_stats"]), "config": out["config"]}

  def restore_latest(self, abstract_state: Any) -> dict | None:
    """Restores the newest step that loads; ``None`` when there is none.

    A step that fails to load (deleted or truncated files) is reported with a warning naming its
    directory and the error, moved to ``<workdir>/checkpoints_corrupted/`` (so that this run can
    save that step again), and the previous step is tried.
    """
    for step in reversed(self.all_steps()):
      error = None
      try:
        restored = self.restore(step, abstract_state)
      except Exception as e:  # noqa: BLE001  (orbax/tensorstore raise many kinds)
        error = e
      if _all_processes_ok(error is None):
        return restored
      self._set_aside(step, error)
    return None

  def _set_aside(self, step: int, error: BaseException | None) -> None:
    path = self.step_dir(step)
    target = os.path.join(self.workdir, "checkpoints_corrupted", f"{step}.{int(time.time())}")
    warnings.warn(
        f"checkpoint {path} is corrupted and cannot be restored "
        f"({type(error).__name__ if error else 'failed on another process'}: {error}); "
        f"moving it to {target} and trying the previous checkpoint.", stacklevel=3)
    if jax.process_index() == 0:
      os.makedirs(os.path.dirname(target), exist_ok=True)
      shutil.move(path, target)
    if jax.process_count() > 1:
      multihost_utils.sync_global_devices(f"fisjax_set_aside_{step}")
    self._manager.reload()


def load_for_inference(workdir: str | os.PathLike, step: int | None = None,
                       ema: bool = False) -> dict:
  """Params, normalisation stats and config of a run, for evaluation and serving.

  Only the params (or EMA params) are read, not the optimizer state, onto this process's first
  local device whatever mesh wrote them. A LoRA run's adapters come merged into the kernels
  (:func:`fisjax.models.lora.merge`): the params are the model's plain tree.

  Args:
    workdir: the run's directory (holding ``checkpoints/``).
    step: defaults to the latest complete step.
    ema: return ``ema_params`` instead of ``params`` (error if the run had no EMA).

  Returns:
    ``{"step", "params", "norm_stats", "config"}`` with ``config`` the saved JSON dict.
  """
  directory = os.path.join(os.path.abspath(os.fspath(workdir)), "checkpoints")
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"no checkpoints directory {directory}")
  manager = ocp.CheckpointManager(
      directory, options=ocp.CheckpointManagerOptions(read_only=True),
      item_handlers=_handlers(ocp.PyTreeCheckpointHandler()))
  try:
    steps = sorted(manager.all_steps())
    if not steps:
      raise FileNotFoundError(f"no complete checkpoint under {directory}")
    step = steps[-1] if step is None else int(step)
    tree = manager.item_metadata(step)["state"].tree
    key = "ema_params" if ema else "params"
    if key not in tree:
      raise KeyError(f"checkpoint {directory}/{step} has no {key!r} (it has {sorted(tree)}); "
                     "EMA params need config.train.ema_decay > 0")
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = {key: jax.tree.map(
        lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), tree[key])}
    out = manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.PyTreeRestore(
            target, restore_args=jax.tree.map(lambda _: ocp.ArrayRestoreArgs(sharding=device),
                                              target),
            partial_restore=True),
        norm_stats=ocp.args.JsonRestore(), config=ocp.args.JsonRestore()))
  finally:
    manager.close()
  # A LoRA run's adapters are folded into the kernels: the policy and an export see plain params.
  params = lora.merge(out["state"][key], (out["config"].get("model") or {}).get("lora"))
  return {"step": step, "params": params,
          "norm_stats": from_jsonable(out["norm_stats"]), "config": out["config"]}


def export_for_inference(workdir: str | os.PathLike, out_workdir: str | os.PathLike,
                         step: int | None = None, ema: bool = False) -> str:
  """Writes a policy-only copy of one step of a run: the params (or EMA params, stored as
  ``params``), normalisation stats and config, without the optimizer state (a third of the size
  under AdamW). :func:`fisjax.load_policy` and ``eval.py`` read ``out_workdir`` as they read the
  run; training cannot resume from it.

  Args:
    workdir: the run's directory (holding ``checkpoints/``).
    out_workdir: where ``checkpoints/<step>/`` is written; it must not hold checkpoints yet.
    step: defaults to the latest complete step.
    ema: export the EMA params (the run needs ``train.ema_decay > 0``).

  Returns:
    The written step directory.
  """
  out = os.path.abspath(os.fspath(out_workdir))
  if os.path.abspath(os.fspath(workdir)) == out:
    raise ValueError(f"export_for_inference: out_workdir {out} is the run's own workdir")
  existing = os.path.join(out, "checkpoints")
  if os.path.isdir(existing) and os.listdir(existing):
    raise FileExistsError(f"export_for_inference: {existing} already holds checkpoints")
  restored = load_for_inference(workdir, step=step, ema=ema)
  checkpointer = Checkpointer(out, keep=1, async_save=False)
  try:
    checkpointer.save(restored["step"], {"params": restored["params"]}, data_position=None,
                      norm_stats=restored["norm_stats"], config_json=restored["config"])
    checkpointer.wait()
  finally:
    checkpointer.close()
  return checkpointer.step_dir(restored["step"])


def main(argv=None) -> int:
  """``python -m fisjax.training.checkpoint --workdir RUN --out DIR [--step N] [--ema]``: the
  policy-only copy of :func:`export_for_inference`, for shipping a trained policy."""
  import argparse  # noqa: PLC0415

  parser = argparse.ArgumentParser(
      prog="python -m fisjax.training.checkpoint",
      description="Writes a policy-only copy of a run's checkpoint (params, stats, config; no "
                  "optimizer state) that load_policy and eval.py read.")
  parser.add_argument("--workdir", required=True, help="the training run's workdir")
  parser.add_argument("--out", required=True, help="the new workdir to write")
  parser.add_argument("--step", type=int, default=None, help="step to export (default: latest)")
  parser.add_argument("--ema", action="store_true", help="export the EMA params")
  args = parser.parse_args(argv)
  try:
    path = export_for_inference(args.workdir, args.out, step=args.step, ema=args.ema)
  except (FileNotFoundError, FileExistsError, KeyError, ValueError) as e:
    raise SystemExit(f"python -m fisjax.training.checkpoint: {e}") from None
  size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)
  print(f"exported {path} ({size / 2**20:.1f} MiB)")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
