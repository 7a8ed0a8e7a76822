"""close_laptop_lid, toilet_seat_down, close_fridge and sweep_to_dustpan: their geometry against
MuJoCo's own kinematics, their randomisation ranges, success predicates, and the scripted
experts (success false at reset, true after the expert)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import sim_cache
from mujoco import mjx

from fisjax import sim
from fisjax.sim import panda
from fisjax.sim.tasks import base, pushing

TASKS = ("close_laptop_lid", "toilet_seat_down", "close_fridge", "sweep_to_dustpan")
#: Articulated tasks: (hinge joint, moving geom, axes function of the part).
HINGED = {"close_laptop_lid": ("screen_hinge", "screen", pushing.flap_axes),
          "toilet_seat_down": ("seat_hinge", "seat", pushing.flap_axes),
          "close_fridge": ("door_hinge", "door", pushing.door_axes)}
BATCH = 16


def _host(task: str):
  env = sim_cache.env(task)
  return env, mujoco.MjData(env.mj_model)


# --- the pushing helpers --------------------------------------------------------------------------

def test_pad_support_is_the_farthest_pad_corner():
  """Against the pads' eight corners (the support function of a box is attained at one)."""
  corners = np.array(list(itertools.product(
      (-pushing.PAD_HALF_X, pushing.PAD_HALF_X), (-pushing.PAD_HALF_Y, pushing.PAD_HALF_Y),
      (-pushing.PAD_TOP, pushing.PAD_TIP))))
  for d in np.random.default_rng(0).normal(size=(32, 3)):
    d /= np.linalg.norm(d)
    np.testing.assert_allclose(pushing.pad_support(jnp.asarray(d)), (corners @ d).max(),
                               atol=1e-7)


def test_pad_block_matches_the_closed_gripper_in_the_model():
  """The pad block of pushing.py is where MuJoCo puts the closed finger pads, TCP frame."""
  env, data = _host("close_fridge")
  data.qpos[list(env.controller.arm_qadr)] = panda.HOME_QPOS
  mujoco.mj_forward(env.mj_model, data)
  tcp = env.mj_model.site("tcp").id
  tcp_pos, tcp_rot = data.site_xpos[tcp], data.site_xmat[tcp].reshape(3, 3)
  lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
  for name in panda.FINGER_JOINTS:
    g = env.mj_model.geom(f"{name}_pad").id
    rot = tcp_rot.T @ data.geom_xmat[g].reshape(3, 3)
    centre = tcp_rot.T @ (data.geom_xpos[g] - tcp_pos)
    extent = np.abs(rot) @ env.mj_model.geom_size[g]
    lo, hi = np.minimum(lo, centre - extent), np.maximum(hi, centre + extent)
  np.testing.assert_allclose(lo, [-pushing.PAD_HALF_X, -pushing.PAD_HALF_Y, -pushing.PAD_TOP],
                             atol=1e-6)
  np.testing.assert_allclose(hi, [pushing.PAD_HALF_X, pushing.PAD_HALF_Y, pushing.PAD_TIP],
                             atol=1e-6)


@pytest.mark.parametrize("task", sorted(HINGED))
def test_part_axes_follow_mujoco_hinge(task):
  """flap_axes / door_axes (the experts' model of the moving part) against MuJoCo's pose of the
  part's geom: ``along`` is the geom's long in-plane axis, ``normal`` its thin axis."""
  joint, geom, axes = HINGED[task]
  env, data = _host(task)
  fixture = env.mj_model.body_parentid[env.mj_model.body(geom).id]  # the part's body = its geom
  g = env.mj_model.geom(geom).id
  for angle in (0.0, 0.4, 1.0, 1.6):
    data.qpos[env.task.qadr(joint)] = angle
    mujoco.mj_forward(env.mj_model, data)
    frame_rot = data.xmat[fixture].reshape(3, 3)
    along, normal = (np.asarray(v) for v in axes(jnp.float32(angle)))
    geom_rot = frame_rot.T @ data.geom_xmat[g].reshape(3, 3)  # geom axes in the fixture frame
    # Flaps: thin along the geom's z, long along x. Doors: thin along x, wide along y.
    thin, wide = (2, 0) if axes is pushing.flap_axes else (0, 1)
    np.testing.assert_allclose(geom_rot[:, thin], normal, atol=1e-6)
    np.testing.assert_allclose(geom_rot[:, wide], along, atol=1e-6)


@pytest.mark.parametrize("task", TASKS)
def test_declarations_and_domain_variation(task):
  """Recolourable geoms exist and are visible; distractor regions are on the table; the env
  builds with colours and distractors (host model only, nothing jitted)."""
  env = sim.make(task, colours=True, distractors=3, cameras=())
  model = env.mj_model
  for name in env.task.recolourable:
    assert model.geom_rgba[env.task.geom(name), 3] > 0, name
  for (x0, y0), (x1, y1) in env.task.distractor_regions:
    assert 0.25 <= x0 < x1 <= 0.8 and -0.4 <= y0 < y1 <= 0.4
  assert len(set(env.task.instructions)) >= 4 and env.task.max_keyframes >= env.task.num_waypoints
  # No cylinders or meshes: the ray-cast camera cannot draw them.
  kinds = set(model.geom_type.tolist())
  assert not kinds & {int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(mujoco.mjtGeom.mjGEOM_MESH)}


