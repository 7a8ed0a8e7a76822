"""Inputs shared by the policy benchmarks: normalisation statistics of plausible ranges and one
robot's observation."""

from __future__ import annotations

import numpy as np


def synthetic_stats(model) -> dict:
  """BOUNDS_Q99 statistics of plausible ranges (m, rad per step; gripper unnormalised)."""
  mask = [True] * (model.action_dim - 1) + [False]
  stat = lambda lo, hi: {"q01": lo, "q99": hi, "mask": mask}
  return {"action": stat([-0.05] * 3 + [-0.2] * 3 + [0.0], [0.05] * 3 + [0.2] * 3 + [1.0]),
          "state": stat([0.2, -0.4, 0.0, -0.5, -0.5, -0.5, 0.0],
                        [0.8, 0.4, 0.6, 0.5, 0.5, 0.5, 1.0])}


def robot_obs(model, seed: int = 0) -> dict:
  """One robot's observation without a batch axis or prompt: uint8 images, points (m), state."""
  rng = np.random.default_rng(seed)
  s = model.image_size
  return {"images": {c: rng.integers(0, 256, (s, s, 3), np.uint8) for c in model.cameras},
          "point_cloud": rng.uniform(-0.5, 0.5, (model.pointcloud.num_points, 3)).astype(
              np.float32),
          "state": rng.uniform(0.0, 0.5, (model.state_dim,)).astype(np.float32)}
