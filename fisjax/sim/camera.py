"""A jitted ray-cast RGB-D camera for MJX scenes.

One ray per pixel, through the pixel centre, is cast from an MJCF ``<camera>`` into the scene; the
hit distance gives the depth, and the hit geom's colour shaded by a Lambert term (the primitive's
analytic normal against a directional light) gives the RGB. Everything is pure JAX: ``render``
jits, and vmaps over environments with ``jax.vmap(cam.render, in_axes=(None, 0))``.

Conventions (those of :mod:`fisjax.geometry`):

- Camera frame: OpenCV, x right, y down, z forward. MuJoCo cameras look along their -z axis with
  y up, so ``R_opencv = R_mujoco @ diag(1, -1, -1)``.
- ``intrinsics`` K from the camera's ``fovy`` and the image size (square pixels, pixel centres at
  integer + 0.5); ``extrinsics`` camera-to-world, ``p_world = R @ p_cam + t``.
- ``depth`` is z-depth in metres (ray distance x cosine between the ray and the optical axis), 0
  where the ray hits nothing.

Which geoms are seen (the fisjax geom-group convention, followed by the scenes in ``fisjax/sim``):

- Groups 0, 1 and 2 are rendered; groups 3, 4 and 5 are hidden: put collision-only geoms in group
  3 (and visual-only geoms, ``contype=conaffinity=0``, in groups 0-2). Geoms whose colour has alpha
  0 are hidden too; any other alpha is drawn opaque.
- Supported types: plane, sphere, capsule, ellipsoid, box. A visible cylinder, height field or
  mesh is a ``ValueError``: use a capsule or box, or put it in group 3. (``caster="mjx"`` casts
  with ``mjx.ray`` instead, which also hits meshes, at about 100x the cost of a primitive and
  shaded flat; it cannot hit cylinders or height fields either.)
- Colour: the geom's ``rgba``, or its material's ``rgba`` when the geom has a material and its
  own rgba is MuJoCo's default (MuJoCo's precedence rule). Textures, specular light and shadows
  are not rendered.

Cost grows with pixels x visible geoms: measured numbers are in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from fisjax import geometry
from fisjax.sim import raycast

#: Geom groups 0-5 that are rendered by default (1) or hidden (0): 0-2 visible, 3-5 hidden.
VISIBLE_GROUPS = (1, 1, 1, 0, 0, 0)

# MuJoCo's default geom rgba: a geom with a material and this rgba takes the material's colour.
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
# Light direction used when the model has no light: mostly down, from the front left.
_FALLBACK_LIGHT_DIR = (0.3, 0.4, -1.0)
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
_MJX_TYPES = (*raycast.PRIMITIVES, _MESH)


class Camera:
  """A ray-cast RGB-D camera for one MJCF camera; build once, use inside jit and vmap.

  Args:
    mj_model: the host ``mujoco.MjModel`` of the scene (the one the ``mjx.Model`` was put from).
    camera: name of an MJCF ``<camera>`` (fixed in the world or attached to a body).
    width, height: image size in pixels.
    geomgroup: per group 0-5, 1 if rendered (default :data:`VISIBLE_GROUPS`: 0-2 visible).
    bodyexclude: bodies (ids or names) whose geoms the rays ignore, e.g. a wrist camera's own body.
    light_dir: [3] world direction the light travels (MuJoCo's convention: towards the scene).
      Default: the direction of the model's first light in its default state, or
      ``(0.3, 0.4, -1)`` normalised if the model has none.
    ambient: light reaching every surface, as a fraction of its colour.
    diffuse: weight of the Lambert term ``max(0, -n . light_dir)``.
    headlight: weight of a second Lambert term for a light travelling along each pixel's ray
      (MuJoCo's headlight), which keeps faces turned to the camera but away from the light
      readable. A pixel gets ``min(1, ambient + diffuse max(0, -n . light_dir) + headlight
      max(0, -n . ray))`` of its geom's colour.
    background: RGB in [0, 1] of pixels whose ray hits nothing.
    caster: "fisjax" (:mod:`fisjax.sim.raycast`, the fast default) or "mjx" (``mjx.ray`` per
      pixel; about 3x slower at batch 64, but also hits meshes).
    rays_per_chunk: rays cast together (speed only; see :func:`fisjax.sim.raycast.cast`).

  Attributes:
    intrinsics: ``np.float32 [3, 3]`` K in pixels.
    camera_id, width, height: as built.
  """

  def __init__(self, mj_model: mujoco.MjModel, camera: str = "front", width: int = 64,
               height: int = 64, *, geomgroup: Sequence[int] = VISIBLE_GROUPS,
               bodyexclude: Sequence[int | str] = (), light_dir: Sequence[float] | None = None,
               ambient: float = 0.3, diffuse: float = 0.6, headlight: float = 0.3,
               background: Sequence[float] = (0.62, 0.68, 0.75), caster: str = "fisjax",
               rays_per_chunk: int = 256):
    if not isinstance(mj_model, mujoco.MjModel):
      raise ValueError(f"mj_model: expected a host mujoco.MjModel, got {type(mj_model).__name__}")
    cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0:
      names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
      raise ValueError(f"camera: no camera named {camera!r} in the model; it has {names}")
    if int(width) <= 0 or int(height) <= 0:
      raise ValueError(f"width, height: expected positive pixel counts, got {width}x{height}")
    if np.any(mj_model.cam_sensorsize[cam_id] > 0):
      raise ValueError(f"camera {camera!r}: sensorsize/focal intrinsics are not supported, use "
                       "fovy")
    if caster not in ("fisjax", "mjx"):
      raise ValueError(f"caster: expected 'fisjax' or 'mjx', got {caster!r}")
    geomgroup = tuple(int(bool(g)) for g in geomgroup)
    if len(geomgroup) != mujoco.mjNGROUP:
      raise ValueError(f"geomgroup: expected {mujoco.mjNGROUP} flags, got {len(geomgroup)}")

    self.camera_id = int(cam_id)
    self.width, self.height = int(width), int(height)
    self.intrinsics = geometry.intrinsics_from_fovy(float(mj_model.cam_fovy[cam_id]), self.width,
                                                    self.height)
    self._ngeom = int(mj_model.ngeom)
    self._caster = caster
    self._chunk = int(rays_per_chunk)
    self._geomgroup = geomgroup
    self._bodyexclude = tuple(self._body_id(mj_model, b) for b in bodyexclude)

    # The geoms the rays can hit, fixed at construction (MJX keeps these model fields static).
    group = np.clip(mj_model.geom_group, 0, mujoco.mjNGROUP - 1)
    visible = np.array(geomgroup, bool)[group]
    for b in self._bodyexclude:
      visible &= mj_model.geom_bodyid != b
    castable = raycast.PRIMITIVES if caster == "fisjax" else _MJX_TYPES
    bad = [f"{mj_model.geom(i).name or f'geom {i}'} ({mujoco.mjtGeom(t).name[7:].lower()})"
           for i, t in enumerate(mj_model.geom_type) if visible[i] and int(t) not in castable]
    if bad:
      raise ValueError(f"mj_model: visible geoms of a type the {caster!r} caster cannot hit: "
                       f"{bad}; use a capsule or box, or put them in geom group 3 (hidden)")
    self._geom_type = mj_model.geom_type.astype(np.int32)
    self._groups = raycast.group_geoms(self._geom_type, visible)

    # Base colours [ngeom, 4] with MuJoCo's geom-versus-material precedence.
    rgba = mj_model.geom_rgba.astype(np.float32).copy()
    matid = mj_model.geom_matid
    use_mat = (matid >= 0) & np.all(np.isclose(rgba, _DEFAULT_RGBA), axis=1)
    rgba[use_mat] = mj_model.mat_rgba[matid[use_mat]]
    self._base_rgba = rgba

    if light_dir is None:
      light_dir = self._model_light_dir(mj_model)
    self._light_dir = self._check_light(light_dir)
    self._ambient, self._diffuse, self._headlight = float(ambient), float(diffuse), float(headlight)
    background = np.asarray(background, np.float32)
    if background.shape != (3,):
      raise ValueError(f"background: expected RGB [3] in [0, 1], got shape {background.shape}")
    self._background = background

    # Unit ray directions in the camera (OpenCV) frame, row-major over pixels, and their cosine
    # to the optical axis, which turns a ray distance into z-depth.
    k = self.intrinsics
    v, u = np.meshgrid(np.arange(self.height) + 0.5, np.arange(self.width) + 0.5, indexing="ij")
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    rays = rays.reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    self._rays_cam = rays.astype(np.float32)  # [H*W, 3]
    self._cos = rays[:, 2].astype(np.float32)  # [H*W]

  # ----------------------------------------------------------------------------------------------
  @staticmethod
  def _body_id(mj_model, body):
    if isinstance(body, str):
      i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, body)
      if i < 0:
        raise ValueError(f"bodyexclude: no body named {body!r}")
      return int(i)
    if not 0 <= int(body) < mj_model.nbody:
      raise ValueError(f"bodyexclude: body id {body} out of range [0, {mj_model.nbody})")
    return int(body)

  @staticmethod
  def _model_light_dir(mj_model):
    if mj_model.nlight == 0:
      return _FALLBACK_LIGHT_DIR
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)
    return data.light_xdir[0].copy()

  @staticmethod
  def _check_light(light_dir):
    light_dir = np.asarray(light_dir, np.float32)
    if light_dir.shape != (3,) or not np.all(np.isfinite(light_dir)) or not np.any(light_dir):
      raise ValueError(f"light_dir: expected a finite non-zero [3] direction, got {light_dir!r}")
    return light_dir / np.linalg.norm(light_dir)

  # ----------------------------------------------------------------------------------------------
  def extrinsics(self, data: mjx.Data) -> jax.Array:
    """Camera-to-world [4, 4] float32 in the OpenCV convention, from ``data.cam_xpos/cam_xmat``.

    NumPy in, NumPy out: host data (``jax.device_get`` of an ``mjx.Data``) is computed on the
    host, with no JAX trace (the collector relies on that, see :func:`fisjax.sim.warm_up`).
    """
    xp = np if isinstance(data.cam_xmat, np.ndarray) else jnp
    rot = data.cam_xmat[self.camera_id].reshape(3, 3) * xp.asarray([1.0, -1.0, -1.0])
    top = xp.concatenate([rot, data.cam_xpos[self.camera_id][:, None]], axis=1)
    return xp.concatenate([top, xp.asarray([[0.0, 0.0, 0.0, 1.0]])], axis=0).astype(xp.float32)

  def render(self, model: mjx.Model, data: mjx.Data, geom_rgba: jax.Array | None = None,
             light_dir: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Renders one RGB-D image.

    Args:
      model: the ``mjx.Model`` (its ``geom_size`` is read, so sizes may vary per env).
      data: ``mjx.Data`` after kinematics (``geom_xpos/xmat`` and ``cam_xpos/xmat`` up to date,
        as after ``mjx.step``, ``mjx.forward`` or ``mjx.kinematics``).
      geom_rgba: optional [ngeom, 4] colours in [0, 1] replacing the model's for every geom
        (per-env colour randomisation); alpha 0 hides a geom.
      light_dir: optional [3] world light direction replacing the camera's (need not be unit).

    Returns:
      rgb: [H, W, 3] uint8.
      depth: [H, W] float32 z-depth in metres, 0 where no geom is hit.
    """
    if model.ngeom != self._ngeom:
      raise ValueError(f"model: this Camera was built for a model with {self._ngeom} geoms, got "
                       f"{model.ngeom}")
    if geom_rgba is None:
      rgba = jnp.asarray(self._base_rgba)
    else:
      rgba = jnp.asarray(geom_rgba, jnp.float32)
      if rgba.shape != (self._ngeom, 4):
        raise ValueError(f"geom_rgba: expected [{self._ngeom}, 4], got {rgba.shape}")
    if light_dir is None:
      light = jnp.asarray(self._light_dir)
    else:
      light = jnp.asarray(light_dir, jnp.float32)
      if light.shape != (3,):
        raise ValueError(f"light_dir: expected [3], got {light.shape}")
      light = light / jnp.maximum(jnp.linalg.norm(light), 1e-12)

    ext = self.extrinsics(data)
    origin = ext[:3, 3]
    rays = jnp.asarray(self._rays_cam) @ ext[:3, :3].T  # [P, 3] world directions
    if self._caster == "fisjax":
      dist, gid = raycast.cast(self._groups, data.geom_xpos, data.geom_xmat, model.geom_size,
                               rgba[:, 3], origin, rays, chunk=self._chunk)
    else:
      dist, gid = self._cast_mjx(model, data, None if geom_rgba is None else rgba, origin, rays)
    hit = gid >= 0
    points = origin + jnp.maximum(dist, 0.0)[:, None] * rays
    normal = raycast.normals(self._geom_type, data.geom_xpos, data.geom_xmat, model.geom_size,
                             gid, points)
    # Meshes have no analytic normal here: shade them as if facing the camera.
    normal = jnp.where((jnp.asarray(self._geom_type)[jnp.maximum(gid, 0)] == _MESH)[:, None],
                       -rays, normal)
    lambert = jnp.maximum(0.0, -normal @ light)
    facing = jnp.maximum(0.0, -jnp.sum(normal * rays, axis=-1))
    shade = jnp.clip(self._ambient + self._diffuse * lambert + self._headlight * facing, 0.0, 1.0)
    colour = rgba[jnp.maximum(gid, 0), :3] * shade[:, None]
    rgb = jnp.where(hit[:, None], colour, jnp.asarray(self._background))
    rgb = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    depth = jnp.where(hit, dist * self._cos, 0.0).astype(jnp.float32)
    return rgb.reshape(self.height, self.width, 3), depth.reshape(self.height, self.width)

  def _cast_mjx(self, model, data, geom_rgba, origin, rays):
    if geom_rgba is not None:
      model = model.replace(geom_rgba=geom_rgba)
    if model.mat_rgba.shape[0] == 0:
      # mjx.ray indexes mat_rgba[geom_matid] even when the model has no material (an empty array
      # that gather cannot index); one dummy row is never used since every geom_matid is -1.
      model = model.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))
    cast = functools.partial(mjx.ray, geomgroup=self._geomgroup, flg_static=True,
                             bodyexclude=self._bodyexclude or -1)
    return jax.vmap(cast, in_axes=(None, None, None, 0))(model, data, origin, rays)

  def point_cloud(self, data: mjx.Data, depth: jax.Array, rng: jax.Array, num_points: int,
                  frame: str = "world", bounds=None) -> jax.Array:
    """A fixed-size point cloud from a rendered depth map, inside jit.

    Args:
      data: the ``mjx.Data`` the depth was rendered from (for the extrinsics).
      depth: [H, W] z-depth in metres (0 = no surface), as returned by :meth:`render`.
      rng: PRNG key for the uniform subsampling (:func:`fisjax.geometry.sample_points`).
      num_points: N, the number of points returned.
      frame: "world" (world frame) or "camera" (OpenCV camera frame); metres.
      bounds: optional ((xmin, ymin, zmin), (xmax, ymax, zmax)) box in ``frame`` (metres): only
        the pixels whose points lie inside it are sampled (:func:`fisjax.geometry.in_bounds`).

    Returns:
      [N, 3] float32 points on the seen surfaces (inside ``bounds``), drawn without replacement
      while there are at least N such pixels (N copies of the origin if there is none).
    """
    if frame not in ("world", "camera"):
      raise ValueError(f"frame: expected 'world' or 'camera', got {frame!r}")
    if depth.shape != (self.height, self.width):
      raise ValueError(f"depth: expected [{self.height}, {self.width}], got {depth.shape}")
    ext = self.extrinsics(data) if frame == "world" else None
    points, valid = geometry.depth_to_points(jnp.asarray(depth, jnp.float32),
                                             jnp.asarray(self.intrinsics), ext)
    box = geometry.check_bounds(bounds, "bounds")
    if box is not None:
      valid = valid & geometry.in_bounds(points, box)
    return geometry.sample_points(rng, points, valid, int(num_points)).astype(jnp.float32)
