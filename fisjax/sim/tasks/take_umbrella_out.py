"""take_umbrella_out: lift an umbrella out of its stand (RLBench's
take_umbrella_out_of_umbrella_stand).

Scene: a folded umbrella (free joint): a thin capsule shaft, a thicker capsule for the folded
canopy, a straight box handle across the top (what the gripper holds) and a small box ferrule at
the tip, on which it stands upright; and an umbrella stand (a fixture): an open square tube of
four box walls standing on the table, the umbrella inside it. The ferrule keeps the umbrella
standing on its own, so its handle is where reset put it.

Randomised at reset (uniform):
  stand centre x in [0.46, 0.58] m, y in [-0.16, 0.16] m, yaw in [-0.5, 0.5] rad;
  umbrella centre within 8 mm of the stand's centre in x and y, handle heading in [-1.2, 1.2] rad.

Success: the umbrella is out of the stand and away from it: its tip at least 2 cm above the
stand's walls and at least 2 cm outside the stand's footprint (horizontally).

Expert: grasp the handle from above, across it; lift the umbrella straight up until its tip clears
the walls; carry it 16 cm sideways, towards the middle of the table.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax.sim import panda
from fisjax.sim.tasks import base

#: Stand (m): inner half width, wall half thickness, wall height.
STAND_INNER, STAND_WALL, STAND_HEIGHT = 0.04, 0.005, 0.11
#: Half width of the stand's outer footprint (m).
STAND_OUTER = STAND_INNER + 2 * STAND_WALL
#: Umbrella (m, along its z axis from the tip): ferrule half size, shaft radius and top, canopy
#: radius and extent, handle bar half sizes and centre height.
FERRULE = (0.012, 0.012, 0.006)
SHAFT_RADIUS, SHAFT_TOP = 0.007, 0.27
CANOPY_RADIUS, CANOPY_FROM, CANOPY_TO = 0.022, 0.07, 0.2
HANDLE = (0.035, 0.011, 0.011)
HANDLE_Z = SHAFT_TOP + HANDLE[2]
#: Margins (m) of the success test: above the walls and outside the footprint.
CLEARANCE = 0.02
#: How far the expert carries the umbrella sideways (m).
CARRY = 0.16


def _stand() -> str:
  hz = STAND_HEIGHT / 2
  c = STAND_INNER + STAND_WALL  # wall centre offset from the stand's centre
  walls = ((c, 0, STAND_WALL, STAND_OUTER), (-c, 0, STAND_WALL, STAND_OUTER),
           (0, c, STAND_INNER, STAND_WALL), (0, -c, STAND_INNER, STAND_WALL))
  return "".join(
      f'<geom name="stand_wall{i}" type="box" pos="{x} {y} {hz}" size="{sx} {sy} {hz}" '
      f'rgba="0.3 0.3 0.35 1" {panda.WORLD}/>' for i, (x, y, sx, sy) in enumerate(walls))


class TakeUmbrellaOut(base.Task):
  name = "take_umbrella_out"
  instructions = ("take the umbrella out of the stand",
                  "take the umbrella out of the umbrella stand",
                  "lift the umbrella out of its stand", "remove the umbrella from the stand")
  plan = ("grasp the umbrella handle", "lift it out of the stand", "move it away from the stand")
  waypoint_phases = (0, 0, 0, 1, 2)
  max_keyframes = 9
  recolourable = ("umbrella_canopy", "umbrella_handle", "stand_wall0", "stand_wall1",
                  "stand_wall2", "stand_wall3")
  distractor_regions = (((0.34, 0.24), (0.44, 0.32)), ((0.34, -0.32), (0.44, -0.24)),
                        ((0.68, -0.3), (0.76, 0.3)))
  objects = f"""
    <body name="umbrella" pos="0.5 0 0">
      <freejoint name="umbrella"/>
      <geom name="umbrella_ferrule" type="box" size="{panda._fmt(FERRULE)}" pos="0 0 {FERRULE[2]}"
            mass="0.02" friction="1 0.01 0.001" rgba="0.15 0.15 0.15 1" {panda.OBJECT}/>
      <geom name="umbrella_shaft" type="capsule" fromto="0 0 {2 * FERRULE[2]} 0 0 {SHAFT_TOP}"
            size="{SHAFT_RADIUS}" mass="0.04" rgba="0.2 0.2 0.22 1" {panda.VISUAL}/>
      <geom name="umbrella_canopy" type="capsule" fromto="0 0 {CANOPY_FROM} 0 0 {CANOPY_TO}"
            size="{CANOPY_RADIUS}" mass="0.12" rgba="0.75 0.12 0.15 1" {panda.OBJECT}/>
      <geom name="umbrella_handle" type="box" size="{panda._fmt(HANDLE)}" pos="0 0 {HANDLE_Z}"
            mass="0.04" friction="1.2 0.01 0.001" rgba="0.35 0.2 0.1 1" {panda.OBJECT}/>
      <geom name="umbrella_crook" type="box" size="0.009 0.009 0.018"
            pos="{HANDLE[0] - 0.009} 0 {HANDLE_Z - HANDLE[2] - 0.018}" mass="0.005"
            rgba="0.35 0.2 0.1 1" {panda.VISUAL}/>
    </body>
    <body name="stand" pos="0.5 0 0">
      {_stand()}
    </body>"""

  def __init__(self, mj_model):
    super().__init__(mj_model)
    self._umbrella = self.body("umbrella")
    self._umbrella_q = self.qadr("umbrella")
    self._stand = self.body("stand")

  def randomise(self, data, layout, rng):
    k_stand, k_umbrella = jax.random.split(rng)
    stand = base.uniform(k_stand, (0.46, -0.16, -0.5), (0.58, 0.16, 0.5))
    offset = base.uniform(k_umbrella, (-0.008, -0.008, -1.2), (0.008, 0.008, 1.2))
    layout = layout.place(self._stand, jnp.array([stand[0], stand[1], 0.0]), stand[2])
    # The stand's yaw turns the umbrella's offset with it; the umbrella starts upright.
    xy = stand[:2] + base.rot_z(stand[2])[:2, :2] @ offset[:2]
    data = base.set_free_pose(data, self._umbrella_q, jnp.array([xy[0], xy[1], 0.0]),
                              base.yaw_quat(offset[2]))
    return data, layout

  def tip(self, data) -> jax.Array:
    """World position [3] of the umbrella's tip (the bottom of its ferrule)."""
    return data.xpos[self._umbrella]

  def success(self, data):
    stand_pos, stand_rot = data.xpos[self._stand], data.xmat[self._stand]
    rel = stand_rot.T @ (self.tip(data) - stand_pos)
    above = rel[2] > STAND_HEIGHT + CLEARANCE
    outside = jnp.max(jnp.abs(rel[:2])) > STAND_OUTER + CLEARANCE
    return above & outside

  def waypoints(self, data):
    rot = data.xmat[self._umbrella]
    handle = data.xpos[self._umbrella] + rot @ jnp.array([0.0, 0.0, HANDLE_Z])
    # Fingers close across the bar (at gripper yaw 0 they open along world y, across a bar at
    # heading 0); the TCP at the bar's centre line puts the fingertips 2 mm below it.
    grasp_rot = base.top_down(base.wrap_half_pi(base.yaw_of(rot)))
    # Lift until the tip clears the walls by twice the margin, then carry it sideways, towards
    # the middle of the table (-y if the stand is on the left, +y otherwise).
    # (Absolute targets: the waypoints are recomputed from each new state.)
    stand_pos = data.xpos[self._stand]
    lift = handle.at[2].set(HANDLE_Z + STAND_HEIGHT + 2 * CLEARANCE + 0.02)
    away = jnp.where(stand_pos[1] > 0, -1.0, 1.0)
    carry = jnp.array([stand_pos[0], stand_pos[1] + away * CARRY, lift[2]])
    return base.stack_waypoints(
        (handle + jnp.array([0.0, 0.0, 0.1]), grasp_rot, 1.0),  # above the handle, open
        (handle, grasp_rot, 1.0),                              # around it
        (handle, grasp_rot, 0.0),                              # close
        (lift, grasp_rot, 0.0),                                # straight up, out of the stand
        (carry, grasp_rot, 0.0))                               # away from the stand
