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
then warns naming it, moves it (files kept, never deleted) to ``<workdir>/checkpoints_corrupted/``
and uses the previous step; :func:`load_for_inference` skips it with a warning and changes
nothing. A step that reads but is of another config or shape, or a policy-only export, is no
damage: resuming from it raises :class:`NotResumableError` (or the trainer's
:class:`fisjax.training.guard.WorkdirError`) and nothing is moved.

``python -m fisjax.training.checkpoint --workdir RUN --out DIR`` (:func:`export_for_inference`)
writes the policy-only copy of a step, for shipping: ``state/`` then holds ``{"params"}`` alone.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from fisjax.models import lora
from fisjax.training import guard

_JSON_ITEMS = ("data", "norm_stats", "config")


class NotResumableError(guard.WorkdirError):
  """A checkpoint that is readable but cannot be resumed from by this run: a policy-only export,
  or a state of other arrays than the model this config builds. Not damage: nothing is moved."""


def state_mismatch(tree: Mapping[str, Any], abstract_state: Mapping[str, Any]) -> str | None:
  """Why the saved state (``tree``, :meth:`Checkpointer.state_metadata`) cannot be restored as
  ``abstract_state`` (the train state this config builds), or None when it can: other top-level
  entries, another number of arrays, or an array of another shape (paths as in the new state)."""
  if set(tree) == {"params"} and set(abstract_state) != {"params"}:
    return ("it is a policy-only export (python -m fisjax.training.checkpoint --out: params, "
            "stats and config, no optimizer state), which eval.py and load_policy read but "
            "training cannot resume; train in a new --workdir, or resume the original run")
  if set(tree) != set(abstract_state):
    return (f"its state holds {sorted(tree)}, this config's {sorted(abstract_state)} (e.g. "
            "train.ema_decay turned on or off)")
  for key in sorted(abstract_state):
    want = jax.tree_util.tree_flatten_with_path(abstract_state[key])[0]
    have = jax.tree.leaves(tree[key])
    if len(want) != len(have):
      return f"its state[{key!r}] holds {len(have)} arrays, this config's {len(want)}"
    for (path, w), h in zip(want, have):
      if tuple(w.shape) != tuple(getattr(h, "shape", ())):
        return (f"its state[{key!r}]{jax.tree_util.keystr(path)} has shape "
                f"{tuple(getattr(h, 'shape', ()))}, this config's {tuple(w.shape)}")
  return None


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
        leaf (``jax.eval_shape`` of the init, with
        :func:`fisjax.training.sharding.state_shardings`):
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

  def read_config(self, step: int) -> dict:
    """The config JSON that step ``step`` was saved with (raises when it cannot be read)."""
    out = self._manager.restore(int(step), args=ocp.args.Composite(config=ocp.args.JsonRestore()))
    if not isinstance(out["config"], dict):
      raise ValueError(f"its config is {type(out['config']).__name__}, expected a JSON object")
    return out["config"]

  def state_metadata(self, step: int) -> Any:
    """The saved state's tree of array metadata (shapes, dtypes), read without the arrays;
    raises when it cannot be read (e.g. a deleted ``state/_METADATA``)."""
    meta = self._manager.item_metadata(int(step))
    tree = None if meta is None else meta["state"]
    tree = getattr(tree, "tree", tree)
    if not isinstance(tree, Mapping):
      raise ValueError(f"the state's metadata ({self.step_dir(step)}/state/_METADATA) is "
                       "missing or unreadable")
    return tree

  def restore_latest(self, abstract_state: Any,
                     check_config: Callable[[int, dict], Any] | None = None) -> dict | None:
    """Restores the newest step that loads; ``None`` when there is none.

    For each step, newest first: its config and state metadata are read; if they cannot be, the
    step is damaged. Then ``check_config(step, saved_config)`` may refuse the resume (it raises;
    the trainer's refuses a changed config, :mod:`fisjax.training.guard`), a policy-only export
    or a state whose arrays differ from ``abstract_state`` raise :class:`NotResumableError`
    (neither is damage), and the state is restored; a failure there is damage too. A damaged
    step is reported with a warning naming its directory and the error, moved (never deleted) to
    ``<workdir>/checkpoints_corrupted/`` so that this run can save that step again, and the
    previous step is tried.

    Raises:
      NotResumableError: the newest readable step is a policy-only export, or its state's
        arrays do not match ``abstract_state``. Nothing is moved.
    """
    for step in reversed(self.all_steps()):
      error, saved, tree = None, None, None
      try:
        saved, tree = self.read_config(step), self.state_metadata(step)
      except Exception as e:
        error = e
      if not _all_processes_ok(error is None):
        self._set_aside(step, error)
        continue
      if check_config is not None:
        check_config(step, saved)
      mismatch = state_mismatch(tree, abstract_state)
      if mismatch:
        raise NotResumableError(f"cannot resume from {self.step_dir(step)}: {mismatch}")
      try:
        restored = self.restore(step, abstract_state)
      except Exception as e:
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


