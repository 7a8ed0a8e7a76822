"""Batched evaluation in the MJX suite: rollouts, success tables, plots and GIFs.

    out = fisjax.eval.report.new_evaluation_dir("runs/tiny/eval", "my_check")  # a new folder
    summary = fisjax.eval.evaluate(fisjax.load_policy("runs/tiny"), config, out_dir=out)

``eval.py`` is the command-line front end (README, "Quick start"). Diagnostics of a policy's
failures: ``python -m fisjax.eval.offline`` (on the training data, no simulator) and
``python -m fisjax.eval.imitation`` (along the scripted expert's episodes).
"""

from fisjax.eval import evaluate as evaluate_lib
from fisjax.eval import report, rollout
from fisjax.eval.evaluate import evaluate, resolve_tasks
from fisjax.eval.rollout import PolicyController, ScriptedController, TaskResult, rollout_task

__all__ = ["evaluate", "resolve_tasks", "report", "rollout", "rollout_task", "PolicyController",
           "ScriptedController", "TaskResult", "evaluate_lib"]
