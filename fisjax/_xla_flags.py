"""Sets the XLA flags fisjax needs before JAX creates its backends.

MJX on the CPU is 10-370x slower with XLA's fusion emitters on (DESIGN.md section 6: forward
kinematics of the Panda take 17 ms per call with them, 0.63 ms without). XLA reads ``XLA_FLAGS``
when the first backend is created, so this module must run before any JAX computation; it is the
first import of ``fisjax/__init__.py``. Flags the user already set are kept: we only append ours
when the user has not said anything about that flag.

The flag exists in the XLA of jaxlib 0.10 and older; jaxlib 0.11's XLA no longer knows it and
aborts at backend start on an unknown flag (seen on the GPU machine with jax 0.11.2), so it is
added only for the jaxlib versions that accept it (read from the package metadata: importing
jaxlib here would be too early).
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import sys
import warnings

#: Flags appended to ``XLA_FLAGS`` unless the user set the same flag (with any value) already,
#: each with the first jaxlib (major, minor) whose XLA no longer accepts it.
_FLAGS_UNTIL = {"--xla_cpu_use_fusion_emitters=false": (0, 11)}


def _jaxlib_version() -> tuple[int, int] | None:
  try:
    match = re.match(r"(\d+)\.(\d+)", importlib.metadata.version("jaxlib"))
  except importlib.metadata.PackageNotFoundError:
    return None
  return (int(match[1]), int(match[2])) if match else None


def default_flags(jaxlib_version: tuple[int, int] | None = None) -> tuple[str, ...]:
  """The flags fisjax adds for a jaxlib version (default: the installed one)."""
  version = jaxlib_version or _jaxlib_version()
  return tuple(f for f, until in _FLAGS_UNTIL.items() if version is None or version < until)


DEFAULT_FLAGS = default_flags()


def _flag_name(flag: str) -> str:
  return flag.split("=", 1)[0].strip()


def apply(environ=os.environ, flags=None) -> str:
  """Appends ``flags`` (default :data:`DEFAULT_FLAGS`) to ``environ['XLA_FLAGS']``; returns the
  new value."""
  current = environ.get("XLA_FLAGS", "")
  present = {_flag_name(f) for f in current.split()}
  extra = [f for f in (DEFAULT_FLAGS if flags is None else flags) if _flag_name(f) not in present]
  if extra:
    environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
  return environ.get("XLA_FLAGS", "")


def _backend_already_started() -> bool:
  xb = sys.modules.get("jax._src.xla_bridge")
  return bool(xb is not None and getattr(xb, "_backends", None))


if DEFAULT_FLAGS and _backend_already_started():
  warnings.warn(
      "fisjax was imported after JAX had already started its backends, so XLA_FLAGS "
      f"{DEFAULT_FLAGS} could not take effect; MJX on the CPU will be much slower. Import fisjax "
      "before running any JAX computation, or export XLA_FLAGS yourself.",
      stacklevel=2)
apply()