class UnreadableCheckpointError(RuntimeError):
  """An explicitly requested checkpoint step exists but cannot be read (damaged files)."""


def _read_for_inference(manager, directory: str, step: int, ema: bool) -> dict:
  """One step's params (or EMA params), stats and config onto the first local device."""
  meta = manager.item_metadata(step)
  tree = None if meta is None else getattr(meta["state"], "tree", meta["state"])
  if not isinstance(tree, Mapping):
    raise ValueError("the state's metadata (state/_METADATA) is missing or unreadable")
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
  # A LoRA run's adapters are folded into the kernels: the policy and an export see plain params.
  params = lora.merge(out["state"][key], (out["config"].get("model") or {}).get("lora"))
  return {"step": step, "params": params,
          "norm_stats": from_jsonable(out["norm_stats"]), "config": out["config"]}


def load_for_inference(workdir: str | os.PathLike, step: int | None = None,
                       ema: bool = False) -> dict:
  """Params, normalisation stats and config of a run, for evaluation and serving.

  Only the params (or EMA params) are read, not the optimizer state, onto this process's first
  local device whatever mesh wrote them. Nothing on disk is changed. A LoRA run's adapters
  come merged into the kernels (:func:`fisjax.models.lora.merge`): the params are the model's
  plain tree.

  Args:
    workdir: the run's directory (holding ``checkpoints/``).
    step: defaults to the latest complete step that reads: a damaged latest step (truncated or
      deleted files) is skipped with a warning naming it and the error, and the previous one
      used, as training resumes.
    ema: return ``ema_params`` instead of ``params`` (error if the run had no EMA).

  Returns:
    ``{"step", "params", "norm_stats", "config"}`` with ``config`` the saved JSON dict.

  Raises:
    FileNotFoundError: no checkpoints, or no step ``step``.
    UnreadableCheckpointError: step ``step`` (given) cannot be read; or, without ``step``, none.
    KeyError: ``ema`` of a run without EMA params.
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
    if step is not None:
      if int(step) not in steps:
        raise FileNotFoundError(f"no checkpoint step {step} under {directory}; its steps: {steps}")
      try:
        return _read_for_inference(manager, directory, int(step), ema)
      except KeyError:
        raise
      except Exception as e:
        raise UnreadableCheckpointError(
            f"checkpoint step {step} ({directory}/{step}) cannot be read: {type(e).__name__}: "
            f"{str(e)[:300]}; the run's other steps: {[s for s in steps if s != int(step)]}"
            ) from e
    errors = []
    for candidate in reversed(steps):
      try:
        restored = _read_for_inference(manager, directory, candidate, ema)
      except KeyError:
        raise
      except Exception as e:
        errors.append(f"{candidate}: {type(e).__name__}: {str(e)[:200]}")
        continue
      for skipped in errors:
        bad, why = skipped.split(": ", 1)
        warnings.warn(f"skipping checkpoint {directory}/{bad}: it cannot be read ({why}); "
                      f"using step {candidate}", stacklevel=2)
      return restored
    raise UnreadableCheckpointError(f"no checkpoint under {directory} can be read: "
                                    + "; ".join(errors))
  finally:
    manager.close()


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
