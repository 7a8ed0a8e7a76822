"""The Panda model (kinematics against Franka's DH table, limits, gripper), rotation helpers
(against scipy) and the IK controller (reaches target poses in simulation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import sim_cache
from mujoco import mjx
from scipy.spatial.transform import Rotation, Slerp

from fisjax.sim import controller as C
from fisjax.sim import panda

# ------------------------------------------------------------------------------------------------
# Kinematics against an independent float64 product of Franka's modified DH transforms.

def _rot_x(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
  t = np.eye(4)
  t[:3, 3] = x, y, z
  return t


def _franka_tcp(q):
  """World-from-TCP [4, 4]: Franka's DH table (Craig), the -45 degree hand, 0.1034 m TCP."""
  table = [(0, 0.333, 0), (0, 0, -np.pi / 2), (0, 0.316, np.pi / 2), (0.0825, 0, np.pi / 2),
           (-0.0825, 0.384, -np.pi / 2), (0, 0, np.pi / 2), (0.088, 0, np.pi / 2)]
  t = np.eye(4)
  for (a, d, alpha), theta in zip(table, q):
    t = t @ _rot_x(alpha) @ _trans(a, 0, 0) @ _rot_z(theta) @ _trans(0, 0, d)
  return t @ _trans(0, 0, 0.107) @ _rot_z(-np.pi / 4) @ _trans(0, 0, 0.1034)


@pytest.fixture(scope="module")
def robot_model():
  return mujoco.MjModel.from_xml_string(panda.build_scene())


def test_forward_kinematics_matches_franka_dh(robot_model):
  m = robot_model
  mx = mjx.put_model(m)
  kinematics = jax.jit(mjx.kinematics)
  tcp = m.site("tcp").id
  rng = np.random.default_rng(0)
  configs = [np.zeros(7), panda.HOME_QPOS] + [
      rng.uniform(panda.Q_MIN, panda.Q_MAX) for _ in range(4)]
  for q in configs:
    d = mjx.make_data(m)
    d = kinematics(mx, d.replace(qpos=d.qpos.at[:7].set(q)))
    want = _franka_tcp(q)
    np.testing.assert_allclose(d.site_xpos[tcp], want[:3, 3], atol=2e-5)
    np.testing.assert_allclose(np.asarray(d.site_xmat[tcp]), want[:3, :3], atol=2e-5)
  # Closed form at q = 0: the flange sits at x = a4 + a5 + a7 = 0.088, z = d1 + d3 + d5 - 0.107,
  # pointing down, and the TCP is 0.1034 m further down.
  np.testing.assert_allclose(_franka_tcp(np.zeros(7))[:3, 3], [0.088, 0, 0.926 - 0.1034],
                             atol=1e-12)


def test_chain_kinematics_of_the_ik_match_the_dh_table_and_mjx_jacobian(robot_model):
  """The IK's own chain kinematics (``Controller.tcp_kinematics``) give Franka's DH pose, and
  its Jacobian columns (axis x (tcp - anchor), axis) equal ``mjx.jac`` on the full scene."""
  m = robot_model
  mx = mjx.put_model(m)
  ctl = C.Controller.from_model(m)
  assert [m.body(b).name for b in ctl.chain_bodies][-1] == "hand"
  chain = jax.jit(lambda q: ctl.tcp_kinematics(mx, q))

  @jax.jit
  def reference(q):  # MJX's kinematics of the whole scene, and its Jacobian of the TCP point
    d = mjx.make_data(mx)
    d = mjx.com_pos(mx, mjx.kinematics(mx, d.replace(qpos=d.qpos.at[:7].set(q))))
    jacp, jacr = mjx.jac(mx, d, d.site_xpos[ctl.tcp_site], ctl.hand_body)
    return d.site_xpos[ctl.tcp_site], d.site_xmat[ctl.tcp_site], jacp[:7].T, jacr[:7].T

  rng = np.random.default_rng(1)
  for q in [np.zeros(7), panda.HOME_QPOS] + [rng.uniform(panda.Q_MIN, panda.Q_MAX)
                                              for _ in range(4)]:
    q = jnp.asarray(q, jnp.float32)
    pos, rot, anchors, axes = chain(q)
    want = _franka_tcp(np.asarray(q, np.float64))
    np.testing.assert_allclose(pos, want[:3, 3], atol=2e-5)
    np.testing.assert_allclose(rot, want[:3, :3], atol=2e-5)
    ref_pos, ref_rot, jacp, jacr = reference(q)
    np.testing.assert_allclose(pos, ref_pos, atol=1e-5)
    np.testing.assert_allclose(rot, ref_rot, atol=1e-5)
    np.testing.assert_allclose(np.cross(axes, pos - anchors).T, jacp, atol=1e-5)
    np.testing.assert_allclose(axes.T, jacr, atol=1e-5)


