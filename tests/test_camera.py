"""Tests for the ray-cast RGB-D camera (fisjax/sim/camera.py, fisjax/sim/raycast.py).

References: closed-form geometry in float64 NumPy (planes, spheres, projections) and C MuJoCo's
own ray caster ``mujoco.mj_multiRay`` (distances, hit geoms and surface normals).
"""

from __future__ import annotations

import fisjax  # isort: skip  (sets the MJX CPU XLA flag before JAX starts)  # noqa: F401

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from fisjax import geometry
from fisjax.sim.camera import Camera

W, H = 40, 32  # non-square, so that a width/height mix-up shows
BOX_POS, BOX_HALF = np.array([2.0, -0.3, 1.0]), 0.25
BALL_POS, BALL_R = np.array([3.0, 0.6, 1.1]), 0.35
RED = (1.0, 0.0, 0.0)
AMBIENT, DIFFUSE = 0.2, 0.6

# "front" sits at (0, 0, 1) and looks along world +x (OpenCV x = world -y, y = world -z);
# "above" looks at the box from above and in front, so its top and front faces both show.
SCENE = f"""
<mujoco>
  <worldbody>
    <camera name="front" pos="0 0 1" xyaxes="0 -1 0 0 0 1" fovy="60"/>
    <camera name="above" pos="0.5 -0.3 2" xyaxes="0 -1 0 1 0 1.5" fovy="60"/>
    <body name="box" pos="{BOX_POS[0]} {BOX_POS[1]} {BOX_POS[2]}">
      <freejoint/>
      <geom name="box" type="box" size="{BOX_HALF} {BOX_HALF} {BOX_HALF}" rgba="1 0 0 1"/>
    </body>
    <geom name="ball" type="sphere" pos="{BALL_POS[0]} {BALL_POS[1]} {BALL_POS[2]}"
          size="{BALL_R}" rgba="0 0.8 0 1"/>
    <geom name="hidden" type="box" pos="1 0 1" size="0.2 0.2 0.2" group="3" rgba="0 0 1 1"
          contype="0" conaffinity="0"/>
    <geom name="hidden_cylinder" type="cylinder" pos="1 1 1" size="0.1 0.1" group="3"
          contype="0" conaffinity="0"/>
  </worldbody>
</mujoco>
"""

# Every primitive, rotated, seen by a tilted camera: compared pixel by pixel with C MuJoCo.
PRIMITIVES_SCENE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <camera name="cam" pos="-1.2 -1.4 1.3" xyaxes="0.76 -0.65 0 0.3 0.35 0.89" fovy="55"/>
    <geom type="plane" size="2 2 0.1" rgba="0.7 0.7 0.7 1"/>
    <geom type="box" pos="0.3 0.2 0.3" euler="20 35 10" size="0.2 0.15 0.25" rgba="1 0 0 1"/>
    <geom type="sphere" pos="-0.3 0.5 0.3" size="0.2" rgba="0 1 0 1"/>
    <geom type="capsule" pos="0.6 -0.3 0.4" euler="60 0 30" size="0.08 0.25" rgba="0 0 1 1"/>
    <geom type="ellipsoid" pos="-0.2 -0.2 0.5" euler="0 40 70" size="0.1 0.25 0.15" rgba="1 1 0 1"/>
    <geom type="box" pos="0 1.2 0.6" size="0.8 0.05 0.6" rgba="0 1 1 1"/>
  </worldbody>
