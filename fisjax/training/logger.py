"""Metrics of a run: ``metrics.jsonl``, TensorBoard event files and the learning-curve PNG.

Only process 0 writes (the trainer builds a :class:`MetricsLogger` there and nowhere else).
One JSONL record per logging interval::

    {"step": 40, "loss": 0.61, "l_fast": 0.42, "l_slow": 0.19, "grad_norm": 1.3, "lr": 0.0003,
     "steps_per_sec": 2.1, "wall_time": 35.2}

Loss-like values are means over the steps of the interval; ``lr`` is the last step's.

The file is only ever appended to. A run that starts where records exist (a resume, or a restart
after a crash) first writes a marker ``{"event": "resume", "step": S, "time": ...}``: the
records of steps after ``S`` before it were written by a run that died before its next
checkpoint, and are redone after it. :func:`read_metrics` returns the run's history as it
stands (one record per step, markers left out); ``raw=True`` every line as written.
"""

from __future__ import annotations

import datetime
import json
import os
from collections.abc import Mapping

METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "learning_curve.png"


def read_metrics(workdir: str, raw: bool = False) -> list[dict]:
  """The records of ``<workdir>/metrics.jsonl`` (empty when there is none).

  Args:
    raw: every record as written, resume markers included. Otherwise the history as it stands:
      at each resume marker of step ``S`` the earlier records after ``S`` are dropped (the
      resumed run redid those steps), and the markers are left out.
  """
  path = os.path.join(workdir, METRICS_FILE)
  if not os.path.exists(path):
    return []
  with open(path) as f:
    records = [json.loads(line) for line in f if line.strip()]
  if raw:
    return records
  out = []
  for r in records:
    if r.get("event") == "resume":
      out = [x for x in out if x.get("step", 0) <= r.get("step", 0)]
    elif "event" not in r:
      out.append(r)
  return out


class MetricsLogger:
  """Appends records to ``metrics.jsonl`` and, if asked, to TensorBoard event files."""

  def __init__(self, workdir: str, tensorboard: bool, resume_step: int = 0):
    """
    Args:
      workdir: the run's directory.
      tensorboard: also write TensorBoard event files (through tensorboardX: ``tf.summary``
        needs the separate ``tensorboard`` package, which TensorFlow 2.21 no longer pulls in,
        and a 10 s TensorFlow import; tensorboardX imports in under a second).
      resume_step: the step this run starts from. Where the file holds records already, a
        resume marker of this step is appended (the module docstring); nothing is removed.
    """
    self.path = os.path.join(workdir, METRICS_FILE)
    if os.path.exists(self.path) and os.path.getsize(self.path) > 0:
      marker = {"event": "resume", "step": int(resume_step),
                "time": datetime.datetime.now().isoformat(timespec="seconds"), "pid": os.getpid()}
      with open(self.path, "a") as f:
        f.write(json.dumps(marker) + "\n")
    self._tb = None
    if tensorboard:
      import tensorboardX  # noqa: PLC0415  (only logging needs it)
      self._tb = tensorboardX.SummaryWriter(logdir=workdir)

  def write(self, step: int, record: Mapping[str, float]) -> None:
    record = {"step": int(step), **{k: float(v) for k, v in record.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(record) + "\n")
    if self._tb is not None:
      for key, value in record.items():
        if key != "step":
          self._tb.add_scalar(f"train/{key}", value, global_step=int(step))

  def close(self) -> None:
    if self._tb is not None:
      self._tb.flush()
      self._tb.close()


def plot_learning_curve(workdir: str) -> str | None:
  """Writes ``<workdir>/learning_curve.png`` (loss, l_fast, l_slow against step); returns its
  path, or None when there are no records."""
  records = read_metrics(workdir)
  if not records:
    return None
  import matplotlib  # noqa: PLC0415  (matplotlib only when a curve is drawn)
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # noqa: PLC0415

  by_step = {r["step"]: r for r in records}  # the last record of a step wins
  steps = sorted(by_step)
  fig, (ax_loss, ax_lr) = plt.subplots(1, 2, figsize=(10, 3.8))
  for key in ("loss", "l_fast", "l_slow"):
    if any(key in by_step[s] for s in steps):
      xs = [s for s in steps if key in by_step[s]]
      ax_loss.plot(xs, [by_step[s][key] for s in xs], label=key)
  ax_loss.set_xlabel("step")
  ax_loss.set_ylabel("loss")
  if all(v > 0 for line in ax_loss.get_lines() for v in line.get_ydata()):
    ax_loss.set_yscale("log")
  ax_loss.legend()
  ax_loss.grid(alpha=0.3)
  ax_lr.plot(steps, [by_step[s].get("lr", float("nan")) for s in steps])
  ax_lr.set_xlabel("step")
  ax_lr.set_ylabel("learning rate")
  ax_lr.grid(alpha=0.3)
  fig.suptitle(os.path.basename(os.path.abspath(workdir)))
  fig.tight_layout()
  path = os.path.join(workdir, CURVE_FILE)
  fig.savefig(path, dpi=100)
  plt.close(fig)
  return path
