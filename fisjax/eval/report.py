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
"""

from __future__ import annotations

import json
import os
from typing import Any, Iterable, Mapping, Sequence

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
  """Writes ``results.json``, ``results.md``, ``success.png`` and ``gifs/`` into ``out_dir``."""
  os.makedirs(out_dir, exist_ok=True)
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
