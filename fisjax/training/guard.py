"""What keeps a training run from being lost: one writer per workdir, a usable workdir, and a
resume that refuses a changed config instead of starting over (docs/design.md, "What fisjax
promises about your runs").

* :class:`WorkdirLock`: an exclusive ``fcntl.flock`` on ``<workdir>/lock/process_<i>`` held for
  the whole of ``train``. The kernel drops it when the process dies (also by SIGKILL), so no
  stale lock is ever left; a second trainer on the workdir fails at once with the holder's pid,
  host and start time, which the holder writes into the file. Each process of a multi-host job
  locks its own file (``process_<jax.process_index()>``), so the processes of one job never
  contend and a second job's process ``i`` meets the first's. On NFS, ``flock`` is carried by
  NFS byte-range locks (Linux >= 2.6.12), which lapse with the client's lease when a host dies.
* :func:`resume_config_changes`: the keys in which the requested config differs from the one a
  checkpoint was written with; only :data:`RESUME_SAFE_KEYS` may change on resume.
* :func:`check_workdir`: a workdir that is a file or cannot be written is an error up front.
"""

from __future__ import annotations

import datetime
import fcntl
import functools
import json
import os
import socket
import sys
from collections.abc import Callable
from typing import Any

import jax

#: Config keys that may differ between a checkpoint and the run resuming it (a key ending in
#: "." covers everything under it). They change how long the run goes, what it logs and keeps,
#: how the state is laid out on the devices and what ``eval.py`` does, not what the saved state
#: means: ``train.steps`` extends (or shortens) the run, and the schedule then spans the new
#: number of steps; ``train.mesh`` / ``fsdp_min_size`` restore the same arrays into other
#: shardings; ``data.prefetch`` and ``data.build_if_missing`` change no batch; ``init.*``
#: (pretrained weights) is read by a fresh run only.
RESUME_SAFE_KEYS = (
    "train.steps", "train.time_limit_s", "train.checkpoint_every", "train.keep_checkpoints",
    "train.log_every", "train.tensorboard", "train.compilation_cache_dir", "train.mesh.",
    "train.fsdp_min_size",
    "data.prefetch", "data.build_if_missing", "data.collect_workers", "eval.", "sim.domain.",
    "init.",
)


class WorkdirError(ValueError):
  """The workdir cannot be used as asked: a file, not writable, in use by another trainer, or
  holding a run this config cannot resume. Nothing in it was changed."""


# ------------------------------------------------------------------------------------------------
# The workdir itself.

def check_workdir(workdir: str) -> str:
  """Makes ``workdir`` (absolute path returned) or raises :class:`WorkdirError` when it is a
  file, or cannot be created or written."""
  workdir = os.path.abspath(os.fspath(workdir))
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise WorkdirError(f"--workdir {workdir} is a file, expected a directory (a new one, or a "
                       "run's to resume)")
  try:
    os.makedirs(workdir, exist_ok=True)
  except OSError as e:
    raise WorkdirError(f"--workdir {workdir} cannot be created: {e.strerror or e}") from None
  if not os.access(workdir, os.W_OK | os.X_OK):
    raise WorkdirError(f"--workdir {workdir} is not writable by this user")
  return workdir


# ------------------------------------------------------------------------------------------------
# One writer per workdir.