</mujoco>
"""


def _host(xml):
  model = mujoco.MjModel.from_xml_string(xml)
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  return model, data


def _pixel_rays(cam):
  """Unit pixel-centre rays [H*W, 3] in the OpenCV camera frame, float64, from K alone."""
  k = cam.intrinsics.astype(np.float64)
  v, u = np.meshgrid(np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5, indexing="ij")
  rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
  rays = rays.reshape(-1, 3)
  return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def _project(cam, ext, point):
  """World point -> (column, row) pixel indices and z-depth, float64."""
  ext = np.asarray(ext, np.float64)
  p_cam = ext[:3, :3].T @ (point - ext[:3, 3])
  uvw = cam.intrinsics.astype(np.float64) @ p_cam
  return int(uvw[0] / uvw[2]), int(uvw[1] / uvw[2]), p_cam[2]


@pytest.fixture(scope="module")
def scene():
  m, d = _host(SCENE)
  mx, dx = mjx.put_model(m), mjx.put_data(m, d)
  cam = Camera(m, "front", W, H, ambient=AMBIENT, diffuse=DIFFUSE, headlight=0.0,
               light_dir=(0.0, 0.0, -1.0))
  render = jax.jit(cam.render)
  rgb, depth = render(mx, dx)
  return dict(m=m, d=d, mx=mx, dx=dx, cam=cam, render=render, rgb=np.asarray(rgb),
              depth=np.asarray(depth), ext=np.asarray(cam.extrinsics(dx)))


def test_output_shapes_and_dtypes(scene):
  assert scene["rgb"].shape == (H, W, 3) and scene["rgb"].dtype == np.uint8
  assert scene["depth"].shape == (H, W) and scene["depth"].dtype == np.float32
  assert scene["cam"].intrinsics.shape == (3, 3) and scene["cam"].intrinsics.dtype == np.float32


def test_extrinsics_follow_mjcf_axes(scene):
  # MJCF xyaxes give MuJoCo's camera x and y; OpenCV's frame is (x, -y, -z) of MuJoCo's.
  x_mj, y_mj = np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])
  z_mj = np.cross(x_mj, y_mj)
  expected = np.eye(4)
  expected[:3, :3] = np.stack([x_mj, -y_mj, -z_mj], axis=1)
  expected[:3, 3] = [0.0, 0.0, 1.0]
  np.testing.assert_allclose(scene["ext"], expected, atol=1e-6)
  np.testing.assert_allclose(scene["cam"].intrinsics,
                             geometry.intrinsics_from_fovy(60.0, W, H), rtol=1e-6)


def test_box_face_depth_and_misses(scene):
  """The box's front face (x = 1.75, square to the optical axis) has z-depth 1.75 everywhere."""
  rays = _pixel_rays(scene["cam"]) @ scene["ext"][:3, :3].T  # world, float64
  origin = scene["ext"][:3, 3]
  face_x = BOX_POS[0] - BOX_HALF
  t = (face_x - origin[0]) / rays[:, 0]
  hit_pt = origin + t[:, None] * rays
  off = np.max(np.abs(hit_pt[:, 1:] - BOX_POS[1:]), axis=1)
  depth = scene["depth"].reshape(-1)
  on_face = off < BOX_HALF * 0.9  # keep away from the silhouette
  assert on_face.sum() > 20
  np.testing.assert_allclose(depth[on_face], face_x - origin[0], rtol=1e-2)
  np.testing.assert_allclose(depth[on_face], face_x - origin[0], rtol=1e-5)  # and in fact exact

  # Rays that miss the box (with a margin) and the ball's bounding sphere see nothing: depth 0.
  to_ball = BALL_POS - origin
  ball_gap = np.linalg.norm(np.cross(rays, to_ball), axis=1)  # ray-to-centre distance
  miss = (off > BOX_HALF * 1.5) & (ball_gap > BALL_R * 1.2)
  assert miss.sum() > 100
  assert np.all(depth[miss] == 0.0)


