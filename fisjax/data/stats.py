"""Normalisation statistics of a config's datasets, as a command.

    python -m fisjax.data.stats --config configs/finetune_lerobot.py [--out FILE] [--no_mixture]

Computes (with a progress bar, reading actions and states only, no images) or loads the
statistics train.py uses: per dataset, exactly the cached file the loader writes on its first
run (``fisjax_norm_stats.<mapping>.json`` beside the dataset; fisjax/data/normalization.py),
through the same code. It prints q01 / q99 / min / max / mean / std of actions and states per
dataset, and ``clip_share``, the share of each dimension's sum of |x| that q01/q99 bounds clip
away (a large one for an action: ``config.data.normalization="min_max"``), and the same
for the mixture (all datasets' steps pooled, each step once; the loader does not use it, it
shows the spread the datasets have together). ``--out`` writes
``{"datasets": {name: {"action", "state"}}, "mixture": {...}}`` as JSON.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from fisjax.data import normalization
from fisjax.data.pipeline import dataset_entries, open_datasets

_SHOWN = ("q01", "q99", "min", "max", "mean", "std", "clip_share")


def compute(config, mixture: bool = True, log=print) -> dict[str, Any]:
  """``{"datasets": {name: stats}, "mixture": stats or None, "files": {name: cache path}}``."""
  datasets = open_datasets(config, dataset_entries(config.data), log=log)
  try:
    out = {"datasets": {d.name: d.stats for d in datasets}, "mixture": None,
           "files": {d.name: str(normalization.stats_cache_path(d.source.version_dir,
                                                                d.mapping_name))
                     for d in datasets}}
    if mixture and len(datasets) > 1:
      from tqdm.auto import tqdm  # noqa: PLC0415
      actions, states = [], []
      for d in datasets:
        for action, state in tqdm(d.read_action_state(), total=d.source.num_episodes,
                                  desc=f"mixture {d.name}", unit="episode"):
          actions.append(action)
          states.append(state)
      first = datasets[0].stats
      out["mixture"] = {
          "action": normalization.compute_stats(np.concatenate(actions),
                                                first["action"]["mask"]),
          "state": normalization.compute_stats(np.concatenate(states), first["state"]["mask"])}
    return out
  finally:
    for d in datasets:
      d.close()


def format_stats(name: str, stats: dict) -> str:
  lines = [f"== {name} ({stats['action']['count']} steps)"]
  for part in ("action", "state"):
    lines.append(f"  {part:10} " + " ".join(f"{'dim ' + str(k):>9}"
                                           for k in range(len(stats[part]["mean"]))))
    for key in _SHOWN:
      lines.append(f"  {key:10} " + " ".join(f"{v:9.4f}" for v in stats[part][key]))
  return "\n".join(lines)


def run(config, out: str = "", mixture: bool = True) -> dict[str, Any]:
  """Computes, prints and (``out``) writes the statistics of ``config``; returns them."""
  result = compute(config, mixture=mixture)
  for name, stats in result["datasets"].items():
    print(format_stats(name, stats))
    print(f"  (train.py reads these from {result['files'][name]})")
  if result["mixture"] is not None:
    print(format_stats("mixture (all steps pooled)", result["mixture"]))
  if out:
    with open(out, "w") as f:
      json.dump({"datasets": result["datasets"], "mixture": result["mixture"]}, f, indent=1)
    print(f"wrote {out}")
  return result


def main(argv):
  del argv
  from absl import flags  # noqa: PLC0415
  values = flags.FLAGS
  run(values.config, values.out, not values.no_mixture)
  return 0


if __name__ == "__main__":
  from absl import app, flags
  from ml_collections import config_flags
  # The config flag of train.py: a file, and --config.a.b=value overrides.
  config_flags.DEFINE_config_file("config", None, "Config file (train.py's).")
  flags.DEFINE_string("out", "", "Also write the statistics here (JSON).")
  flags.DEFINE_bool("no_mixture", False, "Skip the pooled statistics of all datasets.")
  app.run(main)
