"""Small helpers used across fisjax."""

from __future__ import annotations

import datetime
import os
import platform
import sys

import jax
import numpy as np


def run_info() -> dict[str, str]:
  """Where and how a benchmark ran: date, machine, JAX devices and version, the command line."""
  return {
      "date": datetime.date.today().isoformat(),
      "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
                 f"{os.cpu_count()} CPUs",
      "devices": f"{jax.device_count()} x {jax.devices()[0].device_kind}",
      "jax": jax.__version__,
      "command": " ".join(sys.argv),
  }


def count_params(params) -> int:
  """Total number of scalars in a params pytree (works on arrays and ``jax.ShapeDtypeStruct``)."""
  return int(sum(np.prod(x.shape, dtype=np.int64) for x in jax.tree_util.tree_leaves(params)))


def param_breakdown(params, depth: int = 1) -> dict[str, int]:
  """Parameter counts grouped by the first ``depth`` levels of the pytree path."""
  out: dict[str, int] = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
    key = "/".join(str(getattr(p, "key", getattr(p, "idx", p))) for p in path[:depth])
    out[key] = out.get(key, 0) + int(np.prod(leaf.shape, dtype=np.int64))
  return out


_CACHE_EVENTS = {"/jax/compilation_cache/cache_hits": "hits",
                 "/jax/compilation_cache/cache_misses": "misses"}
_cache_counts = {"hits": 0, "misses": 0}
_cache_listening = False


def _count_cache_event(event: str, **kwargs) -> None:
  del kwargs
  if event in _CACHE_EVENTS:
    _cache_counts[_CACHE_EVENTS[event]] += 1


def compilation_cache_counts() -> dict[str, int]:
  """``{"hits", "misses"}`` of JAX's persistent compilation cache in this process so far.

  Counted from the first call of this function on (it registers a ``jax.monitoring``
  listener), so call it once before the work to measure and take the difference after. A miss
  is a program that was compiled (and, taking over ``jax_persistent_cache_min_compile_time_secs``,
  written); programs compiled with the cache off count as neither.
  """
  global _cache_listening
  if not _cache_listening:
    jax.monitoring.register_event_listener(_count_cache_event)
    _cache_listening = True
  return dict(_cache_counts)
