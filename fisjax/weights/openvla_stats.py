"""OpenVLA's ``dataset_statistics.json`` -> fisjax normalisation statistics.

An OpenVLA checkpoint ships the statistics its actions were normalised with, one entry per
training dataset::

    {"bridge_orig": {"action": {"mean", "std", "max", "min", "q01", "q99", "mask"},
                     "proprio": {...}, "num_transitions": N, "num_trajectories": M}, ...}

fisjax keeps the same BOUNDS_Q99 statistics under ``{dataset: {"action": ..., "state": ...}}``
(``proprio`` is the state), so that ``fisjax.make_policy_fn(config, stats, dataset=name)``
un-normalises the decoded bin centres as OpenVLA's ``predict_action`` does:
``x = 0.5 (y + 1) (q99 - q01) + q01`` on the masked dimensions, ``y`` elsewhere (a missing
``mask`` normalises every dimension, as there).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

_PARTS = {"action": "action", "proprio": "state"}


def read_dataset_statistics(path: str | os.PathLike) -> dict:
  """Reads ``dataset_statistics.json`` (the file, or the checkpoint directory holding it).

  Returns:
    ``{dataset: {"action": stats, "state": stats}}``, each stats a dict of float32 arrays
    (``q01``, ``q99``, ``mean``, ``std``, ``min``, ``max`` where present) and a bool ``mask``.

  Raises:
    FileNotFoundError: no such file.
    ValueError: naming the file, the dataset and the field that is missing or not numeric.
  """
  path = os.fspath(path)
  if os.path.isdir(path):
    path = os.path.join(path, "dataset_statistics.json")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no OpenVLA dataset_statistics.json there")
  with open(path, encoding="utf-8") as f:
    try:
      raw = json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f"{path}: not JSON ({e})") from None
  if not isinstance(raw, dict) or not raw:
    raise ValueError(f"{path}: expected {{dataset: {{'action': ..., 'proprio': ...}}}}, got "
                     f"{type(raw).__name__}")
  out = {}
  for name, entry in raw.items():
    if not isinstance(entry, dict) or "action" not in entry:
      raise ValueError(f"{path}: dataset {name!r} has no 'action' statistics")
    out[name] = {}
    for part, ours in _PARTS.items():
      if part in entry:
        out[name][ours] = _stats(path, f"{name}.{part}", entry[part])
    if "state" not in out[name]:  # a dataset without proprio: identity statistics
      dim = out[name]["action"]["q01"].shape[0]
      out[name]["state"] = {"q01": np.zeros(dim, np.float32), "q99": np.zeros(dim, np.float32),
                            "mask": np.zeros(dim, bool)}
  return out


def _stats(path: str, where: str, raw) -> dict:
  if not isinstance(raw, dict):
    raise ValueError(f"{path}: {where}: expected a dict of statistics, got {type(raw).__name__}")
  out = {}
  for key in ("q01", "q99", "mean", "std", "min", "max"):
    if key not in raw:
      if key in ("q01", "q99"):
        raise ValueError(f"{path}: {where}: missing {key!r} (BOUNDS_Q99 needs q01 and q99)")
      continue
    values = raw[key]
    if (not isinstance(values, list) or not values
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                   for v in values)):
      raise ValueError(f"{path}: {where}.{key}: expected a list of finite numbers, got "
                       f"{values!r:.80}")
    out[key] = np.asarray(values, np.float32)
  dim = out["q01"].shape[0]
  for key, value in out.items():
    if value.shape != (dim,):
      raise ValueError(f"{path}: {where}.{key}: {value.shape[0]} values, q01 has {dim}")
  mask = raw.get("mask", [True] * dim)
  if (not isinstance(mask, list) or len(mask) != dim
      or not all(isinstance(m, bool) for m in mask)):
    raise ValueError(f"{path}: {where}.mask: expected {dim} booleans, got {mask!r:.80}")
  out["mask"] = np.asarray(mask, bool)
  return out
