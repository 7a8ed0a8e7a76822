"""JAX's persistent compilation cache, pointed at a run's directory.

    compile_cache.use_run_compilation_cache(config, "runs/tiny")

Training, the sim dataset's collection, evaluation and the diagnostics all turn it on at the
run's ``config.train.compilation_cache_dir`` (the per-user :func:`user_cache_dir` in
``configs/tiny.py``, the one ``eval.py`` uses by default), so a restarted run loads its compiled
train step and ``eval.py`` loads the env programs that the collection compiled.
:func:`fisjax.utils.compilation_cache_counts` counts its hits and misses.
"""

from __future__ import annotations

import os

import jax
import ml_collections
from jax.experimental.compilation_cache import compilation_cache as cc


def user_cache_dir() -> str:
  """The per-user compilation cache: ``$XDG_CACHE_HOME/fisjax/xla`` or ``~/.cache/fisjax/xla``.
  Programs are keyed by their own content, so one cache serves every run."""
  base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(base, "fisjax", "xla")


def run_cache_dir(config: ml_collections.ConfigDict, workdir: str) -> str | None:
  """The run's ``config.train.compilation_cache_dir``, ``{user_cache}`` replaced by
  :func:`user_cache_dir` and ``{workdir}`` by ``workdir`` (made absolute); None where it is ""."""
  template = config.train.compilation_cache_dir
  if not template:
    return None
  return template.format(workdir=os.path.abspath(workdir), user_cache=user_cache_dir())


def use_run_compilation_cache(config: ml_collections.ConfigDict, workdir: str) -> None:
  """:func:`use_compilation_cache` at :func:`run_cache_dir`; nothing when that is None."""
  path = run_cache_dir(config, workdir)
  if path:
    use_compilation_cache(path)


def use_compilation_cache(path: str) -> None:
  """Points JAX's persistent compilation cache at ``path`` (also mid-process): a restarted run
  then loads its compiled train step instead of compiling it again. The cache runs code it
  finds, so it must be a directory only you write to."""
  path = os.path.abspath(os.path.expanduser(path))
  # JAX (0.10) points XLA's GPU autotune cache into the cache directory through the compile
  # options (xla_gpu_per_fusion_autotune_cache_dir), and that path enters every program's cache
  # key: a copy of a cache, or one workdir's cache read from another, never hits (on the CPU
  # too). Without that XLA-side cache the key depends on the program alone (and a hit skips
  # autotuning anyway). tests/test_training_units.py checks a hit from a copied directory.
  jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
  if jax.config.jax_compilation_cache_dir != path:
    cc.set_cache_dir(path)
    cc.reset_cache()
