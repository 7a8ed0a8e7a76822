"""Loading ml_collections configs from Python files.

A config file is a Python file with a ``get_config()`` that returns an
``ml_collections.ConfigDict`` (see ``configs/tiny.py``). ``train.py`` and ``eval.py`` load the same
files through ``ml_collections.config_flags``, so ``--config.model.s1_blocks=4`` works there;
:func:`load_config` is the same thing for scripts and tests.
"""

from __future__ import annotations

import ast
import importlib.util
import os
from collections.abc import Mapping
from typing import Any

import ml_collections


def _flatten(overrides: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
  flat = {}
  for key, value in overrides.items():
    name = f"{prefix}{key}"
    if isinstance(value, Mapping) and not isinstance(value, ml_collections.ConfigDict):
      flat.update(_flatten(value, name + "."))
    else:
      flat[name] = value
  return flat


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Mapping[str, Any] | None) -> ml_collections.ConfigDict:
  """Sets ``overrides`` on ``config`` in place and returns it.

  Args:
    config: the config to change.
    overrides: ``{"model.s1_blocks": 4}`` or nested ``{"model": {"s1_blocks": 4}}``. Every key
      must already exist in the config: a typo is an error that names the key and lists the
      valid keys at that level, never a silently ignored setting.
  """
  for dotted, value in _flatten(overrides or {}).items():
    node = config
    parts = dotted.split(".")
    for i, part in enumerate(parts):
      keys = list(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
      if part not in keys:
        where = ".".join(parts[:i]) or "<root>"
        raise KeyError(f"config override {dotted!r}: {where!r} has no key {part!r}; "
                       f"valid keys there: {sorted(keys)}")
      if i == len(parts) - 1:
        old = node[part]
        if isinstance(old, tuple) and isinstance(value, list):
          value = tuple(value)
        node[part] = value
      else:
        node = node[part]
  return config


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
  """``["model.s1_blocks=4", "model.diffusion.sample_timesteps=ddim20"]`` (command-line
  ``--set`` values) -> ``{"model.s1_blocks": 4, ...}`` for :func:`apply_overrides`. Values are
  Python literals where they parse as one (``4``, ``0.5``, ``True``, ``(1, 2)``), else strings.

  Raises:
    ValueError: an item without ``=``.
  """
  overrides = {}
  for item in items:
    field, sep, value = item.partition("=")
    if not sep or not field:
      raise ValueError(f"--set: expected FIELD=VALUE, got {item!r}")
    try:
      overrides[field] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      overrides[field] = value  # a bare string
  return overrides


def load_config(path: str | os.PathLike,
                overrides: Mapping[str, Any] | None = None) -> ml_collections.ConfigDict:
  """Loads ``get_config()`` from the Python file at ``path`` and applies ``overrides``.

  Args:
    path: a config file such as ``configs/tiny.py``. A bare name such as ``"tiny"`` is looked up
      in the ``configs/`` folder beside the package. ``"<file>:<arg>"`` calls
      ``get_config(arg)``, as ``--config configs/tiny.py:variant1`` does in ``train.py``.
    overrides: see :func:`apply_overrides`.

  Returns:
    The config, unlocked for further edits.
  """
  path = os.fspath(path)
  args = ()
  head, sep, tail = path.rpartition(":")
  if sep and head and os.sep not in tail and not os.path.exists(path):
    path, args = head, (tail,)
  if not os.path.exists(path) and os.sep not in path and not path.endswith(".py"):
    candidate = os.path.join(os.path.dirname(os.path.dirname(__file__)), "configs", path + ".py")
    if os.path.exists(candidate):
      path = candidate
  if not os.path.exists(path):
    raise FileNotFoundError(f"config file {path!r} does not exist")
  spec = importlib.util.spec_from_file_location(
      f"fisjax_config_{os.path.splitext(os.path.basename(path))[0]}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise AttributeError(f"config file {path!r} defines no get_config()")
  config = module.get_config(*args)
  if not isinstance(config, ml_collections.ConfigDict):
    raise TypeError(f"get_config() in {path!r} returned {type(config).__name__}, "
                    "expected ml_collections.ConfigDict")
  return apply_overrides(config, overrides)


def load_sibling(config_file: str, name: str, arg: str | None = None) -> ml_collections.ConfigDict:
  """The config file ``name`` in the folder of ``config_file`` (a config's own ``__file__``),
  its ``get_config(arg)``: how one config builds on another (``configs/sim_gpu.py`` on
  ``tiny.py``)."""
  path = os.path.join(os.path.dirname(os.path.abspath(config_file)), name)
  if not arg:
    return load_config(path)
  try:
    return load_config(f"{path}:{arg}")
  except ValueError as e:  # the option was given to config_file: say so
    raise ValueError(f"{os.path.basename(config_file)}:{arg} (options as {name}'s): {e}") from None


# ------------------------------------------------------------------------------------------------
# Command-line flags (train.py, eval.py).

def _flag_value(argv: list[str], name: str) -> str | None:
  """The value of ``--name=V`` or ``--name V`` in ``argv`` (the last one), else None."""
  value = None
  for i, arg in enumerate(argv):
    if arg.startswith(f"--{name}="):
      value = arg.split("=", 1)[1]
    elif arg == f"--{name}" and i + 1 < len(argv):
      value = argv[i + 1]
  return value


def explain_config_flag_error(argv: list[str], default_config: str | None = None) -> str | None:
  """One line naming the ``--config.KEY=...`` flag of ``argv`` whose key the config file does not
  have (the valid keys at that level, and the closest), or None when every key exists."""
  import difflib  # noqa: PLC0415

  path = _flag_value(argv, "config") or default_config
  if path is None:
    return None
  try:
    config = load_config(path)
  except Exception:
    return None
  for arg in argv:
    if not arg.startswith("--config."):
      continue
    dotted = arg[len("--config."):].split("=", 1)[0]
    node, parts = config, dotted.split(".")
    for i, part in enumerate(parts):
      keys = list(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
      if part not in keys:
        where = ".".join(parts[:i]) or "the config"
        close = difflib.get_close_matches(part, keys, n=1)
        hint = f" (did you mean {'.'.join(parts[:i] + close)!r}?)" if close else ""
        return (f"unknown config key {dotted!r} in {arg.split('=', 1)[0]}: {where!r} has no key "
                f"{part!r}{hint}; valid keys there: {', '.join(sorted(keys)) or 'none'}")
      node = node[part]
  return None


def flags_parser(prog: str, default_config: str | None = None):
  """``app.run(main, flags_parser=flags_parser("train.py", "configs/tiny.py"))``: absl's flag
  parsing, with a bad ``--config.KEY`` (a key the config file lacks, a value of the wrong type)
  said in one line on stderr and exit status 1 instead of a 30-line traceback through
  ml_collections. ``default_config``: the ``--config`` flag's default file."""

  def parse(argv):
    import sys  # noqa: PLC0415

    from absl import flags  # noqa: PLC0415
    try:
      return flags.FLAGS(argv)
    except flags.Error as e:  # absl's own (an unknown flag, a bad integer): also one line
      message = str(e)
    except Exception as e:
      message = (explain_config_flag_error(list(argv), default_config)
                 or f"{type(e).__name__}: {str(e).strip()}")
    print(f"{prog}: {message}", file=sys.stderr, flush=True)
    raise SystemExit(1)

  return parse