def test_sphere_depth(scene):
  rays = _pixel_rays(scene["cam"])
  ext = scene["ext"]
  centre_cam = ext[:3, :3].T @ (BALL_POS - ext[:3, 3])
  b = rays @ centre_cam
  disc = b ** 2 - (centre_cam @ centre_cam - BALL_R ** 2)
  inside = disc > 0.2 * BALL_R ** 2  # well inside the silhouette
  t = b - np.sqrt(np.maximum(disc, 0))
  expected = t * rays[:, 2]  # z-depth
  depth = scene["depth"].reshape(-1)
  assert inside.sum() > 10
  np.testing.assert_allclose(depth[inside], expected[inside], rtol=1e-2)
  np.testing.assert_allclose(depth[inside], expected[inside], rtol=1e-4)


def test_projection_lands_where_the_renderer_sees(scene):
  """K and the extrinsics map the ball's and the box's centres to pixels showing them."""
  cam, ext, rgb, depth = scene["cam"], scene["ext"], scene["rgb"], scene["depth"]
  u, v, z = _project(cam, ext, BALL_POS)
  assert 0 <= u < W and 0 <= v < H
  assert rgb[v, u, 1] > 0 and rgb[v, u, 0] == 0  # green ball
  # The pixel's ray passes within a pixel of the centre: the surface is about a radius nearer.
  assert z - BALL_R <= depth[v, u] < z - BALL_R + 0.05
  u, v, z = _project(cam, ext, BOX_POS)
  assert rgb[v, u, 0] > 0 and rgb[v, u, 1] == 0  # red box
  np.testing.assert_allclose(depth[v, u], z - BOX_HALF, rtol=1e-5)


def test_hidden_group_is_not_rendered(scene):
  # The group-3 box sits between the camera and the red box; the red box is still seen.
  u, v, _ = _project(scene["cam"], scene["ext"], np.array([1.0, 0.0, 1.0]))
  assert scene["depth"][v, u] == 0.0 or scene["depth"][v, u] > 1.5


@pytest.fixture(scope="module")
def point_cloud_fn(scene):
  return jax.jit(scene["cam"].point_cloud, static_argnums=(3, 4))


def _surface_distance(points):
  box = np.max(np.abs(points - BOX_POS), axis=1) - BOX_HALF  # |.| is 0 on the box surface
  ball = np.linalg.norm(points - BALL_POS, axis=1) - BALL_R
  return np.minimum(np.abs(box), np.abs(ball))


def test_point_cloud_lies_on_surfaces(scene, point_cloud_fn):
  rng = jax.random.key(0)
  world = np.asarray(point_cloud_fn(scene["dx"], scene["depth"], rng, 64, "world"), np.float64)
  assert world.shape == (64, 3)
  assert np.max(_surface_distance(world)) < 1e-3
  assert len(np.unique(world, axis=0)) == 64  # more valid pixels than points: no repeats
  # Camera frame: the same sampled points, before the camera-to-world transform.
  cam_pts = np.asarray(point_cloud_fn(scene["dx"], scene["depth"], rng, 64, "camera"), np.float64)
  ext = scene["ext"].astype(np.float64)
  np.testing.assert_allclose(cam_pts @ ext[:3, :3].T + ext[:3, 3], world, atol=1e-5)


def test_point_cloud_inside_bounds_comes_from_the_surfaces_in_the_box(scene):
  """A box around the ball only: every point on the ball, none on the red box."""
  bounds = (tuple(BALL_POS - 1.5 * BALL_R), tuple(BALL_POS + 1.5 * BALL_R))
  pts = np.asarray(scene["cam"].point_cloud(scene["dx"], scene["depth"], jax.random.key(2), 16,
                                            bounds=bounds), np.float64)
  np.testing.assert_allclose(np.linalg.norm(pts - BALL_POS, axis=1), BALL_R, atol=1e-3)
  everything = scene["cam"].point_cloud(scene["dx"], scene["depth"], jax.random.key(2), 16,
                                        bounds=((-9.0,) * 3, (9.0,) * 3))
  np.testing.assert_array_equal(
      everything, scene["cam"].point_cloud(scene["dx"], scene["depth"], jax.random.key(2), 16))


