"""Throughput of the training loader on sim-like data (the tiny config's default dataset).

    PYTHONPATH=$PWD python benchmarks/data_loader.py --episodes 1000 --steps 8

Writes a sim-layout dataset (64x64 images, 256-point clouds, 7-D state/action, plans) with
fisjax.data.write_rlds_dataset into a temporary folder (or --data-dir), then times
`make_train_loader` (statistics + decoding the whole dataset into memory) and the batches it
yields, with and without augmentation: samples/s made in the caller, and the time `next()` waits
when a prefetch thread works beside a train step that releases the GIL (as a jitted one does).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

import fisjax
from fisjax import geometry
from fisjax.data import make_train_loader, sim_features, write_rlds_dataset


def sim_like_episode(i: int, steps: int, size: int, num_points: int) -> dict:
  rng = np.random.default_rng(i)
  y, x = np.mgrid[0:size, 0:size]
  base = np.stack([x * 255 // size, y * 255 // size, np.full_like(x, 90)], -1)
  images = np.stack([np.roll(base, 3 * t, axis=1) for t in range(steps)]).astype(np.uint8)
  return {
      "steps": {
          "observation": {
              "image": images,
              "depth": np.full((steps, size, size), 1.0, np.float32),
              "point_cloud": rng.normal(size=(steps, num_points, 3)).astype(np.float32),
              "state": rng.normal(size=(steps, 7)).astype(np.float32),
              "joint_pos": rng.normal(size=(steps, 9)).astype(np.float32),
          },
          "action": rng.normal(size=(steps, 7)).astype(np.float32),
          "language_instruction": f"task number {i % 10}",
          "plan": [f"sub-task {t}" for t in range(steps)],
      },
      "episode_metadata": {"task": f"task{i % 10}",
                           "intrinsics": geometry.intrinsics_from_fovy(45, size, size),
                           "extrinsics": np.eye(4, dtype=np.float32)},
  }


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--episodes", type=int, default=1000)
  parser.add_argument("--steps", type=int, default=8)
  parser.add_argument("--batches", type=int, default=300)
  parser.add_argument("--data-dir", default="")
  parser.add_argument("--step-ms", type=float, default=100.0,
                      help="simulated train step (the tiny config: a few steps/s)")
  args = parser.parse_args()
  config = fisjax.load_config("tiny")
  size, num_points = config.model.image_size, config.model.pointcloud.num_points
  data_dir = args.data_dir or tempfile.mkdtemp(prefix="fisjax_bench_")
  if not os.path.exists(os.path.join(data_dir, "fisjax_sim")):
    t0 = time.perf_counter()
    write_rlds_dataset(data_dir, "fisjax_sim",
                       (sim_like_episode(i, args.steps, size, num_points)
                        for i in range(args.episodes)),
                       sim_features(size, num_points))
    print(f"write {args.episodes} episodes x {args.steps} steps: "
          f"{time.perf_counter() - t0:.1f} s")
  config.data.datasets[0].data_dir = data_dir
  print(f"batch {config.data.batch_size}, image {size}px, {num_points} points, "
        f"chunk {config.model.action_chunk}, ratio {config.model.slow_fast_ratio}")
  for augment in (False, True):
    config.data.augment = augment
    # Production speed: no prefetch thread, batches made in the caller.
    config.data.prefetch = 0
    t0 = time.perf_counter()
    loader = make_train_loader(config, log=lambda _: None)
    build = time.perf_counter() - t0
    next(loader)
    t0 = time.perf_counter()
    for _ in range(args.batches):
      next(loader)
    dt = time.perf_counter() - t0
    loader.close()
    print(f"augment={augment!s:5}: build {build:4.1f} s (stats cached after the first), "
          f"{args.batches * config.data.batch_size / dt:7.0f} samples/s "
          f"({dt / args.batches * 1e3:.2f} ms per batch)")
    # Training-like: prefetch thread, a step that releases the GIL (as a jitted step does).
    config.data.prefetch = 2
    loader = make_train_loader(config, log=lambda _: None)
    next(loader)
    waits = []
    for _ in range(args.batches // 3):
      time.sleep(args.step_ms / 1e3)
      t0 = time.perf_counter()
      next(loader)
      waits.append(time.perf_counter() - t0)
    loader.close()
    print(f"  with prefetch=2 and a {args.step_ms:.0f} ms train step: next() waits "
          f"{np.mean(waits) * 1e3:.2f} ms on average, {np.max(waits) * 1e3:.2f} ms at most")


if __name__ == "__main__":
  main()
