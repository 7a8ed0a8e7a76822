"""The pattern every task follows, and small pose helpers tasks share.

A task is one small file with one :class:`Task` subclass that declares:

- ``name``, ``instructions`` (several phrasings; reset picks one), ``plan`` (sub-task phrases, one
  per expert phase) and ``max_keyframes`` (the episode horizon in keyframe decisions; dense mode
  allows ``max_keyframes * steps_per_keyframe`` control steps).
- ``objects``: its MJCF bodies, built from primitives, hinges and slides, with the collision
  classes of :mod:`fisjax.sim.panda` (``WORLD``, ``OBJECT``, ``ARTICULATED``, ``VISUAL``). Free
  objects have a free joint; fixtures (a box, a base, a fridge) are plain bodies without a joint
  of their own, which ``randomise`` places per episode through the :class:`Layout` (their parts
  may have hinges and slides). Do not use mocap bodies for fixtures with moving parts: MJX poses
  the children of a mocap body from the model, not from ``mocap_pos``.
- ``recolourable`` (geom names whose colour the ``colours`` switch may change) and
  ``distractor_regions`` (table rectangles where distractor objects may appear).
- ``randomise(data, layout, rng)``: the initial state (documented ranges): free objects and
  joint angles into ``mjx.Data``, fixture poses into the :class:`Layout`.
- ``success(data)``: a jittable predicate on ``mjx.Data``.
- ``waypoints(data)``: the scripted expert's keyframes from the current state, and
  ``waypoint_phases`` (the plan phase of each). The environment turns them into actions.

``__init__`` receives the compiled host ``mujoco.MjModel`` and looks up ids once (use
:meth:`Task.body`, :meth:`Task.qadr`, :meth:`Task.geom`); every other method is a pure function
of JAX arrays that jits and vmaps.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from fisjax.sim.controller import GRASP_ROT


class Layout(NamedTuple):
  """Per-episode poses of the bodies (relative to their parents): the model's ``body_pos``
  [nbody, 3] and ``body_quat`` [nbody, 4] (w, x, y, z), with the fixtures moved. The environment
  keeps it in ``State.info`` and steps each episode with its own."""
  body_pos: jax.Array
  body_quat: jax.Array

  def place(self, body: int, pos: jax.Array, yaw: jax.Array = 0.0) -> Layout:
    """This layout with ``body`` at ``pos`` [3] (m), turned by ``yaw`` (rad) about z."""
    return Layout(self.body_pos.at[body].set(pos), self.body_quat.at[body].set(yaw_quat(yaw)))


class Waypoints(NamedTuple):
  """The expert's keyframes, ``K = len(Task.waypoint_phases)``.

  Attributes:
    pos: [K, 3] TCP positions (m, world).
    rot: [K, 3, 3] TCP rotations (world from TCP).
    grip: [K] gripper command (1 open, 0 closed).
  """
  pos: jax.Array
  rot: jax.Array
  grip: jax.Array


class Task:
  """Base class of the ten tasks; see the module docstring for what a subclass declares."""

  name: ClassVar[str] = ""
  instructions: ClassVar[tuple[str, ...]] = ()
  plan: ClassVar[tuple[str, ...]] = ()
  #: Plan phase (an index into ``plan``) of each expert waypoint.
  waypoint_phases: ClassVar[tuple[int, ...]] = ()
  #: Episode horizon in keyframe decisions.
  max_keyframes: ClassVar[int] = 10
  #: MJCF of the task's bodies (inside ``<worldbody>``) and of its top-level extras.
  objects: ClassVar[str] = ""
  extra: ClassVar[str] = ""
  #: Geoms whose colour the ``colours`` domain switch may randomise.
  recolourable: ClassVar[tuple[str, ...]] = ()
  #: Table rectangles ``((x_min, y_min), (x_max, y_max))`` (m, world) for distractors.
  distractor_regions: ClassVar[tuple[tuple[tuple[float, float], tuple[float, float]], ...]] = ()

  def __init__(self, mj_model: mujoco.MjModel):
    self.mj_model = mj_model

  # --- ids, looked up once on the host ----------------------------------------------------------

  def body(self, name: str) -> int:
    return int(self.mj_model.body(name).id)

  def geom(self, name: str) -> int:
    return int(self.mj_model.geom(name).id)

  def qadr(self, joint: str) -> int:
    """qpos address of a joint (the first of seven for a free joint)."""
    return int(self.mj_model.jnt_qposadr[self.mj_model.joint(joint).id])

  def dofadr(self, joint: str) -> int:
    return int(self.mj_model.jnt_dofadr[self.mj_model.joint(joint).id])

  # --- what each task implements ----------------------------------------------------------------

  def randomise(self, data: mjx.Data, layout: Layout,
                rng: jax.Array) -> tuple[mjx.Data, Layout]:
    """A random initial state: free objects and joints in ``data``, fixtures in ``layout``."""
    raise NotImplementedError

  def success(self, data: mjx.Data) -> jax.Array:
    """bool scalar: the task is done."""
    raise NotImplementedError

  def waypoints(self, data: mjx.Data) -> Waypoints:
    """The expert's keyframes, computed from the current state."""
    raise NotImplementedError

  @property
  def num_waypoints(self) -> int:
    return len(self.waypoint_phases)


