"""Camera geometry shared by the simulator, the data pipeline and the model.

Conventions (used everywhere in fisjax):
- ``intrinsics`` K: [3, 3] pinhole matrix in pixels, ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``,
  pixel (u, v) = (column, row), pixel centres at integer + 0.5.
- Camera frame: OpenCV, x right, y down, z forward (along the optical axis).
- ``extrinsics``: [4, 4] camera-to-world transform, ``p_world = R @ p_cam + t``.
- ``depth``: [H, W] z-depth in metres (distance along the optical axis, not along the ray);
  ``0`` or non-finite marks a pixel with no surface.
- Several cameras in one sim observation (and the sim dataset): the first camera's image and
  depth are ``image`` and ``depth``, each further one's ``image_<name>``, ``depth_<name>``
  (:func:`sim_obs_key`).

Every function works on NumPy arrays with NumPy and on JAX arrays under ``jit``/``vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _xp(*arrays):
  return np if all(isinstance(a, np.ndarray) for a in arrays) else jnp


def sim_obs_key(kind: str, index: int, camera: str) -> str:
  """The key of camera ``camera``'s ``kind`` (``"image"``, ``"depth"``), the ``index``-th of an
  observation's cameras: ``kind`` for the first, ``"<kind>_<camera>"`` for the others."""
  return kind if index == 0 else f"{kind}_{camera}"


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
  """K for a camera with vertical field of view ``fovy_deg`` (MuJoCo's ``fovy``), square pixels."""
  fy = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
  return np.array([[fy, 0.0, width / 2], [0.0, fy, height / 2], [0.0, 0.0, 1.0]], np.float32)


def depth_to_points(depth, intrinsics, extrinsics=None):
  """Back-projects a depth map to 3-D points.

  Args:
    depth: [..., H, W] z-depth in metres.
    intrinsics: [..., 3, 3] K.
    extrinsics: optional [..., 4, 4] camera-to-world; None keeps the camera frame.

  Returns:
    points: [..., H*W, 3] in metres (world frame if ``extrinsics`` is given), row-major order.
    valid: [..., H*W] bool, True where the depth is positive and finite.
  """
  xp = _xp(depth, intrinsics)
  h, w = depth.shape[-2:]
  v, u = xp.meshgrid(xp.arange(h, dtype=depth.dtype) + 0.5,
                     xp.arange(w, dtype=depth.dtype) + 0.5, indexing="ij")
  fx = intrinsics[..., 0, 0, None, None]
  fy = intrinsics[..., 1, 1, None, None]
  cx = intrinsics[..., 0, 2, None, None]
  cy = intrinsics[..., 1, 2, None, None]
  valid = xp.isfinite(depth) & (depth > 0)
  z = xp.where(valid, depth, 0.0)
  points = xp.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
  points = points.reshape(*depth.shape[:-2], h * w, 3)
  if extrinsics is not None:
    rot = extrinsics[..., None, :3, :3]
    points = (rot @ points[..., None])[..., 0] + extrinsics[..., None, :3, 3]
  return points, valid.reshape(*depth.shape[:-2], h * w)


def check_bounds(bounds, name: str = "bounds"):
  """A workspace box ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` (metres) -> [2, 3] float32
  NumPy array, or None for None; ValueError naming ``name`` for anything else."""
  if bounds is None:
    return None
  try:
    box = np.asarray(bounds, np.float64)
  except (TypeError, ValueError):
    box = None
  if box is None or box.shape != (2, 3) or not np.all(np.isfinite(box)):
    raise ValueError(f"{name}: expected ((xmin, ymin, zmin), (xmax, ymax, zmax)) in metres, "
                     f"finite, or None; got {bounds!r}")
  if np.any(box[0] >= box[1]):
    raise ValueError(f"{name}: every min must be below its max, got min {tuple(box[0])} and "
                     f"max {tuple(box[1])}")
  return box.astype(np.float32)


def in_bounds(points, bounds):
  """[..., N, 3] points -> [..., N] bool: inside the closed box ``bounds`` ([2, 3]: min, max).

  The workspace crop of 3-D policies: on the sim suite's tables ~90% of a camera's points are
  the table top, which says nothing about where the objects are; a box just above it gives
  System 1's 256 points to the objects and the gripper instead.
  """
  xp = _xp(points)
  box = xp.asarray(bounds, points.dtype)
  return xp.all((points >= box[0]) & (points <= box[1]), axis=-1)


def points_to_camera(points, extrinsics):
  """World points [..., N, 3] into the camera frame of ``extrinsics`` (camera-to-world)."""
  rot = extrinsics[..., None, :3, :3]
  return (jnp.swapaxes(rot, -1, -2) @ (points - extrinsics[..., None, :3, 3])[..., None])[..., 0]


def sample_points(rng: jax.Array, points: jax.Array, valid: jax.Array, num: int) -> jax.Array:
  """Draws ``num`` of the valid points, uniformly, inside jit (fixed output shape).

  Without replacement while there are at least ``num`` valid points, repeating points when there
  are fewer. A cloud with no valid point gives ``num`` copies of the origin.

  Args:
    rng: a PRNG key.
    points: [N, 3].
    valid: [N] bool.
    num: points to keep.

  Returns:
    [num, 3].
  """
  # Random keys, with invalid points pushed to the end; top-k takes the first `num`.
  keys = jax.random.uniform(rng, valid.shape) + jnp.where(valid, 0.0, 2.0)
  order = jnp.argsort(keys)
  n_valid = jnp.maximum(jnp.sum(valid), 1)
  idx = order[jnp.arange(num) % n_valid]
  return jnp.where(jnp.any(valid), points[idx], 0.0)