def test_joint_and_actuator_limits_are_the_datasheets(robot_model):
  m = robot_model
  q_max = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
  q_min = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
  arm = [m.joint(f"joint{i}").id for i in range(1, 8)]
  np.testing.assert_allclose(m.jnt_range[arm], np.stack([q_min, q_max], 1))
  torque = [87, 87, 87, 87, 12, 12, 12]
  np.testing.assert_allclose(m.actuator_forcerange[:7, 1], torque)
  np.testing.assert_allclose(m.actuator_forcerange[:7, 0], -np.array(torque))
  # Link masses of Franka's published model, link1..link7.
  masses = [m.body_mass[m.body(f"link{i}").id] for i in range(1, 8)]
  np.testing.assert_allclose(masses, [4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74], atol=0.01)


def test_only_gripper_and_objects_collide(robot_model):
  from mujoco.mjx._src import collision_driver
  m = robot_model
  names = {(m.geom(a).name, m.geom(b).name) for a, b, _ in collision_driver.geom_pairs(m)}
  # The arm links never collide (no self-collision); the hand and fingers touch the table.
  assert names == {("table", "palm"), ("table", "finger_left_pad"), ("table", "finger_right_pad")}


def test_gripper_opens_to_8cm_and_closes_with_coupled_fingers(robot_model):
  m = robot_model
  d = mujoco.MjData(m)
  d.qpos[:7] = d.ctrl[:7] = panda.HOME_QPOS
  left, right = (m.jnt_qposadr[m.joint(j).id] for j in panda.FINGER_JOINTS)
  for command, gap in ((1.0, 0.08), (0.0, 0.0), (0.5, 0.04)):
    d.ctrl[7] = command * panda.MAX_OPENING / 2
    for _ in range(250):  # 1 s
      mujoco.mj_step(m, d)
    assert d.qpos[left] + d.qpos[right] == pytest.approx(gap, abs=1.5e-3)
    assert d.qpos[left] == pytest.approx(d.qpos[right], abs=1e-3)


# ------------------------------------------------------------------------------------------------
# Rotation helpers against scipy.

@pytest.fixture(scope="module")
def rotations():
  rng = np.random.default_rng(1)
  rpy = rng.uniform([-np.pi, -np.pi / 2 + 0.05, -np.pi], [np.pi, np.pi / 2 - 0.05, np.pi], (16, 3))
  return rpy, Rotation.from_euler("xyz", rpy)  # lower case: extrinsic x, y, z


def test_euler_convention_is_extrinsic_xyz(rotations):
  rpy, rot = rotations
  np.testing.assert_allclose(C.euler_to_mat(jnp.asarray(rpy)), rot.as_matrix(), atol=1e-5)
  np.testing.assert_allclose(C.mat_to_euler(jnp.asarray(rot.as_matrix(), jnp.float32)), rpy,
                             atol=2e-4)