def test_point_cloud_of_empty_depth_is_origin(scene, point_cloud_fn):
  pts = point_cloud_fn(scene["dx"], np.zeros((H, W), np.float32), jax.random.key(1), 8, "world")
  assert np.all(np.asarray(pts) == 0.0)


def test_colours_and_lambert_shading():
  m, d = _host(SCENE)
  mx, dx = mjx.put_model(m), mjx.put_data(m, d)
  cam = Camera(m, "above", W, H, ambient=AMBIENT, diffuse=DIFFUSE, headlight=0.0,
               light_dir=(0.0, 0.0, -1.0))
  render = jax.jit(cam.render)
  ext = np.asarray(cam.extrinsics(dx))
  top = _project(cam, ext, BOX_POS + [0, 0, BOX_HALF])[:2]
  front = _project(cam, ext, BOX_POS - [BOX_HALF, 0, 0])[:2]

  def at(rgb, uv):
    return np.asarray(rgb)[uv[1], uv[0]].astype(int)

  # Light straight down: the top face gets ambient + diffuse, the front face only ambient.
  rgb, _ = render(mx, dx, None, jnp.array([0.0, 0.0, -1.0]))
  np.testing.assert_array_equal(at(rgb, top), [round(255 * (AMBIENT + DIFFUSE)), 0, 0])
  np.testing.assert_array_equal(at(rgb, front), [round(255 * AMBIENT), 0, 0])
  # Light travelling along +x (onto the front face): now the front is lit and the top is not.
  rgb, _ = render(mx, dx, None, jnp.array([2.0, 0.0, 0.0]))
  np.testing.assert_array_equal(at(rgb, front), [round(255 * (AMBIENT + DIFFUSE)), 0, 0])
  np.testing.assert_array_equal(at(rgb, top), [round(255 * AMBIENT), 0, 0])
  # Light at angle acos(0.25) from the top face's normal: Lambert's cosine, 0.25.
  rgb, _ = render(mx, dx, None, jnp.array([np.sqrt(1 - 0.25 ** 2), 0.0, -0.25]))
  np.testing.assert_array_equal(at(rgb, top), [round(255 * (AMBIENT + 0.25 * DIFFUSE)), 0, 0])

  # The camera's default light is the one it was built with.
  rgb_default, _ = jax.jit(cam.render)(mx, dx)
  np.testing.assert_array_equal(at(rgb_default, top), [round(255 * (AMBIENT + DIFFUSE)), 0, 0])

  # A headlight adds Lambert's cosine between the normal and the pixel's ray.
  head = Camera(m, "above", W, H, ambient=AMBIENT, diffuse=DIFFUSE, headlight=0.5,
                light_dir=(0.0, 0.0, -1.0))
  rgb_head, _ = jax.jit(head.render)(mx, dx)
  cam_pos = ext[:3, 3]
  for uv, point, n in ((front, BOX_POS - [BOX_HALF, 0, 0], [-1, 0, 0]),
                       (top, BOX_POS + [0, 0, BOX_HALF], [0, 0, 1])):
    ray = (point - cam_pos) / np.linalg.norm(point - cam_pos)
    lit = DIFFUSE if n[2] else 0.0
    expected = 255 * min(1.0, AMBIENT + lit + 0.5 * -np.dot(n, ray))
    assert abs(at(rgb_head, uv)[0] - expected) <= 3  # the pixel's ray is within a pixel of `ray`


def test_sphere_is_brighter_towards_the_light(scene):
  u, v, _ = _project(scene["cam"], scene["ext"], BALL_POS)
  rgb = scene["rgb"].astype(int)
  upper = rgb[v - 2, u, 1]  # image rows grow downwards; the light comes from above
  lower = rgb[v + 2, u, 1]
  assert upper > rgb[v, u, 1] >= lower  # the centre faces the camera, square to the light
  assert lower == round(255 * 0.8 * AMBIENT)  # lower half faces away from the light


