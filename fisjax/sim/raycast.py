"""Ray casting against MuJoCo primitives, shaped for dense per-pixel use under jit and vmap.

The geometry is that of ``mjx.ray`` (same primitives, same hit rules: the nearest ``t >= 0``;
planes are hit from their front side only; a plane of size 0 is infinite), rearranged for images:
the geoms are split by type once, at construction (static index arrays), the ray origin is
transformed into each geom frame once instead of once per ray, and each type's test is one fused
elementwise expression over ``[rays, geoms]``. The rays are cast in chunks (``lax.map``) so that
the intermediates stay in cache when many environments are batched. On the Panda-like benchmark
scene this is about 3x faster than ``jax.vmap(mjx.ray)`` at 64 environments (docs/benchmarks.md).

Supported: plane, sphere, capsule, ellipsoid, box (``PRIMITIVES``). Everything is float32, metres.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Plain ints: comparing a jax array with a pybind ``mjtGeom`` enum silently gives Python False.
PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
PRIMITIVES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid",
              BOX: "box"}

#: Static grouping of the castable geoms: ``((geom_type, geom_ids int32 [G_t]), ...)``.
GeomGroups = tuple[tuple[int, np.ndarray], ...]


def group_geoms(geom_type: np.ndarray, mask: np.ndarray) -> GeomGroups:
  """Splits the geoms selected by ``mask`` [ngeom] bool by type (only ``PRIMITIVES``)."""
  groups = []
  for t in PRIMITIVES:
    (ids,) = np.nonzero(mask & (geom_type == t))
    if ids.size:
      groups.append((t, ids.astype(np.int32)))
  return tuple(groups)


def _first_root(a, b, c):
  """Smallest ``t >= 0`` with ``a t^2 + 2 b t + c = 0``, ``inf`` if none (or ``a`` ~ 0)."""
  disc = b * b - a * c
  sq = jnp.sqrt(jnp.maximum(disc, 0.0))
  inv_a = 1.0 / jnp.maximum(a, 1e-12)
  t0, t1 = (-b - sq) * inv_a, (-b + sq) * inv_a
  t = jnp.where(t0 >= 0, t0, t1)
  return jnp.where((disc >= 0) & (t >= 0) & (a > 1e-12), t, jnp.inf)


def _distance(geom_type: int, size, org, vec):
  """Hit distances [R, G] for one geom type.

  Args:
    geom_type: one of ``PRIMITIVES``.
    size: [G, 3] geom sizes (MuJoCo's meaning per type).
    org: [G, 3] the ray origin in each geom frame.
    vec: [R, G, 3] unit ray directions in each geom frame.
  """
  ox, oy, oz = org[:, 0], org[:, 1], org[:, 2]
  vx, vy, vz = vec[..., 0], vec[..., 1], vec[..., 2]
  if geom_type == PLANE:
    t = -oz / jnp.where(vz < 0, vz, -1.0)
    ok = (vz < 0) & (t >= 0)
    for o, v, s in ((ox, vx, size[:, 0]), (oy, vy, size[:, 1])):
      ok &= (s <= 0) | (jnp.abs(o + t * v) <= s)
    return jnp.where(ok, t, jnp.inf)
  if geom_type == SPHERE:
    return _first_root(1.0, vx * ox + vy * oy + vz * oz,
                       ox * ox + oy * oy + oz * oz - size[:, 0] ** 2)
  if geom_type == ELLIPSOID:
    inv = 1.0 / size
    ex, ey, ez = vx * inv[:, 0], vy * inv[:, 1], vz * inv[:, 2]
    qx, qy, qz = ox * inv[:, 0], oy * inv[:, 1], oz * inv[:, 2]
    return _first_root(ex * ex + ey * ey + ez * ez, ex * qx + ey * qy + ez * qz,
                       qx * qx + qy * qy + qz * qz - 1.0)
  if geom_type == CAPSULE:
    # The infinite cylinder's entry point; if it lies past an end, the ray can only enter through
    # that end's cap sphere (two square roots instead of three). A ray parallel to the axis
    # enters through the cap facing it.
    radius, half = size[:, 0], size[:, 1]
    a = vx * vx + vy * vy
    b = vx * ox + vy * oy
    c = ox * ox + oy * oy - radius ** 2
    disc = b * b - a * c
    parallel = a < 1e-12
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(parallel, 1.0, a)
    z = jnp.where(parallel, -jnp.sign(vz) * jnp.inf, oz + t_side * vz)
    side_ok = ~parallel & (disc >= 0) & (t_side >= 0) & (jnp.abs(z) <= half)
    cz = oz - jnp.where(z > 0, half, -half)  # origin relative to the chosen cap's centre
    t_cap = _first_root(1.0, b + vz * cz, ox * ox + oy * oy + cz * cz - radius ** 2)
    cap_ok = jnp.where(parallel, c <= 0, disc >= 0) & ~side_ok
    return jnp.where(side_ok, t_side, jnp.where(cap_ok, t_cap, jnp.inf))
  if geom_type == BOX:
    # Slab method: the ray is inside the box for t in [near, far].
    near, far = -jnp.inf, jnp.inf
    for o, v, s in ((ox, vx, size[:, 0]), (oy, vy, size[:, 1]), (oz, vz, size[:, 2])):
      inv = 1.0 / jnp.where(jnp.abs(v) < 1e-12, 1e-12, v)
      t1, t2 = (-s - o) * inv, (s - o) * inv
      near, far = jnp.maximum(near, jnp.minimum(t1, t2)), jnp.minimum(far, jnp.maximum(t1, t2))
    t = jnp.where(near >= 0, near, far)
    return jnp.where((near <= far) & (t >= 0), t, jnp.inf)
  raise ValueError(f"geom_type: expected one of {sorted(PRIMITIVES)}, got {geom_type}")


def _cast_chunk(groups, geom_xpos, geom_xmat, geom_size, geom_alpha, origin, rays):
  best = jnp.full(rays.shape[:1], jnp.inf)
  best_id = jnp.full(rays.shape[:1], -1, jnp.int32)
  for geom_type, ids in groups:
    rot = geom_xmat[ids]  # [G, 3, 3] geom-to-world
    org = jnp.einsum("gji,gj->gi", rot, origin - geom_xpos[ids])
    vec = jnp.einsum("rj,gji->rgi", rays, rot)
    t = _distance(geom_type, geom_size[ids], org, vec)
    t = jnp.where(geom_alpha[ids] > 0, t, jnp.inf)
    k = jnp.argmin(t, axis=1)
    t_min = jnp.take_along_axis(t, k[:, None], axis=1)[:, 0]
    closer = t_min < best
    best = jnp.where(closer, t_min, best)
    best_id = jnp.where(closer, jnp.asarray(ids)[k], best_id)
  return best, best_id


def cast(groups: GeomGroups, geom_xpos: jax.Array, geom_xmat: jax.Array, geom_size: jax.Array,
         geom_alpha: jax.Array, origin: jax.Array, rays: jax.Array,
         chunk: int = 256) -> tuple[jax.Array, jax.Array]:
  """Nearest hit of each ray among the geoms in ``groups``.

  Args:
    groups: from :func:`group_geoms` (static).
    geom_xpos: [ngeom, 3] world positions (``mjx.Data.geom_xpos``).
    geom_xmat: [ngeom, 3, 3] world rotations (``mjx.Data.geom_xmat``).
    geom_size: [ngeom, 3] (``mjx.Model.geom_size``).
    geom_alpha: [ngeom]; geoms with alpha 0 are not hit (as in ``mjx.ray``).
    origin: [3] common origin of the rays, world frame.
    rays: [R, 3] unit directions, world frame.
    chunk: rays cast together per ``lax.map`` iteration (speed only, no effect on results).

  Returns:
    dist: [R] float32 distance along the ray in metres, -1 where nothing is hit.
    geom_id: [R] int32 id of the hit geom, -1 where nothing is hit.
  """
  n = rays.shape[0]
  if not groups:
    return jnp.full((n,), -1.0), jnp.full((n,), -1, jnp.int32)
  chunk = max(1, min(int(chunk), n))
  pad = -n % chunk
  rays = jnp.concatenate([rays, jnp.broadcast_to(rays[:1], (pad, 3))]) if pad else rays
  fn = lambda r: _cast_chunk(groups, geom_xpos, geom_xmat, geom_size, geom_alpha, origin, r)
  if rays.shape[0] == chunk:
    dist, geom_id = fn(rays)
  else:
    dist, geom_id = jax.lax.map(fn, rays.reshape(-1, chunk, 3))
  dist, geom_id = dist.reshape(-1)[:n], geom_id.reshape(-1)[:n]
  hit = jnp.isfinite(dist)
  return jnp.where(hit, dist, -1.0), jnp.where(hit, geom_id, -1)


def normals(geom_type: np.ndarray, geom_xpos: jax.Array, geom_xmat: jax.Array,
            geom_size: jax.Array, geom_id: jax.Array, points: jax.Array) -> jax.Array:
  """Outward unit surface normals [R, 3] (world frame) at hit ``points`` [R, 3] of ``geom_id`` [R].

  ``geom_type`` [ngeom] is the model's static type array. A geom id of -1 gives an arbitrary
  unit vector (mask those pixels). Non-primitive types get +z of the geom frame.
  """
  gid = jnp.maximum(geom_id, 0)
  rot = geom_xmat[gid]  # [R, 3, 3]
  local = jnp.einsum("rji,rj->ri", rot, points - geom_xpos[gid])
  size = geom_size[gid]
  gtype = jnp.asarray(geom_type, jnp.int32)[gid][:, None]
  zero = jnp.zeros_like(local[:, 0])
  plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], local.dtype), local.shape)
  capsule = local - jnp.stack([zero, zero, jnp.clip(local[:, 2], -size[:, 1], size[:, 1])], -1)
  ellipsoid = local / jnp.maximum(jnp.square(size), 1e-12)
  # Box: the face whose coordinate is nearest its half-size (relative), outward.
  rel = jnp.abs(local) / jnp.maximum(size, 1e-12)
  box = jax.nn.one_hot(jnp.argmax(rel, axis=-1), 3, dtype=local.dtype) * jnp.sign(local)
  n_local = jnp.select([gtype == SPHERE, gtype == CAPSULE, gtype == ELLIPSOID, gtype == BOX],
                       [local, capsule, ellipsoid, box], plane)
  n_world = jnp.einsum("rij,rj->ri", rot, n_local)
  return n_world / jnp.maximum(jnp.linalg.norm(n_world, axis=-1, keepdims=True), 1e-12)
