"""Command-line pieces shared by the diagnostics (``python -m fisjax.eval.offline`` and
``python -m fisjax.eval.imitation``): which run, which checkpoint, where the table goes, and
inference-time model settings on top of the run's own."""

from __future__ import annotations

import argparse
import os
from typing import Any

import fisjax
from fisjax.inference import policy as policy_lib


def policy_parser(prog: str, description: str,
                  out_name: str | None = None) -> argparse.ArgumentParser:
  """A parser with ``--workdir``, ``--step``, ``--out`` (default ``<workdir>/<out_name>``; none
  when ``out_name`` is None) and ``--set model.KEY=VALUE`` (repeatable); the caller adds its own
  arguments."""
  parser = argparse.ArgumentParser(prog=prog, description=description)
  parser.add_argument("--workdir", default="runs/tiny", help="the training run")
  parser.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
  if out_name is not None:
    parser.add_argument("--out", default=None,
                        help=f"Markdown table (default <workdir>/{out_name})")
  parser.add_argument("--set", action="append", default=[], metavar="model.KEY=VALUE",
                      help="an inference-time model setting on top of the run's (repeatable; "
                           "a Python literal or a bare string), e.g. "
                           "model.diffusion.sample_timesteps=ddim20")
  return parser


def load_policy(args: argparse.Namespace, prog: str):
  """``(policy, overrides)``: the run's policy with ``args.set`` applied to its config.

  Raises:
    SystemExit: no run to load there, or its checkpoint cannot be read (the message as eval.py
      prints it, no traceback).
    ValueError: a setting outside ``model.*`` (only those act at inference), or a key the run's
      config does not have (``fisjax.apply_overrides`` names it and the valid ones).
  """
  workdir = os.path.abspath(args.workdir)
  try:
    policy = policy_lib.load_policy(workdir, step=args.step)
  except (FileNotFoundError, KeyError, policy_lib.UnreadableCheckpointError) as e:
    raise SystemExit(f"{prog}: cannot load a policy from {workdir}: {e}") from None
  overrides = fisjax.parse_overrides(args.set)
  not_model = [k for k in overrides if not k.startswith("model.")]
  if not_model:
    raise ValueError(f"--set: only model.* settings apply at inference, got {not_model}")
  if overrides:
    fisjax.apply_overrides(policy.config, overrides)
    print(f"{prog}: model settings on top of the run's: {overrides}")
  return policy, overrides


def describe(policy, overrides: dict[str, Any]) -> str:
  """``"step 800"`` or ``"step 800, model.x=1"``: which weights and settings a table is of."""
  return ", ".join([f"step {policy.step}"] + [f"{k}={v}" for k, v in overrides.items()])


def out_path(args: argparse.Namespace, out_name: str) -> str:
  return args.out or os.path.join(os.path.abspath(args.workdir), out_name)


def user_cache_dir() -> str:
  """The per-user compilation cache: ``$XDG_CACHE_HOME/fisjax/xla`` or ``~/.cache/fisjax/xla``."""
  base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(base, "fisjax", "xla")


def compilation_cache_dir(config, workdir: str, cache: str | None = None,
                          use_workdir: bool = False) -> str | None:
  """The persistent compilation cache an evaluation uses (None: none).

  A cache holds executables that JAX loads and runs, so it must be a directory only you write
  to: by default :func:`user_cache_dir` (programs are keyed by their own content, so one cache
  serves every run: ``fisjax.training.trainer.use_compilation_cache``), never the evaluated
  workdir's. ``use_workdir``: the run's own ``train.compilation_cache_dir`` (``{workdir}``
  replaced), for a workdir you made yourself (it holds the env programs its dataset collection
  compiled). ``cache``: another directory; ``""`` none.
  """
  if use_workdir:
    template = config.train.compilation_cache_dir
    return template.format(workdir=os.path.abspath(workdir)) if template else None
  if cache is None:
    return user_cache_dir()
  return os.path.abspath(os.path.expanduser(cache)) if cache else None
