"""water_plants: tilt a watering can over a plant (RLBench's water_plants).

Scene: a watering can (free joint): a box body, an arch handle on top whose bar runs across the
can (what the gripper holds) and a spout (a capsule rising forwards from the body's front, with a
sphere rose at its tip; visual). Its x axis points along the spout. And a potted plant (a
fixture): a box pot with soil, a stem and sphere leaves (visual).

The fingers close along the can's x axis, on the front and back faces of the bar, and the can is
tilted about the bar's own axis: a box held between two flat pads cannot turn about an axis that
lies in the pads' plane (its corners would push into them), so the tilt does not rely on friction.

Randomised at reset (uniform):
  side s = +1 or -1 (the can on the robot's left and the plant on its right, or the reverse);
  can centre x in [0.44, 0.58] m, y in s * [0.1, 0.2] m, spout heading -s pi / 2 + [-0.5, 0.5]
  rad (roughly towards the plant's side);
  pot centre x in [0.46, 0.58] m, y in -s * [0.1, 0.2] m, yaw in [-0.5, 0.5] rad.

Success: the spout's tip is above the pot (within the pot's outline, 3-25 cm above its rim) and
the can is tilted spout-down past 0.5 rad (its x axis at least 0.5 rad below the horizontal).

Expert: grasp the bar from above, lift the can, carry it beside the plant with the spout over the
pot, and tilt it forwards by 0.85 rad about the bar.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax.sim import panda
from fisjax.sim.controller import rotvec_to_mat
from fisjax.sim.tasks import base

#: Can (m): body half sizes; handle bar half sizes (3 cm thick along x: the gripper's position
#: servo squeezes harder the wider it is held open) and height of its centre above the body's.
CAN = (0.05, 0.035, 0.045)
BAR = (0.015, 0.03, 0.01)
BAR_Z = CAN[2] + 0.04
#: Spout: from the body's front to the rose at the tip (can frame, m).
SPOUT_FROM, SPOUT_TIP = (CAN[0] - 0.005, 0.0, 0.0), (0.12, 0.0, 0.06)
#: Pot half sizes (m).
POT = (0.05, 0.05, 0.04)
#: Tilt (rad) past which the can pours, and the tilt the expert gives it.
POUR_TILT, EXPERT_TILT = 0.5, 0.85
#: Height (m) of the spout's tip above the table where the expert pours.
POUR_Z = 0.22


def _can() -> str:
  metal = 'rgba="0.25 0.55 0.35 1"'
  posts = "".join(
      f'<geom name="can_post{i}" type="box" size="0.006 0.006 {(BAR_Z - CAN[2]) / 2}" '
      f'pos="0 {sign * (BAR[1] - 0.006)} {(BAR_Z + CAN[2]) / 2}" mass="0.005" {metal} '
      f'{panda.VISUAL}/>' for i, sign in enumerate((1, -1)))
  return (
      f'<geom name="can" type="box" size="{panda._fmt(CAN)}" mass="0.25" friction="1 0.01 0.001" '
      f'{metal} {panda.OBJECT}/>'
      f'<geom name="can_handle" type="box" size="{panda._fmt(BAR)}" pos="0 0 {BAR_Z}" mass="0.02" '
      f'friction="1.2 0.01 0.001" rgba="0.2 0.2 0.22 1" {panda.OBJECT}/>{posts}'
      f'<geom name="can_spout" type="capsule" fromto="{panda._fmt(SPOUT_FROM + SPOUT_TIP)}" '
      f'size="0.008" mass="0.01" {metal} {panda.VISUAL}/>'
      f'<geom name="can_rose" type="sphere" size="0.014" pos="{panda._fmt(SPOUT_TIP)}" '
      f'mass="0.005" {metal} {panda.VISUAL}/>')


def _plant() -> str:
  leaf = 'rgba="0.2 0.6 0.15 1"'
  leaves = ((0.0, 0.0, 0.17, 0.028), (0.03, 0.02, 0.145, 0.022), (-0.028, 0.018, 0.15, 0.022),
            (0.005, -0.03, 0.14, 0.022))
  return (
      f'<geom name="pot" type="box" size="{panda._fmt(POT)}" pos="0 0 {POT[2]}" '
      f'rgba="0.7 0.35 0.2 1" {panda.WORLD}/>'
      f'<geom name="pot_soil" type="box" size="{POT[0] - 0.006} {POT[1] - 0.006} 0.002" '
      f'pos="0 0 {2 * POT[2]}" rgba="0.3 0.2 0.12 1" {panda.VISUAL}/>'
      f'<geom name="plant_stem" type="capsule" fromto="0 0 {2 * POT[2]} 0 0 0.16" size="0.006" '
      f'{leaf} {panda.VISUAL}/>'
      + "".join(f'<geom name="plant_leaf{i}" type="sphere" size="{r}" pos="{x} {y} {z}" {leaf} '
                f'{panda.VISUAL}/>' for i, (x, y, z, r) in enumerate(leaves)))


class WaterPlants(base.Task):
  name = "water_plants"
  instructions = ("water the plant", "water the plant with the watering can",
                  "pick up the watering can and water the plant", "pour water on the plant")
  plan = ("grasp the watering can", "lift the watering can", "carry it over the plant",
          "tilt it to water the plant")
  waypoint_phases = (0, 0, 0, 1, 2, 3)
  max_keyframes = 10
  recolourable = ("can", "can_spout", "can_rose", "pot", "plant_leaf0")
  distractor_regions = (((0.68, -0.3), (0.76, 0.3)), ((0.3, -0.34), (0.36, 0.34)))
  objects = f"""
    <body name="can" pos="0.5 0.15 {CAN[2]}">
      <freejoint name="can"/>
      {_can()}
    </body>
    <body name="plant" pos="0.5 -0.15 0">
      {_plant()}
    </body>"""

  def __init__(self, mj_model):
    super().__init__(mj_model)
    self._can = self.body("can")
    self._can_q = self.qadr("can")
    self._plant = self.body("plant")
    self._tcp = int(mj_model.site("tcp").id)

  def randomise(self, data, layout, rng):
    k_side, k_can, k_plant = jax.random.split(rng, 3)
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    can = base.uniform(k_can, (0.44, 0.1, -0.5), (0.58, 0.2, 0.5))
    plant = base.uniform(k_plant, (0.46, 0.1, -0.5), (0.58, 0.2, 0.5))
    data = base.set_free_pose(data, self._can_q, jnp.array([can[0], side * can[1], CAN[2]]),
                              base.yaw_quat(-side * jnp.pi / 2 + can[2]))
    layout = layout.place(self._plant, jnp.array([plant[0], -side * plant[1], 0.0]), plant[2])
    return data, layout

  def spout_tip(self, data) -> jax.Array:
    """World position [3] of the spout's tip."""
    return data.xpos[self._can] + data.xmat[self._can] @ jnp.asarray(SPOUT_TIP)

  def success(self, data):
    pot_pos, pot_rot = data.xpos[self._plant], data.xmat[self._plant]
    rel = pot_rot.T @ (self.spout_tip(data) - pot_pos)
    over = ((jnp.abs(rel[0]) < POT[0]) & (jnp.abs(rel[1]) < POT[1])
            & (rel[2] > 2 * POT[2] + 0.03) & (rel[2] < 2 * POT[2] + 0.25))
    tilted = -data.xmat[self._can][2, 0] > jnp.sin(POUR_TILT)
    return over & tilted

  def waypoints(self, data):
    can_pos, can_rot = data.xpos[self._can], data.xmat[self._can]
    # Fingers close along the can's x axis, across the bar (gripper y along the spout heading).
    grasp_rot = base.top_down(base.wrap_half_pi(base.yaw_of(can_rot) - jnp.pi / 2))
    grasp = can_pos + can_rot @ jnp.array([0.0, 0.0, BAR_Z])
    lift = grasp.at[2].set(0.3)
    # Pouring pose: the TCP (and the can with it) turned by EXPERT_TILT about the bar's axis
    # (the can's y axis, horizontal) so that the spout dips; the TCP placed so that the tip,
    # with its current offset in the hand, ends above the pot's centre.
    tcp_pos, tcp_rot = data.site_xpos[self._tcp], data.site_xmat[self._tcp]
    upright = base.top_down(base.yaw_of(tcp_rot))
    axis = can_rot[:, 1].at[2].set(0.0)
    axis = axis / jnp.linalg.norm(axis)
    pour_rot = rotvec_to_mat(EXPERT_TILT * axis) @ upright
    tip_in_hand = tcp_rot.T @ (self.spout_tip(data) - tcp_pos)
    tip_target = data.xpos[self._plant] + jnp.array([0.0, 0.0, POUR_Z])
    pour = tip_target - pour_rot @ tip_in_hand
    return base.stack_waypoints(
        (grasp + jnp.array([0.0, 0.0, 0.1]), grasp_rot, 1.0),  # above the handle, open
        (grasp, grasp_rot, 1.0),                              # around the bar
        (grasp, grasp_rot, 0.0),                              # close
        (lift, grasp_rot, 0.0),                               # lift
        (pour, upright, 0.0),                                 # beside the plant, upright
        (pour, pour_rot, 0.0))                                # tilt: pour