def test_quaternions_slerp_and_rotation_vectors(rotations):
  _, rot = rotations
  mats = jnp.asarray(rot.as_matrix(), jnp.float32)
  quat = jax.vmap(C.mat_to_quat)(mats)
  want = rot.as_quat()[:, [3, 0, 1, 2]]  # scipy is scalar-last
  want *= np.sign(want[:, :1])
  np.testing.assert_allclose(quat, want, atol=1e-5)
  np.testing.assert_allclose(jax.vmap(C.quat_to_mat)(quat), rot.as_matrix(), atol=1e-5)
  for i in range(0, 16, 2):
    pair = rot[i:i + 2]
    for t in (0.0, 0.3, 1.0):
      got = C.quat_to_mat(C.quat_slerp(quat[i], quat[i + 1], t))
      np.testing.assert_allclose(got, Slerp([0, 1], pair)([t]).as_matrix()[0], atol=1e-4)
    # rotation_error(R_t, R) is the world-frame rotation vector of R_t R^T.
    delta = pair[1] * pair[0].inv()
    np.testing.assert_allclose(C.rotation_error(mats[i + 1], mats[i]), delta.as_rotvec(),
                               atol=2e-4)
    np.testing.assert_allclose(C.rotvec_to_mat(jnp.asarray(delta.as_rotvec(), jnp.float32)),
                               delta.as_matrix(), atol=1e-5)


# ------------------------------------------------------------------------------------------------
# IK in simulation.

@pytest.mark.slow
def test_keyframe_ik_reaches_target_poses():
  """One keyframe action per target; the TCP ends within 5 mm and 3 degrees of it."""
  env = sim_cache.env("close_box")
  reset, step, _ = sim_cache.batched("close_box")
  state = reset(jax.random.split(jax.random.key(0), 4))
  # Targets clear of the box (the lid is the only thing the gripper could touch), each one keyframe
  # away from home: the servos move a saturated shoulder joint at ~1.1 rad/s (panda._DAMPING), so
  # a move needing ~1.2 rad of it, e.g. to (0.6, -0.32, 0.3) turned by 0.8 rad, is not finished
  # within one keyframe's 0.7 s (it ends 8 cm short).
  targets = np.array([[0.35, 0.2, 0.15], [0.55, -0.22, 0.25], [0.3, -0.2, 0.45], [0.5, 0.25, 0.2]])
  target_rpy = np.array([[0.2, -0.1, 0.5], [0.0, 0.2, -0.5], [-0.25, 0.0, 0.0], [0.1, 0.2, 0.8]])
  pos, rot = jax.vmap(env.controller.ee_pose)(state.data)
  rot_target = Rotation.from_euler("xyz", target_rpy).as_matrix() @ C.GRASP_ROT
  delta = Rotation.from_matrix(rot_target) * Rotation.from_matrix(np.asarray(rot)).inv()
  action = np.concatenate([targets - pos, delta.as_euler("xyz"), np.ones((4, 1))], axis=1)
  state = step(state, jnp.asarray(action, jnp.float32))
  pos, rot = jax.vmap(env.controller.ee_pose)(state.data)
  np.testing.assert_array_less(np.linalg.norm(pos - targets, axis=1), 0.005)
  rot_now = Rotation.from_matrix(np.asarray(rot))
  angle = (Rotation.from_matrix(rot_target) * rot_now.inv()).magnitude()
  np.testing.assert_array_less(np.rad2deg(angle), 3.0)
  # The state reports the orientation relative to the top-down grasp frame.
  np.testing.assert_allclose(state.obs["state"][:, 3:6], target_rpy, atol=0.05)


@pytest.mark.slow
def test_joint_control_keyframe_reaches_joint_targets():
  env = sim_cache.env("close_box", "keyframe", "joint")
  state = jax.jit(env.reset)(jax.random.key(0))
  delta = jnp.array([0.3, -0.2, 0.2, 0.25, -0.3, 0.2, -0.4, 0.0])  # last: gripper closed
  after = jax.jit(env.step)(state, delta)
  np.testing.assert_allclose(after.obs["joint_pos"][:7], state.obs["joint_pos"][:7] + delta[:7],
                             atol=0.01)
  assert after.obs["state"][6] < 0.05  # the gripper closed
  with pytest.raises(ValueError, match=r"shape \(8,\)"):
    env.step(state, jnp.zeros(7))
