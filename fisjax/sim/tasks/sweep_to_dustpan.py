"""sweep_to_dustpan: sweep a pile of dirt into a dustpan (non-prehensile pushing; RLBench's
sweep_to_dustpan).

Scene: a pile of dirt (one flat box with a free joint, with a few visual crumbs on top) on the
table, and a dustpan (a fixture, visual only) further from the robot with its mouth towards it:
a floor plate flush with the table, a back wall, two side walls and a handle towards the front
camera.

What is built, and why: the gripper itself is the broom. It closes and sweeps the pile along
the table into the pan with the flat front of its closed finger pads (3.2 cm wide). RLBench's
version grasps a broom first; a held broom adds a grasp that can slip under the sweeping
torques and a long tool whose contacts with the table MJX resolves poorly at 4 ms, which makes
a scripted expert fragile, while the part that matters for a policy (approach behind the dirt,
push it along a line that ends in the pan, stop there) is the same. The pan's floor is a visual
plate 2 mm thick over the table, not a collision geom: a box pushed onto a real lip catches on
it, and the floor of a dustpan is meant to be swept onto. Its walls are visual too (fewer
contact pairs keep MJX fast); the success region is the floor's rectangle.

Randomised at reset (uniform):
  dustpan centre x in [0.58, 0.64] m, y in [-0.12, 0.12] m, yaw in [-0.35, 0.35] rad;
  dirt centre at distance [0.12, 0.18] m from the pan's centre, in the direction of the pan's
  mouth turned by [-0.4, 0.4] rad about z; dirt yaw in [-pi/4, pi/4] rad (a square pile).

Success: the dirt's centre over the pan's floor (within 4.5 cm along and 5 cm across the pan's
centre), on the table (below 2 cm) and at rest (under 5 cm/s).

Expert (gripper closed, pointing down, its pads' flat front facing the pan): go above a point
behind the dirt on the line from the dirt to the pan's centre, lower the pads to 4 mm over the
table, push the dirt half way, step back behind it where it is then (it drifts sideways on the
pads) and push it, re-aimed, onto the pan's floor 1.5 cm past its centre.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax.sim import panda
from fisjax.sim.tasks import base, pushing

#: Dirt half sizes (m): a square flat pile.
DIRT = (0.015, 0.015, 0.008)
#: Dustpan floor half sizes (m) along (x, mouth to back) and across (y); wall height (m).
PAN = (0.05, 0.06)
_WALL_HEIGHT, _WALL = 0.025, 0.004
#: Success region: half extents (m) of the dirt centre's offset from the pan's centre.
REGION = (0.045, 0.05)
#: TCP height while sweeping (m): the fingertips 4 mm above the table.
_SWEEP_Z = pushing.PAD_TIP + 0.004
#: The expert aims the pile this far past the floor's centre, towards the back wall (m).
_AIM_DEEPER = 0.015
_PAN_RGBA = "0.25 0.45 0.75 1"


def _dustpan() -> str:
  hx, hy, h, t = PAN[0], PAN[1], _WALL_HEIGHT / 2, _WALL / 2
  parts = (("floor", (0, 0, 0.001), (hx, hy, 0.001)),
           ("back", (hx - t, 0, h), (t, hy, h)),
           ("left", (0, hy - t, h), (hx, t, h)),
           ("right", (0, -hy + t, h), (hx, t, h)))
  geoms = "".join(
      f'<geom name="dustpan_{name}" type="box" pos="{panda._fmt(pos)}" size="{panda._fmt(size)}" '
      f'rgba="{_PAN_RGBA}" {panda.VISUAL}/>' for name, pos, size in parts)
  return geoms + (f'<geom name="dustpan_handle" type="capsule" size="0.008" '
                  f'fromto="{hx} 0 {_WALL_HEIGHT} {hx + 0.09} 0 {_WALL_HEIGHT + 0.05}" '
                  f'rgba="0.15 0.15 0.17 1" {panda.VISUAL}/>')


class SweepToDustpan(base.Task):
  name = "sweep_to_dustpan"
  instructions = ("sweep the dirt into the dustpan", "sweep the dirt to the dustpan",
                  "push the dirt into the dustpan", "clean the dirt up into the dustpan",
                  "sweep the mess into the pan")
  plan = ("get behind the dirt", "sweep the dirt towards the dustpan", "sweep it into the pan")
  waypoint_phases = (0, 0, 1, 2, 2)
  max_keyframes = 8
  recolourable = ("dirt", "dustpan_floor", "dustpan_back", "dustpan_left", "dustpan_right",
                  "dustpan_handle")
  distractor_regions = (((0.3, 0.26), (0.42, 0.34)), ((0.3, -0.34), (0.42, -0.26)),
                        ((0.72, 0.24), (0.78, 0.34)))
  objects = f"""
    <body name="dirt" pos="0.45 0 {DIRT[2]}">
      <freejoint name="dirt"/>
      <geom name="dirt" type="box" size="{panda._fmt(DIRT)}" mass="0.03" rgba="0.35 0.25 0.15 1"
            {panda.OBJECT}/>
      <geom name="dirt_crumb0" type="box" size="0.006 0.005 0.003" pos="0.004 0.003 {DIRT[2]}"
            euler="0 0 0.5" mass="0.001" rgba="0.25 0.18 0.1 1" {panda.VISUAL}/>
      <geom name="dirt_crumb1" type="sphere" size="0.005" pos="-0.006 -0.005 {DIRT[2]}"
            mass="0.001" rgba="0.3 0.22 0.12 1" {panda.VISUAL}/>
    </body>
    <body name="dustpan" pos="0.61 0 0">
      {_dustpan()}
    </body>"""

  def __init__(self, mj_model):
    super().__init__(mj_model)
    self._dirt = self.body("dirt")
    self._dirt_q = self.qadr("dirt")
    self._dirt_v = self.dofadr("dirt")
    self._pan = self.body("dustpan")

  def randomise(self, data, layout, rng):
    k_pan, k_dist, k_dir, k_yaw = jax.random.split(rng, 4)
    pan = base.uniform(k_pan, (0.58, -0.12, -0.35), (0.64, 0.12, 0.35))
    layout = layout.place(self._pan, jnp.array([pan[0], pan[1], 0.0]), pan[2])
    # Out of the pan's mouth (its -x axis), turned by up to 0.4 rad.
    heading = pan[2] + jnp.pi + base.uniform(k_dir, -0.4, 0.4)
    dist = base.uniform(k_dist, 0.12, 0.18)
    xy = pan[:2] + dist * jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    data = base.set_free_pose(data, self._dirt_q, jnp.array([xy[0], xy[1], DIRT[2]]),
                              base.yaw_quat(base.uniform(k_yaw, -jnp.pi / 4, jnp.pi / 4)))
    return data, layout

  def success(self, data):
    pan_rot = data.xmat[self._pan]
    rel = pan_rot.T @ (data.xpos[self._dirt] - data.xpos[self._pan])
    inside = (jnp.abs(rel[0]) < REGION[0]) & (jnp.abs(rel[1]) < REGION[1]) & (rel[2] < 0.02)
    speed = jnp.linalg.norm(data.qvel[self._dirt_v:self._dirt_v + 3])
    return inside & (speed < 0.05)

  def _behind(self, data, target, goal, gap):
    """TCP pose that has the pads' front ``gap`` m behind the dirt, were it at ``target`` [3],
    on the line from the dirt's current position to ``goal`` [3], facing along it."""
    dirt_pos = data.xpos[self._dirt]
    line = (goal - dirt_pos).at[2].set(0.0)
    line = line / jnp.maximum(jnp.linalg.norm(line), 1e-6)
    # The pads' flat front is their TCP x face: turn TCP x along the line (a half turn is the
    # same pusher, so the yaw stays within [-pi/2, pi/2)).
    rot = base.top_down(base.wrap_half_pi(jnp.arctan2(line[1], line[0])))
    # How far the dirt reaches back along the line: the support of its square footprint.
    dirt_rot = data.xmat[self._dirt]
    reach = DIRT[0] * jnp.abs(dirt_rot[:, 0] @ line) + DIRT[1] * jnp.abs(dirt_rot[:, 1] @ line)
    pos = target - (reach + pushing.PAD_HALF_X + gap) * line
    return pos.at[2].set(_SWEEP_Z), rot

  def waypoints(self, data):
    dirt_pos = data.xpos[self._dirt]
    # Aim past the floor's centre, towards the back wall: a pile that drifts sideways on the
    # pads stops a little short of where the pads end.
    goal = data.xpos[self._pan] + data.xmat[self._pan] @ jnp.array([_AIM_DEEPER, 0.0, 0.0])
    start, rot = self._behind(data, dirt_pos, goal, 0.02)
    half, rot_half = self._behind(data, (dirt_pos + goal) / 2, goal, 0.0)
    end, rot_end = self._behind(data, goal, goal, 0.0)
    # Recomputed from the state at every decision: after the first half of the sweep the pads
    # step back behind the pile where it is then (it drifts sideways on them), re-aimed.
    return base.stack_waypoints(
        (start + jnp.array([0.0, 0.0, 0.1]), rot, 0.0),  # above, behind the dirt, closed
        (start, rot, 0.0),                              # down to the table
        (half, rot_half, 0.0),                          # sweep half way
        (self._behind(data, dirt_pos, goal, 0.01)[0], rot, 0.0),  # re-aim behind it
        (end, rot_end, 0.0))                            # onto the pan's floor