# ------------------------------------------------------------------------------------------------
# Helpers for tasks.

def uniform(rng: jax.Array, low, high) -> jax.Array:
  """Uniform sample of the shape of ``low`` in ``[low, high)``."""
  low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
  return jax.random.uniform(rng, low.shape, minval=low, maxval=high)


def place_hinged(data: mjx.Data, layout: Layout, rng: jax.Array, body: int, hinge_qadr: int,
                 xy_low, xy_high, max_yaw: float, open_range) -> tuple[mjx.Data, Layout]:
  """The randomisation of the hinged tasks: ``body`` on the table (z = 0) at a uniform xy in
  ``[xy_low, xy_high]`` (m) and yaw in ``[-max_yaw, max_yaw]`` (rad), its hinge (qpos address
  ``hinge_qadr``) open by a uniform angle in ``open_range`` (rad). Returns ``(data, layout)``."""
  k_pos, k_yaw, k_open = jax.random.split(rng, 3)
  xy = uniform(k_pos, xy_low, xy_high)
  layout = layout.place(body, jnp.array([xy[0], xy[1], 0.0]), uniform(k_yaw, -max_yaw, max_yaw))
  return data.replace(qpos=data.qpos.at[hinge_qadr].set(uniform(k_open, *open_range))), layout


def yaw_quat(yaw: jax.Array) -> jax.Array:
  """[4] quaternion (w, x, y, z) of a rotation by ``yaw`` about the world z axis."""
  yaw = jnp.asarray(yaw, jnp.float32)
  return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def rot_z(yaw: jax.Array) -> jax.Array:
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(rot: jax.Array) -> jax.Array:
  """Heading (rad) of a rotation's x axis in the world xy plane."""
  return jnp.arctan2(rot[1, 0], rot[0, 0])


def wrap_half_pi(angle: jax.Array) -> jax.Array:
  """Angle modulo pi into [-pi/2, pi/2): for objects (and grippers) symmetric under a half turn."""
  return (angle + jnp.pi / 2) % jnp.pi - jnp.pi / 2


def top_down(yaw: jax.Array) -> jax.Array:
  """TCP rotation pointing straight down, turned by ``yaw`` about the world z axis."""
  return rot_z(yaw) @ jnp.asarray(GRASP_ROT, jnp.float32)


def set_free_pose(data: mjx.Data, qadr: int, pos: jax.Array, quat: jax.Array) -> mjx.Data:
  """Sets a free joint's position [3] and quaternion [4] (w, x, y, z)."""
  qpos = data.qpos.at[qadr:qadr + 3].set(pos).at[qadr + 3:qadr + 7].set(quat)
  return data.replace(qpos=qpos)


def stack_waypoints(*points: tuple[jax.Array, jax.Array, float]) -> Waypoints:
  """Waypoints from ``(pos [3], rot [3, 3], grip)`` triples."""
  pos, rot, grip = zip(*points)
  return Waypoints(jnp.stack(pos), jnp.stack(rot), jnp.asarray(grip, jnp.float32))


def placement_of_held_object(tcp_pos: jax.Array, tcp_rot: jax.Array, obj_pos: jax.Array,
                             obj_target_pos: jax.Array, yaw_change: jax.Array):
  """TCP pose that puts a held object at ``obj_target_pos`` after turning it by ``yaw_change``.

  The object keeps its current offset in the gripper (measured now, so a grasp that slipped is
  accounted for); the TCP ends pointing straight down, turned by ``yaw_change`` about the world z
  axis from its current heading.

  Returns:
    pos [3], rot [3, 3] of the TCP.
  """
  offset = tcp_rot.T @ (obj_pos - tcp_pos)
  rot = top_down(yaw_of(tcp_rot) + yaw_change)
  return obj_target_pos - rot @ offset, rot


def np_region(regions) -> np.ndarray:
  """[R, 2, 2] float32 array of ``distractor_regions``."""
  return np.asarray(regions, np.float32).reshape(-1, 2, 2)
