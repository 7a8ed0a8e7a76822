"""The sim dataset's first moves (the approach) and what the normalisation's clip takes off them.

    python docs/experiments/first_move_stats.py data/fisjax_sim/1.0.0

Prints the mean length and per-axis spread of every episode's first translation (mm), and the
share of first moves that the clip to the actions' 1st-99th percentiles (fisjax/data/
normalization.py) shortens, with the mean and largest loss. The percentiles are taken over all
stored actions, as the statistics are (the pipeline's also weight windows; close enough here).
"""
import sys

import numpy as np
import tensorflow_datasets as tfds

source = tfds.builder_from_directory(sys.argv[1]).as_data_source(split="train")
episodes = [np.stack([s["action"] for s in source[i]["steps"]]) for i in range(len(source))]
first = np.stack([a[0, :3] for a in episodes])
everything = np.concatenate(episodes)[:, :3]
lo, hi = np.quantile(everything, 0.01, axis=0), np.quantile(everything, 0.99, axis=0)
loss = np.linalg.norm(np.clip(first, lo, hi) - first, axis=1)
print(f"{len(episodes)} episodes; first move {1e3 * np.linalg.norm(first, axis=1).mean():.0f} mm "
      f"on average, spread (std) x/y/z {np.round(1e3 * first.std(0)).astype(int).tolist()} mm")
print(f"clip to q01/q99 shortens {100 * (loss > 0).mean():.1f}% of first moves, by "
      f"{1e3 * loss.mean():.1f} mm on average (largest {1e3 * loss.max():.0f} mm)")
