"""wine_at_rack: put a wine bottle into the slot of a rack, neck out (RLBench's
place_wine_at_rack_location).

Scene: a wine bottle (a capsule body with a thinner capsule neck and a box label band, free joint)
lying on the table, and a rack (a fixture): a base slab with two low ridges that form one slot,
and visual corner posts and top bars. The bottle must lie in the slot along it, its neck pointing out of the rack's
front (the rack's -x side, towards the robot at yaw 0): placing with orientation.

The ridges are low (1.4 cm above the slab) so that the fingers, which hold the bottle's label at
its middle, pass over them; they keep a released bottle from rolling out of the slot. The neck is
visual only (it overhangs the rack's front, where nothing touches it).

Randomised at reset (uniform):
  side s = +1 or -1 (the bottle on the robot's left and the rack on its right, or the reverse);
  bottle centre x in [0.42, 0.58] m, y in s * [0.1, 0.18] m, neck heading pi + [-0.6, 0.6] rad
  (roughly towards the robot);
  rack centre x in [0.46, 0.58] m, y in -s * [0.1, 0.18] m, yaw in [-0.4, 0.4] rad.

Success: the bottle lies in the slot (body centre within 3 cm along and 1.5 cm across the slot
centre, within 1.5 cm of the resting height), its neck points out of the rack's front (axis
within 0.3 rad of the rack's -x axis), it is still (speed under 5 cm/s) and released (the gripper
open wider than the bottle).

Expert: grasp the bottle across its body at its centre of mass from above, lift it, carry it over
the slot turned to the slot's heading (neck out), lower it and open the gripper.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax.sim import panda
from fisjax.sim.tasks import base

#: Bottle (m): body capsule radius and half length (of its straight part, along the bottle's x
#: axis, which points from the base to the neck); neck capsule radius, start and end along x.
BODY_RADIUS, BODY_HALF = 0.028, 0.05
NECK_RADIUS, NECK_FROM, NECK_TO = 0.011, 0.06, 0.125
#: The label: a box band around the body's middle, 2 mm proud of it at the sides, where the
#: fingers hold it (flat pads on flat faces: a grasp on the round body alone lets the bottle pivot
#: between the pads when the arm carries it).
LABEL = (0.032, BODY_RADIUS + 0.002, BODY_RADIUS - 0.004)
#: Rack (m): slab half sizes, ridge half sizes, ridge centre offset across the slot.
SLAB = (0.075, 0.068, 0.006)
RIDGE = (0.075, 0.006, 0.007)
RIDGE_Y = 0.054
#: Height of the bottle's axis above the rack's origin when it lies in the slot.
REST_Z = 2 * SLAB[2] + BODY_RADIUS
#: Largest angle (rad) between the bottle's axis and the slot's outward direction.
MAX_TILT = 0.3


def wrap_pi(angle: jax.Array) -> jax.Array:
  """Angle modulo 2 pi into [-pi, pi)."""
  return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _rack() -> str:
  wood = 'rgba="0.55 0.33 0.18 1"'
  top = 2 * SLAB[2]
  ridges = "".join(
      f'<geom name="rack_ridge{i}" type="box" size="{panda._fmt(RIDGE)}" '
      f'pos="0 {sign * RIDGE_Y} {top + RIDGE[2]}" {wood} {panda.WORLD}/>'
      for i, sign in enumerate((1, -1)))
  # Corner posts and the two top bars: visual, clear of the fingers (which stay near the slot's
  # middle) and of the bottle (which lies between them).
  post_h = 0.07
  posts = "".join(
      f'<geom name="rack_post{i}" type="box" size="0.006 0.006 {post_h}" '
      f'pos="{sx * (SLAB[0] - 0.006)} {sy * (SLAB[1] - 0.006)} {top + post_h}" {wood} '
      f'{panda.VISUAL}/>'
      for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))))
  bars = "".join(
      f'<geom name="rack_bar{i}" type="box" size="0.006 {SLAB[1]} 0.006" '
      f'pos="{sx * (SLAB[0] - 0.006)} 0 {top + 2 * post_h}" {wood} {panda.VISUAL}/>'
      for i, sx in enumerate((1, -1)))
  return (f'<geom name="rack_slab" type="box" size="{panda._fmt(SLAB)}" pos="0 0 {SLAB[2]}" '
          f'{wood} {panda.WORLD}/>{ridges}{posts}{bars}')


class WineAtRack(base.Task):
  name = "wine_at_rack"
  instructions = ("put the wine bottle in the rack", "place the wine bottle into the wine rack",
                  "put the bottle in the rack slot with its neck out",
                  "pick up the wine and store it in the rack")
  plan = ("grasp the bottle", "lift the bottle", "place it in the rack", "release it")
  waypoint_phases = (0, 0, 0, 1, 2, 2, 3)
  max_keyframes = 12
  recolourable = ("bottle", "bottle_neck", "bottle_label", "rack_slab", "rack_ridge0",
                  "rack_ridge1")
  distractor_regions = (((0.36, 0.31), (0.64, 0.37)), ((0.36, -0.37), (0.64, -0.31)))
  objects = f"""
    <body name="bottle" pos="0.5 0.15 {BODY_RADIUS}">
      <freejoint name="bottle"/>
      <geom name="bottle" type="capsule" fromto="{-BODY_HALF} 0 0 {BODY_HALF} 0 0"
            size="{BODY_RADIUS}" mass="0.2" friction="1 0.01 0.001" rgba="0.15 0.4 0.2 1"
            {panda.OBJECT}/>
      <geom name="bottle_label" type="box" size="{panda._fmt(LABEL)}" mass="0.02"
            friction="1.2 0.01 0.001" rgba="0.92 0.88 0.75 1" {panda.OBJECT}/>
      <geom name="bottle_neck" type="capsule" fromto="{NECK_FROM} 0 0 {NECK_TO} 0 0"
            size="{NECK_RADIUS}" mass="0.03" rgba="0.15 0.4 0.2 1" {panda.VISUAL}/>
      <geom name="bottle_cork" type="sphere" size="0.012" pos="{NECK_TO} 0 0" mass="0.001"
            rgba="0.6 0.1 0.15 1" {panda.VISUAL}/>
    </body>
    <body name="rack" pos="0.5 -0.15 0">
      {_rack()}
    </body>"""

  def __init__(self, mj_model):
    super().__init__(mj_model)
    self._bottle = self.body("bottle")
    self._bottle_q = self.qadr("bottle")
    self._bottle_v = self.dofadr("bottle")
    self._rack = self.body("rack")
    self._fingers = tuple(self.qadr(j) for j in panda.FINGER_JOINTS)
    self._tcp = int(mj_model.site("tcp").id)

  def randomise(self, data, layout, rng):
    k_side, k_bottle, k_rack = jax.random.split(rng, 3)
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    bottle = base.uniform(k_bottle, (0.42, 0.1, -0.6), (0.58, 0.18, 0.6))
    rack = base.uniform(k_rack, (0.46, 0.1, -0.4), (0.58, 0.18, 0.4))
    data = base.set_free_pose(data, self._bottle_q,
                              jnp.array([bottle[0], side * bottle[1], BODY_RADIUS]),
                              base.yaw_quat(jnp.pi + bottle[2]))
    layout = layout.place(self._rack, jnp.array([rack[0], -side * rack[1], 0.0]), rack[2])
    return data, layout

  def _slot_centre(self, data):
    """World position [3] of the bottle's body centre when it lies in the slot."""
    return data.xpos[self._rack] + jnp.array([0.0, 0.0, REST_Z])

  def success(self, data):
    rack_rot = data.xmat[self._rack]
    rel = rack_rot.T @ (data.xpos[self._bottle] - self._slot_centre(data))
    in_slot = (jnp.abs(rel[0]) < 0.03) & (jnp.abs(rel[1]) < 0.015) & (jnp.abs(rel[2]) < 0.015)
    # The neck points out of the rack's front: the bottle's axis against the rack's -x axis.
    neck_out = -data.xmat[self._bottle][:, 0] @ rack_rot[:, 0] > jnp.cos(MAX_TILT)
    speed = jnp.linalg.norm(data.qvel[self._bottle_v:self._bottle_v + 3])
    gap = data.qpos[self._fingers[0]] + data.qpos[self._fingers[1]]
    return in_slot & neck_out & (speed < 0.05) & (gap > 2 * BODY_RADIUS + 0.006)

  def waypoints(self, data):
    bottle_pos, bottle_rot = data.xpos[self._bottle], data.xmat[self._bottle]
    heading = base.yaw_of(bottle_rot)
    # Fingers close across the bottle's label (at gripper yaw 0 they open along world y, across a
    # bottle at heading 0), at its centre of mass so that it does not pivot in the grasp; the TCP
    # 4 mm above the axis keeps the fingertips clear of the rack's ridges when it is placed.
    grasp_rot = base.top_down(base.wrap_half_pi(heading))
    grasp = data.xipos[self._bottle] + jnp.array([0.0, 0.0, 0.004])
    lift = grasp.at[2].set(0.15)
    # Carry the bottle (with its current offset in the hand) over the slot, its neck turned to
    # the rack's front (heading rack yaw + pi).
    tcp_pos, tcp_rot = data.site_xpos[self._tcp], data.site_xmat[self._tcp]
    turn = wrap_pi(base.yaw_of(data.xmat[self._rack]) + jnp.pi - heading)
    target = self._slot_centre(data) + jnp.array([0.0, 0.0, 0.004])
    place, target_rot = base.placement_of_held_object(tcp_pos, tcp_rot, bottle_pos, target, turn)
    up = jnp.array([0.0, 0.0, 0.1])
    return base.stack_waypoints(
        (grasp + up, grasp_rot, 1.0),    # above the bottle, open
        (grasp, grasp_rot, 1.0),         # around it
        (grasp, grasp_rot, 0.0),         # close
        (lift, grasp_rot, 0.0),          # lift
        (place + up, target_rot, 0.0),   # over the slot, turned neck out
        (place, target_rot, 0.0),        # lower into it
        (place, target_rot, 1.0))        # release
