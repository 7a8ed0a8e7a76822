"""Action/state statistics and bounds normalisation (OpenVLA's BOUNDS_Q99 and BOUNDS).

Per dimension, with ``lo, hi`` the dataset's bounds: ``q01, q99`` by default (OpenVLA's
BOUNDS_Q99, the paper's) or ``min, max`` where the statistics say ``"bounds": "min_max"``
(OpenVLA's BOUNDS; :func:`with_bounds`, ``config.data.normalization``):

    normalize:   y = clip(2 (x - lo) / (hi - lo) - 1, -1, 1)      where mask
                 y = x                                           where not mask (the gripper)
    unnormalize: x = (y + 1) / 2 (hi - lo) + lo                  where mask, else y

A normalised dimension that is constant in the data (``hi == lo``) maps to 0 and back to ``lo``
(OpenVLA maps unused dimensions to 0 too); no division by zero, no NaN. ``unnormalize`` inverts
``normalize`` exactly on ``[lo, hi]``; outside it the clip loses the excess, by design. That
excess is a rare action's whole size when a dimension moves in under 1% of the steps (the sim
suite's single-step tilts and turns: water_plants' 0.85 rad roll becomes 0.006 rad), so such
data wants ``min_max``, which clips nothing it was computed on.

Statistics are a plain nested dict of lists (JSON-able, saved into every checkpoint)::

    {"action": {"mean", "std", "q01", "q99", "min", "max", "clip_share": [A] floats,
                "mask": [A] bools, "count": steps, optional "bounds": "q01_q99" | "min_max"},
     "state":  {... the same with [S]}}

They are computed once per dataset (with a progress bar) and cached as JSON beside the dataset.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from etils import epath

STATS_VERSION = 2
#: ``clip_share``: the share of a dimension's sum of |x| that the q01/q99 bounds clip away.
STAT_NAMES = ("mean", "std", "q01", "q99", "min", "max", "clip_share")
#: A normalised action dimension losing more of its motion to the q01/q99 clip is warned about.
CLIP_SHARE_WARNING = 0.2
#: ``stats[part]["bounds"]`` -> the statistics that bound the normalised range (absent: the first).
BOUNDS = {"q01_q99": ("q01", "q99"), "min_max": ("min", "max")}


def bounds_keys(stats: Mapping[str, Any], where: str = "norm_stats") -> tuple[str, str]:
  """``("q01", "q99")`` or ``("min", "max")``: the keys of one part's bounds (module docstring)."""
  bounds = stats.get("bounds", "q01_q99")
  if bounds not in BOUNDS:
    raise ValueError(f"{where}: bounds {bounds!r}; expected one of {sorted(BOUNDS)}")
  return BOUNDS[bounds]


def clip_warning(stats: Mapping[str, Any], dataset: str) -> str | None:
  """A message when q01/q99 bounds clip away more than :data:`CLIP_SHARE_WARNING` of a
  normalised action dimension's motion (rare large actions, as single-step turns), else None."""
  action = stats["action"]
  if bounds_keys(action) != BOUNDS["q01_q99"]:
    return None
  lost = {d: share for d, (share, m) in enumerate(zip(action["clip_share"], action["mask"]))
          if m and share > CLIP_SHARE_WARNING}
  if not lost:
    return None
  dims = ", ".join(f"dim {d}: {share:.0%}" for d, share in lost.items())
  return (f"dataset {dataset!r}: the q01/q99 normalisation bounds clip away a large share of "
          f"these action dimensions' motion ({dims}), which the policy then cannot learn; "
          "config.data.normalization='min_max' keeps it")


def with_bounds(stats: Mapping[str, Any], bounds: str) -> dict[str, Any]:
  """``stats`` (``{"action": ..., "state": ...}``) normalising with ``bounds`` (a key of
  :data:`BOUNDS`; ``config.data.normalization``): a copy, the statistics themselves unchanged."""
  if bounds not in BOUNDS:
    raise ValueError(f"config.data.normalization: expected one of {sorted(BOUNDS)}, got "
                     f"{bounds!r}")
  return {part: {**entry, "bounds": bounds} for part, entry in stats.items()}


def _xp(x):
  return jnp if isinstance(x, jax.Array) else np