def test_geom_rgba_override_and_alpha(scene):
  m, cam = scene["m"], scene["cam"]
  u, v, _ = _project(cam, scene["ext"], BOX_POS)
  rgba = np.array(m.geom_rgba, np.float32)
  box_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "box")
  rgba[box_id] = [0.0, 0.0, 1.0, 1.0]
  rgb, depth = scene["render"](scene["mx"], scene["dx"], jnp.asarray(rgba))
  rgb = np.asarray(rgb)
  assert rgb[v, u, 2] > 0 and rgb[v, u, 0] == 0 and rgb[v, u, 1] == 0
  np.testing.assert_array_equal(np.asarray(depth), scene["depth"])  # colour only
  rgba[box_id, 3] = 0.0  # alpha 0 hides it
  rgb, depth = scene["render"](scene["mx"], scene["dx"], jnp.asarray(rgba))
  assert np.asarray(depth)[v, u] == 0.0
  np.testing.assert_allclose(np.asarray(rgb)[v, u] / 255, (0.62, 0.68, 0.75), atol=1 / 255)


def test_vmap_over_envs(scene):
  m, cam = scene["m"], scene["cam"]
  xs = np.array([1.8, 2.0, 2.4])
  colours = np.array([[1, 0, 0], [0, 0, 1], [1, 1, 0]], np.float32)
  datas, rgbas = [], []
  box_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "box")
  for x, c in zip(xs, colours):
    d = mujoco.MjData(m)
    d.qpos[:3] = [x, BOX_POS[1], BOX_POS[2]]
    mujoco.mj_forward(m, d)
    datas.append(mjx.put_data(m, d))
    rgba = np.array(m.geom_rgba, np.float32)
    rgba[box_id, :3] = c
    rgbas.append(rgba)
  batch = jax.tree.map(lambda *xs: jnp.stack(xs), *datas)
  render = jax.jit(jax.vmap(cam.render, in_axes=(None, 0, 0)))
  rgb, depth = render(scene["mx"], batch, jnp.asarray(np.stack(rgbas)))
  assert rgb.shape == (3, H, W, 3) and depth.shape == (3, H, W)
  for i, (x, c) in enumerate(zip(xs, colours)):
    u, v, _ = _project(cam, scene["ext"], np.array([x, BOX_POS[1], BOX_POS[2]]))
    np.testing.assert_allclose(depth[i, v, u], x - BOX_HALF, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(rgb[i, v, u]) > 0, c > 0)


@pytest.mark.parametrize("caster", ["fisjax", pytest.param("mjx", marks=pytest.mark.slow)])
def test_matches_mujoco_ray_caster(caster):
  """Distances, hit geoms and normals agree with C MuJoCo's mj_multiRay on every primitive."""
  m, d = _host(PRIMITIVES_SCENE)
  cam = Camera(m, "cam", 48, 36, caster=caster, light_dir=(0.0, 0.0, -1.0), ambient=0.0,
               diffuse=1.0, headlight=0.0)
  mx, dx = mjx.put_model(m), mjx.put_data(m, d)
  rgb, depth = jax.jit(cam.render)(mx, dx)
  rgb, depth = np.asarray(rgb), np.asarray(depth).reshape(-1)

  ext = np.asarray(cam.extrinsics(dx), np.float64)
  rays_cam = _pixel_rays(cam)
  rays = rays_cam @ ext[:3, :3].T
  n = len(rays)
  geomid, dist, normal = np.zeros(n, np.int32), np.zeros(n), np.zeros(3 * n)
  mujoco.mj_multiRay(m, d, ext[:3, 3].copy(), rays.reshape(-1).copy(),
                     np.array([1, 1, 1, 0, 0, 0], np.uint8), True, -1, geomid, dist, normal, n,
                     mujoco.mjMAXVAL)
  normal = normal.reshape(n, 3)
  ref_depth = np.where(geomid >= 0, dist * rays_cam[:, 2], 0.0)
  seen = np.unique(geomid[geomid >= 0])
  assert len(seen) == m.ngeom  # every primitive is in view

  # Same hit geom (tested via depth) on all but a few silhouette pixels; equal depth where same.
  close = np.isclose(depth, ref_depth, rtol=1e-4, atol=1e-6)
  assert close.mean() > 0.98, close.mean()
  # Shading with ambient 0, diffuse 1 and the light straight down is the colour times n_z, so the
  # image gives back each pixel's normal z-component: compare with C MuJoCo's normals.
  hit = close & (geomid >= 0)
  colour = m.geom_rgba[geomid[hit], :3]
  channel = np.argmax(colour, axis=1)
  shade = rgb.reshape(-1, 3)[hit][np.arange(hit.sum()), channel] / 255.0
  expected = colour[np.arange(hit.sum()), channel] * np.maximum(normal[hit, 2], 0.0)
  np.testing.assert_allclose(shade, expected, atol=1.5 / 255)