# --- randomisation and success predicates (host data, no physics) ---------------------------------

@pytest.fixture(scope="module")
def resets():
  """First states of the four tasks, BATCH each (one jitted reset per task)."""
  return {t: sim_cache.batched(t)[0](jax.random.split(jax.random.key(3), BATCH)) for t in TASKS}


def _yaw(quat):
  return 2 * np.arctan2(quat[..., 3], quat[..., 0])


@pytest.mark.slow
@pytest.mark.parametrize("task,fixture,xy_low,xy_high,yaw_max", [
    ("close_laptop_lid", "laptop", (0.47, -0.12), (0.57, 0.12), 0.3),
    ("toilet_seat_down", "toilet", (0.48, -0.15), (0.58, 0.15), 0.35),
    ("close_fridge", "fridge", (0.4, -0.1), (0.48, 0.1), 0.3),
    ("sweep_to_dustpan", "dustpan", (0.58, -0.12), (0.64, 0.12), 0.35)])
def test_reset_ranges(resets, task, fixture, xy_low, xy_high, yaw_max):
  env, state = sim_cache.env(task), resets[task]
  b = env.task.body(fixture)
  xy = np.asarray(state.data.xpos[:, b, :2])
  assert (xy >= np.array(xy_low) - 1e-6).all() and (xy <= np.array(xy_high) + 1e-6).all()
  assert len(np.unique(xy.round(4), axis=0)) == BATCH  # each episode its own layout
  yaw = _yaw(np.asarray(state.info["body_quat"][:, b]))
  assert (np.abs(yaw) <= yaw_max + 1e-6).all()
  if task in HINGED:
    module = __import__(type(env.task).__module__, fromlist=["OPEN_RANGE"])
    angle = np.asarray(state.data.qpos[:, env.task.qadr(HINGED[task][0])])
    low, high = module.OPEN_RANGE
    assert (angle >= low - 1e-6).all() and (angle <= high + 1e-6).all()
    assert np.ptp(angle) > 0.3 * (high - low)
  else:
    dirt = np.asarray(state.data.xpos[:, env.task.body("dirt")])
    dist = np.linalg.norm(dirt[:, :2] - xy, axis=1)
    assert (dist >= 0.12 - 1e-5).all() and (dist <= 0.18 + 1e-5).all()
    np.testing.assert_allclose(dirt[:, 2], 0.008, atol=1e-6)
  np.testing.assert_array_equal(state.metrics["success"], 0.0)


@pytest.mark.parametrize("task", sorted(HINGED))
def test_hinged_success_threshold(task):
  env, data = _host(task)
  adr = env.task.qadr(HINGED[task][0])
  for angle, expected in ((0.0, True), (0.09, True), (0.11, False), (1.2, False)):
    data.qpos[adr] = angle
    assert bool(env.task.success(mjx.put_data(env.mj_model, data))) == expected, angle


def test_sweep_success_region():
  """The dirt counts as swept when its centre is over the pan's floor, low and at rest."""
  env, data = _host("sweep_to_dustpan")
  task = env.task
  pan, adr, vadr = task.body("dustpan"), task.qadr("dirt"), task.dofadr("dirt")
  pan_pos, pan_rot = np.array([0.6, 0.05, 0.0]), np.asarray(base.rot_z(0.3))
  cases = (((0.0, 0.0, 0.008), 0.0, True), ((0.04, -0.045, 0.008), 0.0, True),
           ((0.05, 0.0, 0.008), 0.0, False), ((0.0, 0.055, 0.008), 0.0, False),
           ((-0.12, 0.0, 0.008), 0.0, False), ((0.0, 0.0, 0.05), 0.0, False),
           ((0.0, 0.0, 0.008), 0.2, False))
  for local, speed, expected in cases:
    data.qpos[adr:adr + 3] = pan_pos + pan_rot @ np.array(local)
    data.qvel[vadr:vadr + 3] = (speed, 0, 0)
    mujoco.mj_forward(env.mj_model, data)
    # The pan where a layout would have put it (the host model keeps its default pose).
    data.xpos[pan], data.xmat[pan] = pan_pos, pan_rot.reshape(-1)
    assert bool(task.success(mjx.put_data(env.mj_model, data))) == expected, (local, speed)


# --- the scripted experts -------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_keyframe(task):
  first, last = sim_cache.expert_rollout(task, jax.random.key(11), BATCH)
  sim_cache.assert_solved(first, last)
  env = sim_cache.env(task)
  assert int(last.info["phase"].max()) == len(env.task.plan) - 1
  assert len(env.task.plan) == max(env.task.waypoint_phases) + 1
  assert env.task.num_waypoints <= env.task.max_keyframes
