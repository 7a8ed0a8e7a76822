"""Success tables in the paper's Table 1 layout, ``results.json``, a bar chart and GIFs.

Statistics: a task's success rate is the fraction of its ``seeds x episodes`` episodes that
succeeded; its spread is the standard deviation (``ddof=0``) of its per-seed rates. The mean
success is the mean over the evaluated tasks, and its spread the standard deviation over seeds
of the per-seed means over tasks (the paper's "mean S.R. & var" column).

Speed: ``control_hz`` is the rate of the batched control steps of the policy alone (every
episode in the batch gets one action per step, so it is each simulated robot's control
frequency at that batch size); ``actions_per_second`` is ``control_hz x batch``, the actions the
policy produces per second over the batch; ``loop_hz`` counts policy and env step together.
Compilation is excluded from all three and reported as ``compile_s``.

Where evaluations go (``eval.py``): each in a folder of its own under ``<workdir>/eval/``, named
by :func:`evaluation_name` (step, tasks, episodes x seeds, base seed, domain variations) and
made by :func:`new_evaluation_dir` (a time stamp appended when that name is taken), so that no
evaluation ever overwrites another. :func:`record_evaluation` then lists it in
``eval/index.json`` and ``eval/index.md`` and points ``eval/latest`` (a relative symlink) and
``eval/latest.txt`` (the folder's name, for file systems without symlinks) at it.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from fisjax.eval.rollout import TaskResult
from fisjax.sim import media


def summarize(results: Sequence[TaskResult], *, batch: int,
              skipped: Mapping[str, str] | None = None, meta: Mapping[str, Any] | None = None,
              all_tasks: Sequence[str] | None = None) -> dict:
  """The JSON-able summary of an evaluation (see the module docstring for the statistics)."""
  if not results:
    raise ValueError("summarize: no task was evaluated")
  tasks = {}
  for r in results:
    per_seed = r.success.mean(axis=1)
    tasks[r.task] = {
        "success_rate": float(r.success.mean()),
        "std_over_seeds": float(per_seed.std()),
        "per_seed": [float(x) for x in per_seed],
        "episodes": int(r.success.size),
        "successes": int(r.success.sum()),
        "mean_length": float(r.length.mean()),
        "compile_s": float(r.compile_time),
        "policy_s": float(r.policy_time),
        "env_s": float(r.env_time),
        "env_steps": int(r.env_calls),
        # Each batched env step (s), to see where the env's time goes.
        "env_step_s": [round(float(t), 4) for t in r.env_step_times],
    }
  seeds = {r.success.shape[0] for r in results}
  if len(seeds) != 1:
    raise ValueError(f"summarize: tasks were run with different numbers of seeds {sorted(seeds)}")
  seed_means = np.mean([r.success.mean(axis=1) for r in results], axis=0)  # [seeds]
  policy_time = sum(r.policy_time for r in results)
  policy_calls = sum(r.policy_calls for r in results)
  env_time = sum(r.env_time for r in results)
  env_calls = sum(r.env_calls for r in results)
  control_hz = policy_calls / policy_time if policy_time > 0 else float("nan")
  loop_calls = min(policy_calls, env_calls)
  loop_time = (policy_time / max(policy_calls, 1) + env_time / max(env_calls, 1)) * loop_calls
  out = {
      "mean_success": float(seed_means.mean()),
      "std_over_seeds": float(seed_means.std()),
      "per_seed_mean": [float(x) for x in seed_means],
      "tasks": tasks,
      "order": [t for t in (all_tasks or tasks) if t in tasks or t in (skipped or {})],
      "skipped": dict(skipped or {}),
      "speed": {
          "batch": int(batch),
          "control_hz": float(control_hz),
          "actions_per_second": float(control_hz * batch),
          "loop_hz": float(loop_calls / loop_time) if loop_time > 0 else float("nan"),
          "policy_steps": int(policy_calls),
          "policy_s": float(policy_time),
          "env_steps": int(env_calls),
          "env_s": float(env_time),
          "compile_s": float(sum(r.compile_time for r in results)),
      },
  }
  out.update(dict(meta or {}))
  return out


def _title(task: str) -> str:
  return task.replace("_", " ")


def markdown_table(summary: Mapping[str, Any], method: str = "fisjax") -> str:
  """Table 1's layout: one row, per-task success rates, mean +- std over seeds, Hz."""
  order = summary["order"]
  head = ["Method", *(_title(t) for t in order), "Mean S.R. & Var", "Hz"]
  cells = [method]
  for t in order:
    cells.append(f"{summary['tasks'][t]['success_rate']:.2f}" if t in summary["tasks"] else "—")
  cells.append(f"{summary['mean_success']:.2f} ± {summary['std_over_seeds']:.2f}")
  cells.append(f"{summary['speed']['control_hz']:.1f} Hz")
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
           "| " + " | ".join(cells) + " |", ""]
  lines += ["| task | success (mean ± std over seeds) | per seed | episodes | mean decisions |",
            "|---|---|---|---|---|"]
  for t in order:
    if t in summary["tasks"]:
      r = summary["tasks"][t]
      per_seed = ", ".join(f"{x:.2f}" for x in r["per_seed"])
      lines.append(f"| {t} | {r['success_rate']:.2f} ± {r['std_over_seeds']:.2f} | {per_seed} | "
                   f"{r['episodes']} | {r['mean_length']:.1f} |")
    else:
      lines.append(f"| {t} | skipped: {summary['skipped'][t]} | | | |")
  sp = summary["speed"]
  n_eval = len(summary["tasks"])
  lines += ["", f"Mean over the {n_eval} evaluated task{'s' * (n_eval != 1)}: "
            f"**{summary['mean_success']:.3f} ± {summary['std_over_seeds']:.3f}** "
            "(std over seeds of the per-seed means).",
            f"Speed (policy only, batch {sp['batch']}): {sp['control_hz']:.1f} control steps/s "
            f"per env, {sp['actions_per_second']:.0f} actions/s over the batch; with the env "
            f"step: {sp['loop_hz']:.1f} steps/s. Compilation: {sp['compile_s']:.0f} s."]
  return "\n".join(lines) + "\n"


