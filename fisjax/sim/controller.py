"""The paper's 7-DoF end-effector action turned into Panda joint targets, inside jit.

Action (docs/design.md): ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``; the translation is in
metres in the world frame, the rotation in radians applied in the world frame
(``R_target = R(droll, dpitch, dyaw) @ R_now``), the gripper absolute (1 open, 0 closed).

Euler convention (everywhere in fisjax): roll, pitch, yaw are extrinsic rotations about the world
x, y, z axes, in that order, so ``R(r, p, y) = Rz(y) @ Ry(p) @ Rx(r)``. The robot state reports
the end-effector orientation relative to the top-down grasp orientation :data:`GRASP_ROT`
(``R_ee = R(rpy) @ GRASP_ROT``): the home pose is ``rpy = 0``, a world-frame action changes
``rpy`` by about itself, and angles stay far from the +-pi wrap in the workspace.

Each control step solves damped least-squares differential IK once on the tool centre point
(``J^T (J J^T + lambda^2 I)^-1 e``, with a null-space pull towards the home posture for the
redundant seventh joint), sets the position servos, and runs :attr:`Controller.substeps` physics
steps. Two drive modes (DESIGN.md section 5):

- ``dense``: one action = one control step towards ``current pose + delta``.
- ``keyframe``: one action = a delta to a keyframe pose, reached over ``move_steps`` control
  steps (position interpolated linearly, orientation by slerp) and then held for ``hold_steps``
  (the paper's RLBench protocol).

``control="joint"`` replaces the IK by direct joint targets (the action is then 7 joint-position
deltas in radians plus the gripper).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from fisjax.sim import panda

#: Top-down grasp orientation: TCP z axis pointing down, fingers opening along the world y axis.
GRASP_ROT = np.diag([1.0, -1.0, -1.0])


# ------------------------------------------------------------------------------------------------
# Rotations (work on [..., 3, 3] matrices and [..., 4] quaternions w, x, y, z).

def euler_to_mat(rpy: jax.Array) -> jax.Array:
  """[..., 3] extrinsic-xyz roll, pitch, yaw (rad) -> [..., 3, 3] ``Rz(yaw) Ry(pitch) Rx(roll)``."""
  r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
  cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
  rows = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
          [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
          [-sp, cp * sr, cp * cr]]
  return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def mat_to_euler(mat: jax.Array) -> jax.Array:
  """[..., 3, 3] rotation -> [..., 3] extrinsic-xyz roll, pitch, yaw (rad), pitch in
  [-pi/2, pi/2]."""
  roll = jnp.arctan2(mat[..., 2, 1], mat[..., 2, 2])
  pitch = jnp.arcsin(jnp.clip(-mat[..., 2, 0], -1.0, 1.0))
  yaw = jnp.arctan2(mat[..., 1, 0], mat[..., 0, 0])
  return jnp.stack([roll, pitch, yaw], axis=-1)


def mat_to_quat(mat: jax.Array) -> jax.Array:
  """[3, 3] rotation -> [4] unit quaternion (w, x, y, z), from its largest well-conditioned form."""
  m = mat
  tr = m[0, 0] + m[1, 1] + m[2, 2]
  candidates = jnp.stack([
      jnp.stack([1 + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
      jnp.stack([m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0],
                 m[0, 2] + m[2, 0]]),
      jnp.stack([m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 - m[0, 0] + m[1, 1] - m[2, 2],
                 m[1, 2] + m[2, 1]]),
      jnp.stack([m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1],
                 1 - m[0, 0] - m[1, 1] + m[2, 2]]),
  ])
  best = jnp.argmax(jnp.diagonal(candidates))
  q = candidates[best]
  q = q / jnp.linalg.norm(q)
  return jnp.where(q[0] < 0, -q, q)


def quat_to_mat(q: jax.Array) -> jax.Array:
  """[4] quaternion (w, x, y, z), not necessarily unit -> [3, 3] rotation."""
  w, x, y, z = q / jnp.linalg.norm(q)
  return jnp.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ])


def quat_slerp(q0: jax.Array, q1: jax.Array, t: jax.Array) -> jax.Array:
  """Spherical interpolation of unit quaternions along the shorter arc; t in [0, 1]."""
  dot = jnp.dot(q0, q1)
  q1 = jnp.where(dot < 0, -q1, q1)
  dot = jnp.clip(jnp.abs(dot), 0.0, 1.0)
  theta = jnp.arccos(dot)
  small = theta < 1e-4
  sin_theta = jnp.where(small, 1.0, jnp.sin(theta))
  w0 = jnp.where(small, 1 - t, jnp.sin((1 - t) * theta) / sin_theta)
  w1 = jnp.where(small, t, jnp.sin(t * theta) / sin_theta)
  q = w0 * q0 + w1 * q1
  return q / jnp.linalg.norm(q)


def rotation_error(rot_target: jax.Array, rot: jax.Array) -> jax.Array:
  """World-frame rotation vector [3] (rad) taking ``rot`` to ``rot_target`` (log of R_t R^T)."""
  q = mat_to_quat(rot_target @ rot.T)
  v = q[1:]
  s = jnp.linalg.norm(v)
  angle = 2 * jnp.arctan2(s, q[0])
  return jnp.where(s > 1e-9, v * (angle / jnp.where(s > 1e-9, s, 1.0)), 2 * v)


def rotvec_to_mat(v: jax.Array) -> jax.Array:
  """[3] rotation vector (axis * angle, rad) -> [3, 3] rotation (Rodrigues)."""
  angle = jnp.linalg.norm(v)
  safe = jnp.where(angle > 1e-9, angle, 1.0)
  k = v / safe
  kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
  rot = jnp.eye(3) + jnp.sin(angle) * kx + (1 - jnp.cos(angle)) * kx @ kx
  return jnp.where(angle > 1e-9, rot, jnp.eye(3))


# ------------------------------------------------------------------------------------------------
# The controller.

@dataclasses.dataclass(frozen=True)
class Controller:
  """Differential-IK (or joint) position control of the Panda in an MJX scene.

  Built once from the host ``mujoco.MjModel`` of a scene from :func:`panda.build_scene`; its
  methods are pure functions of ``(mjx.Model, mjx.Data, ...)`` that jit and vmap.

  Attributes:
    substeps: physics steps per control step (control period = substeps * timestep).
    move_steps: keyframe mode: control steps spent moving to the keyframe.
    hold_steps: keyframe mode: control steps holding the keyframe after the move.
    damping: lambda of the damped least squares (m, rad).
    rot_weight: metres per radian of orientation error in the IK error vector.
    null_gain: fraction of the distance to the home posture pulled back per control step, in
      the null space of the TCP Jacobian.
    max_joint_step: largest change of a joint target per control step (rad).
  """
  tcp_site: int
  hand_body: int
  arm_qadr: tuple[int, ...]
  arm_dofadr: tuple[int, ...]
  finger_qadr: tuple[int, ...]
  #: Bodies from the arm's root to ``hand_body`` (world excluded), and each one's hinge joint id
  #: (-1: welded to its parent): the serial chain :meth:`tcp_kinematics` composes.
  chain_bodies: tuple[int, ...] = ()
  chain_joints: tuple[int, ...] = ()
  substeps: int = 5
  move_steps: int = 12
  hold_steps: int = 4
  damping: float = 0.02
  rot_weight: float = 0.3
  null_gain: float = 0.05
  max_joint_step: float = 0.3

  @classmethod
  def from_model(cls, mj_model: mujoco.MjModel, **options) -> Controller:
    qpos = lambda name: int(mj_model.jnt_qposadr[mj_model.joint(name).id])
    dof = lambda name: int(mj_model.jnt_dofadr[mj_model.joint(name).id])
    hand = mj_model.body("hand").id
    bodies, body = [], hand
    while body != 0:
      bodies.insert(0, body)
      body = int(mj_model.body_parentid[body])
    joints = []
    for body in bodies:
      own = [j for j in range(mj_model.njnt) if mj_model.jnt_bodyid[j] == body]
      if len(own) > 1 or any(mj_model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in own):
        raise ValueError(f"the arm's body {mj_model.body(body).name!r} must have at most one "
                         f"hinge joint, got joints {[mj_model.joint(j).name for j in own]}")
      joints.append(own[0] if own else -1)
    names = [mj_model.joint(j).name for j in joints if j >= 0]
    if names != list(panda.ARM_JOINTS):
      raise ValueError(f"the chain from the world to the hand must hold the arm joints "
                       f"{panda.ARM_JOINTS} in order, got {names}")
    return cls(tcp_site=mj_model.site("tcp").id, hand_body=hand,
               arm_qadr=tuple(qpos(n) for n in panda.ARM_JOINTS),
               arm_dofadr=tuple(dof(n) for n in panda.ARM_JOINTS),
               finger_qadr=tuple(qpos(n) for n in panda.FINGER_JOINTS),
               chain_bodies=tuple(bodies), chain_joints=tuple(joints), **options)

  @property
  def steps_per_keyframe(self) -> int:
    """Control steps one keyframe action takes."""
    return self.move_steps + self.hold_steps

  # --- reading the robot ------------------------------------------------------------------------

  def ee_pose(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """TCP position [3] (m, world) and rotation [3, 3] (world from TCP)."""
    return data.site_xpos[self.tcp_site], data.site_xmat[self.tcp_site]

  def arm_qpos(self, data: mjx.Data) -> jax.Array:
    """[7] arm joint positions (rad)."""
    return data.qpos[jnp.array(self.arm_qadr)]

  def gripper_opening(self, data: mjx.Data) -> jax.Array:
    """Finger gap as a fraction of the widest opening, in [0, 1] (1 fully open)."""
    gap = data.qpos[self.finger_qadr[0]] + data.qpos[self.finger_qadr[1]]
    return jnp.clip(gap / panda.MAX_OPENING, 0.0, 1.0)

  def robot_state(self, data: mjx.Data) -> jax.Array:
    """[7] float32: TCP xyz (m, world), roll/pitch/yaw relative to :data:`GRASP_ROT` (rad),
    gripper opening in [0, 1]."""
    pos, rot = self.ee_pose(data)
    rpy = mat_to_euler(rot @ GRASP_ROT.T)
    return jnp.concatenate([pos, rpy, self.gripper_opening(data)[None]]).astype(jnp.float32)

  def joint_pos(self, data: mjx.Data) -> jax.Array:
    """[9] float32: the seven arm joints (rad) and the two finger slides (m)."""
    idx = jnp.array(self.arm_qadr + self.finger_qadr)
    return data.qpos[idx].astype(jnp.float32)

  # --- IK ---------------------------------------------------------------------------------------

  def tcp_kinematics(self, model: mjx.Model, q: jax.Array):
    """The TCP's pose and the arm joints' world axes at arm joint angles ``q`` [7] (rad).

    Composes the serial chain world -> link0 -> ... -> hand as MuJoCo's forward kinematics does
    (each body's offset from its parent, then its hinge's rotation about the joint axis through
    the joint's anchor), and nothing else of the scene: all the IK needs of ``mjx.kinematics``
    and ``mjx.jac``, at a fraction of their compile time (they walk every body of the scene;
    tests/test_sim_robot.py checks this against them).

    Returns:
      ``(pos [3] m, rot [3, 3], anchors [7, 3] m, axes [7, 3])``: the TCP site's world position
      and rotation, and each arm joint's world anchor and unit axis.
    """
    pos, rot = jnp.zeros(3, q.dtype), jnp.eye(3, dtype=q.dtype)
    anchors, axes = [], []
    for body, joint in zip(self.chain_bodies, self.chain_joints):
      pos = pos + rot @ model.body_pos[body]
      rot = rot @ quat_to_mat(model.body_quat[body])
      if joint >= 0:
        i = len(axes)
        anchor = pos + rot @ model.jnt_pos[joint]
        axis = model.jnt_axis[joint]  # unit, in the body's frame
        rot = rot @ rotvec_to_mat(axis * (q[i] - model.qpos0[self.arm_qadr[i]]))
        pos = anchor - rot @ model.jnt_pos[joint]
        anchors.append(anchor)
        axes.append(rot @ axis)
    site = self.tcp_site
    return (pos + rot @ model.site_pos[site], rot @ quat_to_mat(model.site_quat[site]),
            jnp.stack(anchors), jnp.stack(axes))

  def ik(self, model: mjx.Model, data: mjx.Data, pos_target: jax.Array,
         rot_target: jax.Array) -> jax.Array:
    """Arm joint targets [7] (rad): one damped-least-squares step towards the TCP pose target.

    The step starts from the servos' current targets (``data.ctrl``), not from the measured
    joints: the IK then integrates along the commanded path, and the servos' lag does not turn
    into a steady-state error of the pose. The TCP pose and the Jacobian are evaluated at those
    targets (:meth:`tcp_kinematics`).
    """
    q = data.ctrl[:7]
    pos, rot, anchors, axes = self.tcp_kinematics(model, q)
    err = jnp.concatenate([pos_target - pos,
                           self.rot_weight * rotation_error(rot_target, rot)])
    # A hinge moves the TCP by axis x (tcp - anchor) per radian and turns it about its axis.
    jac = jnp.concatenate([jnp.cross(axes, pos - anchors).T, self.rot_weight * axes.T])  # [6, 7]
    jjt = jac @ jac.T + self.damping ** 2 * jnp.eye(6)
    pinv = jac.T @ jnp.linalg.inv(jjt)  # [7, 6]
    null = (jnp.eye(7) - pinv @ jac) @ (self.null_gain * (jnp.asarray(panda.HOME_QPOS) - q))
    dq = jnp.clip(pinv @ err + null, -self.max_joint_step, self.max_joint_step)
    return jnp.clip(q + dq, panda.Q_MIN, panda.Q_MAX)

  # --- stepping ---------------------------------------------------------------------------------

  def _physics(self, model: mjx.Model, data: mjx.Data, q_target: jax.Array,
               grip: jax.Array) -> mjx.Data:
    ctrl = jnp.concatenate([q_target, (grip * panda.MAX_OPENING / 2)[None]])
    data = data.replace(ctrl=ctrl.astype(data.ctrl.dtype))
    return jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(model, d), data)

  def pose_step(self, model: mjx.Model, data: mjx.Data, pos_target: jax.Array,
                rot_target: jax.Array, grip: jax.Array) -> mjx.Data:
    """One control step: IK towards the pose, then ``substeps`` physics steps."""
    return self._physics(model, data, self.ik(model, data, pos_target, rot_target), grip)

  def joint_step(self, model: mjx.Model, data: mjx.Data, q_target: jax.Array,
                 grip: jax.Array) -> mjx.Data:
    """One control step with direct arm joint targets [7] (rad)."""
    return self._physics(model, data, jnp.clip(q_target, panda.Q_MIN, panda.Q_MAX), grip)

  def move_to_pose(self, model: mjx.Model, data: mjx.Data, pos_target: jax.Array,
                   rot_target: jax.Array, grip: jax.Array) -> mjx.Data:
    """A keyframe: ``move_steps`` control steps along the line / slerp from the current pose,
    then ``hold_steps`` at the target."""
    body = self._keyframe_body(model, data, pos_target, rot_target, grip)
    return jax.lax.fori_loop(0, self.steps_per_keyframe, body, data)

  def move_to_pose_frames(self, model: mjx.Model, data: mjx.Data, pos_target: jax.Array,
                          rot_target: jax.Array, grip: jax.Array,
                          num_frames: int) -> tuple[mjx.Data, mjx.Data]:
    """:meth:`move_to_pose`, also returning ``num_frames`` snapshots along the way (for videos).

    Returns:
      The final data (the same as :meth:`move_to_pose`'s) and a stacked ``mjx.Data``
      [num_frames, ...]: the state after control steps ``ceil(i * S / num_frames)``,
      ``i = 1 .. num_frames`` of the keyframe's ``S`` (the last one is the final state).
    """
    if int(num_frames) != num_frames or not 1 <= num_frames <= self.steps_per_keyframe:
      raise ValueError(f"num_frames must be an integer in 1..{self.steps_per_keyframe}, got "
                       f"{num_frames!r}")
    body = self._keyframe_body(model, data, pos_target, rot_target, grip)
    ends = np.array([-(-i * self.steps_per_keyframe // num_frames)
                     for i in range(num_frames + 1)], np.int32)

    def segment(d, bounds):  # one copy of the physics in the program (traced loop bounds)
      d = jax.lax.fori_loop(bounds[0], bounds[1], body, d)
      return d, d

    return jax.lax.scan(segment, data, jnp.stack([ends[:-1], ends[1:]], axis=1))

  def _keyframe_body(self, model, data, pos_target, rot_target, grip):
    """The control step ``k`` of a keyframe from ``data``'s pose: a ``fori_loop`` body."""
    pos0, rot0 = self.ee_pose(data)
    q0, q1 = mat_to_quat(rot0), mat_to_quat(rot_target)

    def body(k, d):
      t = jnp.minimum((k + 1) / self.move_steps, 1.0)
      return self.pose_step(model, d, pos0 + t * (pos_target - pos0),
                            quat_to_mat(quat_slerp(q0, q1, t)), grip)

    return body

  def move_to_joints(self, model: mjx.Model, data: mjx.Data, q_target: jax.Array,
                     grip: jax.Array) -> mjx.Data:
    """A joint-space keyframe: linear interpolation over ``move_steps``, then a hold."""
    q0 = self.arm_qpos(data)

    def body(k, d):
      t = jnp.minimum((k + 1) / self.move_steps, 1.0)
      return self.joint_step(model, d, q0 + t * (q_target - q0), grip)

    return jax.lax.fori_loop(0, self.steps_per_keyframe, body, data)
