"""Inputs shared by the policy benchmarks: normalisation statistics of plausible ranges."""

from __future__ import annotations


def synthetic_stats(model) -> dict:
  """BOUNDS_Q99 statistics of plausible ranges (m, rad per step; gripper unnormalised)."""
  mask = [True] * (model.action_dim - 1) + [False]
  stat = lambda lo, hi: {"q01": lo, "q99": hi, "mask": mask}
  return {"action": stat([-0.05] * 3 + [-0.2] * 3 + [0.0], [0.05] * 3 + [0.2] * 3 + [1.0]),
          "state": stat([0.2, -0.4, 0.0, -0.5, -0.5, -0.5, 0.0],
                        [0.8, 0.4, 0.6, 0.5, 0.5, 0.5, 1.0])}