def compute_stats(values: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
  """Statistics of ``values`` [N, D] over its first axis, with the normalisation ``mask`` [D].

  Quantiles are NumPy's (linear interpolation), in float64.
  """
  values = np.asarray(values, np.float64)
  if values.ndim != 2 or values.shape[0] == 0:
    raise ValueError(f"statistics need values of shape [N > 0, D]; got {values.shape}")
  mask = np.asarray(mask, bool)
  if mask.shape != values.shape[1:]:
    raise ValueError(f"mask of shape {mask.shape} for values with {values.shape[1]} dimensions")
  q01, q99 = np.quantile(values, [0.01, 0.99], axis=0)
  total = np.abs(values).sum(0)
  clipped = np.abs(values - np.clip(values, q01, q99)).sum(0)
  stats = {"mean": values.mean(0), "std": values.std(0), "q01": q01, "q99": q99,
           "min": values.min(0), "max": values.max(0),
           "clip_share": np.divide(clipped, total, out=np.zeros_like(total), where=total > 0)}
  out: dict[str, Any] = {k: [float(x) for x in v] for k, v in stats.items()}
  out["mask"] = [bool(m) for m in mask]
  out["count"] = int(values.shape[0])
  return out


def _bounds(stats: Mapping[str, Any], x):
  xp = _xp(x)
  lo_key, hi_key = bounds_keys(stats)
  lo = xp.asarray(stats[lo_key], dtype=xp.float32)
  hi = xp.asarray(stats[hi_key], dtype=xp.float32)
  mask = xp.asarray(stats["mask"], dtype=bool)
  if x.shape[-1] != lo.shape[-1]:
    raise ValueError(f"normalisation statistics have {lo.shape[-1]} dimensions; the values "
                     f"have shape {tuple(x.shape)}")
  constant = hi <= lo
  span = xp.where(constant, 1.0, hi - lo)
  return xp, lo, span, mask, constant


def normalize(x, stats: Mapping[str, Any]):
  """[..., D] raw -> [..., D] in [-1, 1] on the masked dims (module docstring). NumPy or jnp."""
  xp = _xp(x)
  x = xp.asarray(x, dtype=xp.float32)
  xp, lo, span, mask, constant = _bounds(stats, x)
  y = xp.clip(2.0 * (x - lo) / span - 1.0, -1.0, 1.0)
  y = xp.where(constant, 0.0, y)
  return xp.where(mask, y, x).astype(xp.float32)


def unnormalize(y, stats: Mapping[str, Any]):
  """Inverse of :func:`normalize` (on ``[lo, hi]``): [..., D] -> raw units. NumPy or jnp."""
  xp = _xp(y)
  y = xp.asarray(y, dtype=xp.float32)
  xp, lo, span, mask, constant = _bounds(stats, y)
  x = (y + 1.0) * 0.5 * span + lo
  x = xp.where(constant, lo, x)
  return xp.where(mask, x, y).astype(xp.float32)


def stats_cache_path(version_dir: epath.PathLike, mapping_name: str) -> epath.Path:
  """Where the statistics of a dataset, read through ``mapping_name``, are cached."""
  return epath.Path(version_dir) / f"fisjax_norm_stats.{mapping_name}.json"


def _fallback_cache_path(dataset: str, mapping_name: str, fingerprint: str) -> epath.Path:
  # For read-only dataset folders (a shared bucket): a per-user cache keyed by the fingerprint.
  root = os.environ.get("FISJAX_CACHE", os.path.expanduser("~/.cache/fisjax"))
  key = hashlib.sha1(fingerprint.encode()).hexdigest()[:16]
  return epath.Path(root) / "norm_stats" / f"{dataset.replace('/', '_')}.{mapping_name}.{key}.json"


def check_stats(stats: Any, where: str) -> None:
  """Raises ValueError naming ``where`` (a file) unless ``stats`` is ``{"action": ..., "state":
  ...}`` as the module docstring gives it: every ``STAT_NAMES`` entry finite numbers of one
  length, ``mask`` booleans of that length."""
  if not isinstance(stats, Mapping):
    raise ValueError(f"{where}: expected a JSON object of statistics, got {type(stats).__name__}")
  for part in ("action", "state"):
    entry = stats.get(part)
    if not isinstance(entry, Mapping):
      raise ValueError(f"{where}: no {part!r} statistics (keys {sorted(stats)})")
    sizes = set()
    for name in (*STAT_NAMES, "mask"):
      values = entry.get(name)

      def ok(v, name=name):  # bool is an int in Python: told apart explicitly
        return isinstance(v, bool) if name == "mask" else (
            isinstance(v, (int, float)) and not isinstance(v, bool))

      if not isinstance(values, list) or not all(ok(v) for v in values):
        raise ValueError(f"{where}: {part}.{name} must be a list of "
                         f"{'booleans' if name == 'mask' else 'numbers'}, got {values!r:.80}")
      if name != "mask" and not np.all(np.isfinite(np.asarray(values, np.float64))):
        raise ValueError(f"{where}: {part}.{name} holds non-finite values {values!r:.80}")
      sizes.add(len(values))
    if len(sizes) != 1:
      raise ValueError(f"{where}: the {part} statistics have different lengths {sorted(sizes)}")
    bounds_keys(entry, f"{where}: {part}")


def _read(path: epath.Path, key: Mapping[str, Any] | None = None) -> dict | None:
  """The cache at ``path``; None when it is absent, of another ``key`` (stale), or corrupt (not
  JSON, or not statistics: :func:`check_stats`), which is reported with a warning because it is
  then computed again."""
  try:
    text = path.read_text()
  except OSError:
    return None
  try:
    payload = json.loads(text)
    if not isinstance(payload, dict):
      raise ValueError(f"expected a JSON object, got {type(payload).__name__}")
    if key is not None and payload.get("key") != key:
      return None
    check_stats(payload, str(path))
  except ValueError as e:  # json.JSONDecodeError is a ValueError
    warnings.warn(f"normalisation statistics cache {path} is corrupt ({e}); it is computed "
                  "again and rewritten", stacklevel=3)
    return None
  return payload


def _write_atomic(path: epath.Path, payload: dict) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  text = json.dumps(payload, indent=1)
  if str(path).startswith("/"):
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
      f.write(text)
    os.replace(tmp, path)  # readers never see a half-written file
  else:
    path.write_text(text)


def load_or_compute_stats(
    *,
    dataset: str,
    version_dir: epath.PathLike,
    mapping_name: str,
    fingerprint: str,
    num_episodes: int,
    read_action_state: Callable[[], Iterable[tuple[np.ndarray, np.ndarray]]],
    action_mask: np.ndarray,
    state_mask: np.ndarray,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """The dataset's statistics, from its JSON cache or computed once and cached.

  Args:
    dataset: the dataset's name (for messages).
    version_dir: the tfds folder ``<data_dir>/<name>/<version>``; the cache goes there, or to
      ``$FISJAX_CACHE`` (default ``~/.cache/fisjax``) when that folder is not writable.
    mapping_name, fingerprint: identify how actions/states were read; a cache written under a
      different fingerprint or episode count is stale and recomputed.
    num_episodes: episodes in the dataset (all of them: every host must get the same stats).
    read_action_state: yields ``(action [T, A], state [T, S])`` per episode, mapped but not
      normalised; called only when the cache misses.
    action_mask, state_mask: the normalisation masks stored with the stats.
    log: where to say that stats are being computed.

  Returns:
    ``{"action": {...}, "state": {...}}`` as in the module docstring.
  """
  key = {"version": STATS_VERSION, "dataset": dataset, "mapping": mapping_name,
         "fingerprint": fingerprint, "num_episodes": int(num_episodes)}
  primary = stats_cache_path(version_dir, mapping_name)
  fallback = _fallback_cache_path(dataset, mapping_name, fingerprint)
  for path in (primary, fallback):
    cached = _read(path, key)
    if cached is not None:
      return {"action": cached["action"], "state": cached["state"]}

  from tqdm.auto import tqdm  # noqa: PLC0415
  log(f"fisjax.data: computing normalisation statistics of dataset {dataset!r} "
      f"({num_episodes} episodes), once; cached in {primary}")
  actions, states = [], []
  for action, state in tqdm(read_action_state(), total=num_episodes,
                            desc=f"stats {dataset}", unit="episode"):
    actions.append(np.asarray(action))
    states.append(np.asarray(state))
  stats = {"action": compute_stats(np.concatenate(actions), action_mask),
           "state": compute_stats(np.concatenate(states), state_mask)}
  payload = {"key": key, **stats}
  try:
    _write_atomic(primary, payload)
  except OSError:
    _write_atomic(fallback, payload)
  return stats
