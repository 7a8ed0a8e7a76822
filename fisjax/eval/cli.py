"""Command-line pieces shared by the diagnostics (``python -m fisjax.eval.offline`` and
``python -m fisjax.eval.imitation``): which run, which checkpoint, where the table goes, and
inference-time model settings on top of the run's own."""

from __future__ import annotations

import argparse
import os
from typing import Any

import fisjax
from fisjax import compile_cache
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


def compilation_cache_dir(config, workdir: str, cache: str | None = None,
                          use_workdir: bool = False) -> str | None:
  """The persistent compilation cache an evaluation uses (None: none).

  A cache holds executables that JAX loads and runs, so it must be a directory only you write
  to: by default :func:`fisjax.compile_cache.user_cache_dir`, the one ``train.py`` uses with
  ``configs/tiny.py`` (so it holds the env programs the dataset collection compiled), never a
  directory inside the evaluated workdir. ``use_workdir``: the run's own
  ``train.compilation_cache_dir`` (:func:`fisjax.compile_cache.run_cache_dir`), for a run you
  made yourself with a cache of its own. ``cache``: another directory; ``""`` none.
  """
  if use_workdir:
    return compile_cache.run_cache_dir(config, workdir)
  if cache is None:
    return compile_cache.user_cache_dir()
  return os.path.abspath(os.path.expanduser(cache)) if cache else None