class WorkdirLock:
  """An exclusive, kernel-held lock on a workdir for one process of a training job.

  ``with WorkdirLock(workdir): ...``; :meth:`acquire` raises :class:`WorkdirError` naming the
  holder (pid, host, start time, command) when another process holds it.
  """

  def __init__(self, workdir: str, process_index: int | None = None):
    index = jax.process_index() if process_index is None else int(process_index)
    self.path = os.path.join(os.path.abspath(workdir), "lock", f"process_{index}")
    self._fd: int | None = None

  def holder(self) -> dict:
    """What the holder wrote into the lock file (``{}`` when unreadable)."""
    try:
      with open(self.path) as f:
        return json.loads(f.read() or "{}")
    except (OSError, ValueError):
      return {}

  def acquire(self) -> WorkdirLock:
    os.makedirs(os.path.dirname(self.path), exist_ok=True)
    # O_RDWR without O_TRUNC: the holder's record must survive a failed attempt to read it.
    fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
      os.close(fd)
      h = self.holder()
      who = (f"pid {h.get('pid', '?')} on host {h.get('host', '?')} (since {h.get('since', '?')}"
             f": {h.get('command', '?')})") if h else "another process"
      raise WorkdirError(
          f"workdir {os.path.dirname(os.path.dirname(self.path))} is in use by {who}; one "
          "trainer per workdir (the lock is released when that process ends, also if killed)"
          ) from None
    record = {"pid": os.getpid(), "host": socket.gethostname(),
              "since": datetime.datetime.now().isoformat(timespec="seconds"),
              "command": " ".join(sys.argv)}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(record).encode(), 0)
    self._fd = fd
    return self

  def release(self) -> None:
    if self._fd is not None:
      fcntl.flock(self._fd, fcntl.LOCK_UN)
      os.close(self._fd)
      self._fd = None

  def __enter__(self):
    return self.acquire()

  def __exit__(self, *exc):
    self.release()


def one_writer(train_fn: Callable) -> Callable:
  """Decorates ``train(config, workdir, ...)``: checks the workdir (:func:`check_workdir`) and
  holds its :class:`WorkdirLock` for the call."""

  @functools.wraps(train_fn)
  def wrapper(config, workdir, *args, **kwargs):
    workdir = check_workdir(workdir)
    with WorkdirLock(workdir):
      return train_fn(config, workdir, *args, **kwargs)

  return wrapper


# ------------------------------------------------------------------------------------------------
# Resuming.

def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  """Nested dicts -> ``{"a.b.c": leaf}`` (lists and tuples are leaves)."""
  if isinstance(tree, dict):
    out = {}
    for k, v in tree.items():
      out.update(flatten(v, f"{prefix}{k}."))
    return out
  return {prefix[:-1]: tree}


def is_resume_safe(key: str) -> bool:
  return any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUME_SAFE_KEYS)


def resume_config_changes(saved: dict, requested: dict) -> dict[str, list]:
  """How the requested config differs from a checkpoint's, by kind.

  Returns:
    ``{"unsafe": [...], "safe": [...], "added": [...], "removed": [...]}``, each a list of
    ``(key, saved value, requested value)``. ``added``: keys the saved config lacks (a newer
    fisjax added them; their value reproduces the old behaviour unless set otherwise), and
    ``removed`` the reverse: both are reported, not refused.
  """
  a, b = flatten(saved), flatten(requested)
  out = {"unsafe": [], "safe": [], "added": [], "removed": []}
  for key in sorted(set(a) | set(b)):
    if key not in a:
      out["added"].append((key, None, b[key]))
    elif key not in b:
      out["removed"].append((key, a[key], None))
    elif a[key] != b[key]:
      out["safe" if is_resume_safe(key) else "unsafe"].append((key, a[key], b[key]))
  return out


def check_resume_config(step_dir: str, saved: dict, requested: dict) -> list[str]:
  """Raises :class:`WorkdirError` listing every key outside :data:`RESUME_SAFE_KEYS` in which
  ``requested`` differs from ``saved`` (the config of checkpoint ``step_dir``); otherwise returns
  the changes to report (``"key: saved -> requested"``)."""
  changes = resume_config_changes(saved, requested)
  if changes["unsafe"]:
    listed = "; ".join(f"{k}: saved {x!r}, requested {y!r}" for k, x, y in changes["unsafe"])
    safe = ", ".join(k + ("*" if k.endswith(".") else "") for k in RESUME_SAFE_KEYS)
    raise WorkdirError(
        f"cannot resume {step_dir} with a changed config ({listed}). Only these keys may change "
        f"on resume: {safe}. Resume with the saved values, or train with this config in a new "
        "--workdir; nothing in this one was changed.")
  return ([f"{k}: {x!r} -> {y!r}" for k, x, y in changes["safe"]]
          + [f"{k}: (not in the checkpoint's config) -> {y!r}" for k, _, y in changes["added"]]
          + [f"{k}: {x!r} -> (not in this config)" for k, x, _ in changes["removed"]])