def test_bad_inputs(scene):
  m = scene["m"]
  with pytest.raises(ValueError, match="front.*above|no camera named 'side'"):
    Camera(m, "side")
  with pytest.raises(ValueError, match="cylinder"):
    Camera(m, "front", geomgroup=(1, 1, 1, 1, 0, 0))  # shows the group-3 cylinder
  with pytest.raises(ValueError, match="geom_rgba"):
    scene["cam"].render(scene["mx"], scene["dx"], jnp.ones((2, 4)))
  with pytest.raises(ValueError, match="frame"):
    scene["cam"].point_cloud(scene["dx"], scene["depth"], jax.random.key(0), 8, frame="base")
  with pytest.raises(ValueError, match="depth"):
    scene["cam"].point_cloud(scene["dx"], scene["depth"][:-1], jax.random.key(0), 8)
  other = mjx.put_model(mujoco.MjModel.from_xml_string(PRIMITIVES_SCENE))
  with pytest.raises(ValueError, match="geoms"):
    scene["cam"].render(other, scene["dx"])


def test_capsule_hit_along_its_axis_and_from_the_side():
  """Rays parallel to a capsule's axis enter through the cap; rays square to it, the side."""
  from fisjax.sim import raycast

  radius, half = 0.1, 0.2
  groups = ((raycast.CAPSULE, np.array([0], np.int32)),)
  args = (jnp.zeros((1, 3)), jnp.eye(3)[None], jnp.array([[radius, half, 0.0]]), jnp.ones(1))
  cast = jax.jit(lambda origin, rays: raycast.cast(groups, *args, origin, rays, chunk=8))

  # Down the axis from z = 1, shifted sideways by each offset (origins differ: cast one by one).
  for x in (-0.15, -0.08, -0.03, 0.0, 0.04, 0.09, 0.13):  # inside and outside the radius
    dist, gid = cast(jnp.array([x, 0.0, 1.0]), jnp.array([[0.0, 0.0, -1.0]]))
    if abs(x) < radius:
      np.testing.assert_allclose(dist[0], 1.0 - half - np.sqrt(radius ** 2 - x ** 2), rtol=1e-5)
      assert gid[0] == 0
    else:
      assert dist[0] == -1.0 and gid[0] == -1
  # From the side at y = -1 along +y, at heights over the side and the caps.
  for z in (-0.35, -0.25, -0.15, -0.05, 0.05, 0.15, 0.25, 0.35):
    dist, _ = cast(jnp.array([0.0, -1.0, z]), jnp.array([[0.0, 1.0, 0.0]]))
    if abs(z) <= half:
      expected = 1.0 - radius
    elif abs(z) - half < radius:
      expected = 1.0 - np.sqrt(radius ** 2 - (abs(z) - half) ** 2)
    else:
      expected = -1.0
    np.testing.assert_allclose(dist[0], expected, rtol=1e-5)