def bar_chart(summary: Mapping[str, Any], path: str, title: str = "") -> None:
  """Per-task success rates with the spread over seeds as error bars, and the mean."""
  import matplotlib  # noqa: PLC0415
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # noqa: PLC0415

  tasks = [t for t in summary["order"] if t in summary["tasks"]]
  rates = [summary["tasks"][t]["success_rate"] for t in tasks]
  errs = [summary["tasks"][t]["std_over_seeds"] for t in tasks]
  fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(tasks) + 1.5), 3.2), dpi=120)
  ax.bar(range(len(tasks)), rates, yerr=errs, capsize=3, color="#4c72b0")
  ax.axhline(summary["mean_success"], color="#c44e52", ls="--", lw=1,
             label=f"mean {summary['mean_success']:.2f} ± {summary['std_over_seeds']:.2f}")
  ax.set_xticks(range(len(tasks)), [_title(t) for t in tasks], rotation=30, ha="right")
  ax.set_ylim(0, 1.05)
  ax.set_ylabel("success rate")
  ax.legend(loc="upper right", fontsize=8)
  if title:
    ax.set_title(title, fontsize=9)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path)
  plt.close(fig)


def save_gifs(results: Iterable[TaskResult], folder: str, fps: float = 4.0,
              scale: int = 4) -> list[str]:
  """GIFs of the recorded episodes: ``<folder>/<task>_<i>_{success,failure}.gif``."""
  paths = []
  for r in results:
    for i, (frames, ok) in enumerate(zip(r.frames, r.frame_success)):
      path = os.path.join(folder, f"{r.task}_{i}_{'success' if ok else 'failure'}.gif")
      media.save_gif(np.asarray(frames), path, fps=fps, scale=scale)
      paths.append(path)
  return paths


def write_report(summary: Mapping[str, Any], results: Sequence[TaskResult], out_dir: str,
                 method: str = "fisjax") -> dict[str, str]:
  """Writes ``results.json``, ``results.md``, ``success.png`` and ``gifs/`` into ``out_dir``.

  Raises:
    FileExistsError: ``out_dir`` holds an evaluation already (its ``results.json``): never
      overwritten; :func:`new_evaluation_dir` gives a fresh folder.
  """
  os.makedirs(out_dir, exist_ok=True)
  if os.path.exists(os.path.join(out_dir, "results.json")):
    raise FileExistsError(f"{out_dir} holds an evaluation already (results.json); it is not "
                          "overwritten: write into a new folder")
  paths = {"json": os.path.join(out_dir, "results.json"),
           "markdown": os.path.join(out_dir, "results.md"),
           "chart": os.path.join(out_dir, "success.png")}
  with open(paths["json"], "w") as f:
    json.dump(summary, f, indent=1)
  with open(paths["markdown"], "w") as f:
    f.write(f"# Evaluation: {method}\n\n" + markdown_table(summary, method))
  bar_chart(summary, paths["chart"], title=method)
  gifs = save_gifs(results, os.path.join(out_dir, "gifs"))
  if gifs:
    paths["gifs"] = os.path.join(out_dir, "gifs")
  return paths


def final_line(summary: Mapping[str, Any]) -> str:
  """The last line eval.py prints."""
  return f"mean success: {summary['mean_success']:.3f} +- {summary['std_over_seeds']:.3f}"


# ------------------------------------------------------------------------------------------------
# One folder per evaluation, an index of them, the latest linked.

INDEX_JSON, INDEX_MD, LATEST, LATEST_TXT = "index.json", "index.md", "latest", "latest.txt"


