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
from mujoco import mjx
import numpy as np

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
  """[..., 3, 3] rotation -> [..., 3] extrinsic-xyz roll, pitch, yaw (rad); pitch in [-pi/2, pi/2]."""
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
    return cls(tcp_site=mj_model.site("tcp").id, hand_body=mj_model.body("hand").id,
               arm_qadr=tuple(qpos(n) for n in panda.ARM_JOINTS),
               arm_dofadr=tuple(dof(n) for n in panda.ARM_JOINTS),
               finger_qadr=tuple(qpos(n) for n in panda.FINGER_JOINTS), **options)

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

  def ik(self, model: mjx.Model, data: mjx.Data, pos_target: jax.Array,
         rot_target: jax.Array) -> jax.Array:
    """Arm joint targets [7] (rad): one damped-least-squares step towards the TCP pose target.

    The step starts from the servos' current targets (``data.ctrl``), not from the measured
    joints: the IK then integrates along the commanded path, and the servos' lag does not turn
    into a steady-state error of the pose. Kinematics and the Jacobian are MJX's, evaluated at
    those targets.
    """
    q = data.ctrl[:7]
    virtual = data.replace(qpos=data.qpos.at[jnp.array(self.arm_qadr)].set(q))
    virtual = mjx.com_pos(model, mjx.kinematics(model, virtual))
    pos, rot = self.ee_pose(virtual)
    err = jnp.concatenate([pos_target - pos,
                           self.rot_weight * rotation_error(rot_target, rot)])
    jacp, jacr = mjx.jac(model, virtual, pos, self.hand_body)
    dofs = jnp.array(self.arm_dofadr)
    jac = jnp.concatenate([jacp[dofs].T, self.rot_weight * jacr[dofs].T])  # [6, 7]
    jjt = jac @ jac.T + self.damping ** 2 * jnp.eye(6)
    pinv = jac.T @ jnp.linalg.inv(jjt)  # [7, 6]
    null = (jnp.eye(7) - pinv @ jac) @ (self.null_gain * (jnp.asarray(panda.HOME_QPOS) - q))
    dq = jnp.clip(pinv @ err + null, -self.max_joint_step, self.max_joint_step)
    return jnp.clip(q + dq, panda.Q_MIN, panda.Q_MAX)

  # --- stepping ---------------------------------------------------------------------------------

  def _ctrl(self, q_target: jax.Array, grip: jax.Array, dtype) -> jax.Array:
    """[8] actuator targets: the arm joints (rad), then the finger slide (m) for ``grip``."""
    return jnp.concatenate([q_target, (grip * panda.MAX_OPENING / 2)[None]]).astype(dtype)

  def _physics(self, model: mjx.Model, data: mjx.Data, q_target: jax.Array,
               grip: jax.Array) -> mjx.Data:
    data = data.replace(ctrl=self._ctrl(q_target, grip, data.ctrl.dtype))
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
    targets = self._pose_targets(model, data, pos_target, rot_target)
    return self._keyframe(model, data, targets, grip, 0, self.steps_per_keyframe)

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
    targets = self._pose_targets(model, data, pos_target, rot_target)
    ends = np.array([-(-i * self.steps_per_keyframe // num_frames)
                     for i in range(num_frames + 1)], np.int32)

    def segment(d, bounds):  # one copy of the physics in the program (traced loop bounds)
      d = self._keyframe(model, d, targets, grip, bounds[0], bounds[1])
      return d, d

    return jax.lax.scan(segment, data, jnp.stack([ends[:-1], ends[1:]], axis=1))

  def _pose_targets(self, model, data, pos_target, rot_target):
    """``(k, d) -> q_target [7]``: the IK of control step ``k`` of a keyframe from ``data``'s
    pose (the line / slerp to the target pose, reached at ``move_steps``)."""
    pos0, rot0 = self.ee_pose(data)
    q0, q1 = mat_to_quat(rot0), mat_to_quat(rot_target)

    def q_target(k, d):
      t = jnp.minimum((k + 1) / self.move_steps, 1.0)
      return self.ik(model, d, pos0 + t * (pos_target - pos0), quat_to_mat(quat_slerp(q0, q1, t)))

    return q_target

  def _keyframe(self, model: mjx.Model, data: mjx.Data, q_target, grip: jax.Array,
                first, last) -> mjx.Data:
    """Control steps ``first .. last - 1`` of a keyframe: at each, ``ctrl`` is set from
    ``q_target(k, data)`` and ``substeps`` physics steps run.

    One loop over the physics steps, with the control update under a ``lax.cond`` on the loop
    index, rather than a loop of control steps around a loop of physics steps: the same
    operations in the same order, and the program compiles faster (water_plants' batched
    keyframe: 25.5 s instead of 33.2 s; docs/benchmarks.md). The index is not batched under
    ``vmap``, so the ``cond`` stays a branch and the IK runs once per control step.
    """
    def body(i, d):
      k, sub = i // self.substeps, i % self.substeps
      d = jax.lax.cond(
          sub == 0,
          lambda d: d.replace(ctrl=self._ctrl(q_target(k, d), grip, d.ctrl.dtype)),
          lambda d: d, d)
      return mjx.step(model, d)

    return jax.lax.fori_loop(first * self.substeps, last * self.substeps, body, data)

  def move_to_joints(self, model: mjx.Model, data: mjx.Data, q_target: jax.Array,
                     grip: jax.Array) -> mjx.Data:
    """A joint-space keyframe: linear interpolation over ``move_steps``, then a hold."""
    q0 = self.arm_qpos(data)

    def target(k, d):
      t = jnp.minimum((k + 1) / self.move_steps, 1.0)
      return jnp.clip(q0 + t * (q_target - q0), panda.Q_MIN, panda.Q_MAX)

    return self._keyframe(model, data, target, grip, 0, self.steps_per_keyframe)
