"""Fixed-size point clouds for System 1, in NumPy: from a dataset's cloud or from its depth.

Same semantics as :func:`fisjax.geometry.sample_points` (which runs inside jit): ``num``
points drawn uniformly from the valid ones, without replacement while there are at least
``num``, with repeats when there are fewer; no valid point gives ``num`` copies of the origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fisjax import geometry


def sample_points(rng: np.random.Generator, points: np.ndarray, valid: np.ndarray,
                  num: int) -> np.ndarray:
  """[P, 3], [P] bool -> [num, 3] float32."""
  idx = np.flatnonzero(valid)
  if idx.size == 0:
    return np.zeros((num, 3), np.float32)
  if idx.size >= num:
    pick = rng.choice(idx, size=num, replace=False)
  else:  # every valid point once, then repeats
    pick = np.concatenate([idx, rng.choice(idx, size=num - idx.size, replace=True)])
  return points[pick].astype(np.float32)


def fit_cloud(rng: np.random.Generator, cloud: np.ndarray, num: int,
              bounds: np.ndarray | None = None) -> np.ndarray:
  """A stored cloud [P, 3] -> [num, 3]: kept as it is when ``P == num`` and there are no
  ``bounds`` ([2, 3] min, max; metres), else resampled from its finite points inside them."""
  if cloud.shape[0] == num and bounds is None:
    return cloud.astype(np.float32)
  valid = np.all(np.isfinite(cloud), axis=-1)
  if bounds is not None:
    valid &= geometry.in_bounds(np.nan_to_num(cloud), bounds)
  return sample_points(rng, cloud, valid, num)


def cloud_from_depth(rng: np.random.Generator, depths: Sequence[np.ndarray],
                     intrinsics: Sequence[np.ndarray], extrinsics: Sequence[np.ndarray | None],
                     num: int, bounds: np.ndarray | None = None) -> np.ndarray:
  """Back-projects one depth map per camera, fuses them and samples ``num`` points (of those
  inside ``bounds`` when given).

  Args:
    depths: per camera [h, w] z-depth in metres (0 or non-finite: no surface).
    intrinsics: per camera [3, 3] K.
    extrinsics: per camera [4, 4] camera-to-world, or None for the camera frame.
    num: points to return.
    bounds: optional [2, 3] (min, max) box in the output frame (metres): points outside it are
      dropped before the sampling (:func:`fisjax.geometry.in_bounds`).

  Returns:
    [num, 3] float32, world frame (where extrinsics are given), metres.
  """
  all_points, all_valid = [], []
  for depth, k, e in zip(depths, intrinsics, extrinsics):
    p, v = geometry.depth_to_points(np.asarray(depth, np.float32), np.asarray(k, np.float32),
                                    None if e is None else np.asarray(e, np.float32))
    all_points.append(p)
    all_valid.append(v)
  points, valid = np.concatenate(all_points), np.concatenate(all_valid)
  if bounds is not None:
    valid &= geometry.in_bounds(points, bounds)
  return sample_points(rng, points, valid, num)