def evaluation_name(step: int, tasks: Sequence[str] | str, episodes: int, seeds: int,
                    seed: int = 0, domain: str = "", temporal_ensemble: bool = False) -> str:
  """``step800_all_20x3_seed0`` (``_<domain>`` appended with domain variations, ``_ensemble``
  with temporal ensembling, which changes the policy's actions): an evaluation's folder name.
  ``tasks`` is ``"all"`` or the task names (joined by ``+``; a long list is shortened to its
  first two names and a hash of all)."""
  if isinstance(tasks, str):
    tasks = [t.strip() for t in tasks.split(",") if t.strip()]
  label = "+".join(tasks)
  if len(label) > 48:
    digest = hashlib.sha1(label.encode()).hexdigest()[:8]
    label = f"{'+'.join(tasks[:2])}+{len(tasks) - 2}more-{digest}"
  name = f"step{int(step)}_{label}_{int(episodes)}x{int(seeds)}_seed{int(seed)}"
  if domain and domain != "none":
    name += f"_{domain}"
  if temporal_ensemble:
    name += "_ensemble"
  return re.sub(r"[^A-Za-z0-9_.+-]", "-", name)


def new_evaluation_dir(root: str, name: str) -> str:
  """Creates and returns ``<root>/<name>``, or ``<root>/<name>_<YYYYmmdd-HHMMSS>[_<k>]`` when
  that exists: a folder no earlier evaluation wrote (created atomically, ``os.mkdir``)."""
  os.makedirs(root, exist_ok=True)
  stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
  for candidate in [name, f"{name}_{stamp}"] + [f"{name}_{stamp}_{i}" for i in range(2, 1000)]:
    path = os.path.join(root, candidate)
    try:
      os.mkdir(path)
      return path
    except FileExistsError:
      continue
  raise FileExistsError(f"no free folder name for {name!r} under {root}")


def read_index(root: str) -> list[dict]:
  """The entries of ``<root>/index.json`` (oldest first; empty when there is none)."""
  path = os.path.join(root, INDEX_JSON)
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return json.load(f)


def _write_atomic(path: str, text: str) -> None:
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "w") as f:
    f.write(text)
  os.replace(tmp, path)


def record_evaluation(root: str, out_dir: str, summary: Mapping[str, Any]) -> dict:
  """Lists the evaluation in ``out_dir`` (a folder under ``root``) in ``<root>/index.json`` and
  ``index.md``, and points ``<root>/latest`` and ``latest.txt`` at it. Returns its entry."""
  name = os.path.relpath(os.path.abspath(out_dir), os.path.abspath(root))
  entry = {
      "dir": name, "step": summary.get("step"), "tasks": list(summary.get("tasks", {})),
      "skipped": sorted(summary.get("skipped", {})),
      "episodes_per_seed": summary.get("episodes_per_seed"), "seeds": summary.get("seeds"),
      "seed": summary.get("seed"), "domain": summary.get("domain", "none"),
      "mean_success": summary.get("mean_success"),
      "std_over_seeds": summary.get("std_over_seeds"), "date": summary.get("date"),
      "checkpoint": summary.get("checkpoint"), "command": summary.get("command"),
  }
  entries = [e for e in read_index(root) if e.get("dir") != name] + [entry]
  _write_atomic(os.path.join(root, INDEX_JSON), json.dumps(entries, indent=1))
  lines = ["# Evaluations", "", f"Latest: [{name}]({name}/results.md)", "",
           "| folder | step | tasks | episodes x seeds | seed | domain | mean success | date |",
           "|---|---|---|---|---|---|---|---|"]
  for e in reversed(entries):
    mean = (f"{e['mean_success']:.3f} ± {e['std_over_seeds']:.3f}"
            if e.get("mean_success") is not None else "")
    lines.append(f"| [{e['dir']}]({e['dir']}/results.md) | {e.get('step')} | "
                 f"{len(e.get('tasks') or [])} | {e.get('episodes_per_seed')} x {e.get('seeds')} "
                 f"| {e.get('seed')} | {e.get('domain')} | {mean} | {e.get('date')} |")
  _write_atomic(os.path.join(root, INDEX_MD), "\n".join(lines) + "\n")
  _write_atomic(os.path.join(root, LATEST_TXT), name + "\n")
  link = os.path.join(root, LATEST)
  if os.path.islink(link) or not os.path.exists(link):
    tmp = f"{link}.tmp{os.getpid()}"
    try:
      if os.path.lexists(tmp):
        os.remove(tmp)
      os.symlink(name, tmp)
      os.replace(tmp, link)  # atomic: a reader sees the old or the new target
    except OSError:
      pass  # no symlinks here (some network and Windows file systems): latest.txt says it
  return entry


def latest_evaluation(root: str) -> str | None:
  """The folder of the latest evaluation under ``root`` (from ``latest.txt``), or None."""
  path = os.path.join(root, LATEST_TXT)
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return os.path.join(root, f.read().strip())
