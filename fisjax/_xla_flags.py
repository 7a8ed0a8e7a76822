"""Sets the XLA flags fisjax needs before JAX creates its backends.

MJX on the CPU is 10-370x slower with XLA's fusion emitters on (DESIGN.md section 6: forward
kinematics of the Panda take 17 ms per call with them, 0.63 ms without). XLA reads ``XLA_FLAGS``
when the first backend is created, so this module must run before any JAX computation; it is the
first import of ``fisjax/__init__.py``. Flags the user already set are kept: we only append ours
when the user has not said anything about that flag.
"""

from __future__ import annotations

import os
import sys
import warnings

#: Flags appended to ``XLA_FLAGS`` unless the user set the same flag (with any value) already.
DEFAULT_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def _flag_name(flag: str) -> str:
  return flag.split("=", 1)[0].strip()


def apply(environ=os.environ) -> str:
  """Appends :data:`DEFAULT_FLAGS` to ``environ['XLA_FLAGS']``; returns the new value."""
  current = environ.get("XLA_FLAGS", "")
  present = {_flag_name(f) for f in current.split()}
  extra = [f for f in DEFAULT_FLAGS if _flag_name(f) not in present]
  if extra:
    environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
  return environ.get("XLA_FLAGS", "")


def _backend_already_started() -> bool:
  xb = sys.modules.get("jax._src.xla_bridge")
  return bool(xb is not None and getattr(xb, "_backends", None))


if _backend_already_started():
  warnings.warn(
      "fisjax was imported after JAX had already started its backends, so XLA_FLAGS "
      f"{DEFAULT_FLAGS} could not take effect; MJX on the CPU will be much slower. Import fisjax "
      "before running any JAX computation, or export XLA_FLAGS yourself.",
      stacklevel=2)
apply()
