"""phone_on_base: pick up a phone and put it on its base (pick and place; RLBench's phone_on_base).

Scene: a thin box "phone" with a free joint lying on the table, and a flat base (a fixture slab
with a visual back rest) that the phone must lie on, lengthwise.

Randomised at reset (uniform):
  side s = +1 or -1 (the phone on the robot's left and the base on its right, or the reverse);
  phone centre x in [0.42, 0.6] m, y in s * [0.1, 0.24] m, yaw in [-0.5, 0.5] rad;
  base centre x in [0.42, 0.6] m, y in -s * [0.1, 0.22] m, yaw in [-0.5, 0.5] rad.

Success: the phone rests on the base (centre within 3 cm along and 2.5 cm across the base, bottom
within 2 cm above its top, long axes within 0.3 rad, speed under 5 cm/s) and is released (the
gripper open wider than the phone).

Expert: grasp the phone across its width from above, lift it, carry it over the base turned to
the base's heading, lower it and open the gripper.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax.sim import panda
from fisjax.sim.tasks import base

#: Phone half sizes (m): length, width, thickness.
PHONE = (0.07, 0.032, 0.01)
#: Base slab half sizes (m).
BASE = (0.085, 0.048, 0.008)


class PhoneOnBase(base.Task):
  name = "phone_on_base"
  instructions = ("put the phone on the base", "place the phone on its base",
                  "put the phone back on the stand", "pick up the phone and set it on the base")
  plan = ("grasp the phone", "lift the phone", "place it on the base", "release it")
  waypoint_phases = (0, 0, 0, 1, 2, 2, 3)
  max_keyframes = 12
  recolourable = ("phone", "phone_base")
  distractor_regions = (((0.68, -0.3), (0.76, 0.3)), ((0.3, -0.34), (0.36, 0.34)))
  objects = f"""
    <body name="phone" pos="0.5 0.15 {PHONE[2]}">
      <freejoint name="phone"/>
      <geom name="phone" type="box" size="{panda._fmt(PHONE)}" mass="0.15" friction="1 0.01 0.001"
            rgba="0.1 0.1 0.12 1" {panda.OBJECT}/>
      <geom name="phone_screen" type="box" size="{PHONE[0] - 0.006} {PHONE[1] - 0.004} 0.0005"
            pos="0 0 {PHONE[2]}" mass="0.001" rgba="0.2 0.45 0.7 1" {panda.VISUAL}/>
    </body>
    <body name="phone_base" pos="0.5 -0.15 0">
      <geom name="phone_base" type="box" size="{panda._fmt(BASE)}" pos="0 0 {BASE[2]}"
            rgba="0.85 0.85 0.82 1" {panda.WORLD}/>
      <geom name="phone_base_back" type="box" size="0.006 {BASE[1]} 0.03" pos="{BASE[0] + 0.006} 0 0.03"
            rgba="0.85 0.85 0.82 1" {panda.VISUAL}/>
    </body>"""

  def __init__(self, mj_model):
    super().__init__(mj_model)
    self._phone = self.body("phone")
    self._phone_q = self.qadr("phone")
    self._phone_v = self.dofadr("phone")
    self._base = self.body("phone_base")
    self._fingers = tuple(self.qadr(j) for j in panda.FINGER_JOINTS)
    self._tcp = int(mj_model.site("tcp").id)

  def randomise(self, data, layout, rng):
    k_side, k_phone, k_base = jax.random.split(rng, 3)
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    phone = base.uniform(k_phone, (0.42, 0.1, -0.5), (0.6, 0.24, 0.5))
    stand = base.uniform(k_base, (0.42, 0.1, -0.5), (0.6, 0.22, 0.5))
    data = base.set_free_pose(data, self._phone_q,
                              jnp.array([phone[0], side * phone[1], PHONE[2]]),
                              base.yaw_quat(phone[2]))
    layout = layout.place(self._base, jnp.array([stand[0], -side * stand[1], 0.0]), stand[2])
    return data, layout

  def _base_top(self, data):
    return data.xpos[self._base] + jnp.array([0.0, 0.0, 2 * BASE[2]])

  def success(self, data):
    base_rot = data.xmat[self._base]
    rel = base_rot.T @ (data.xpos[self._phone] - self._base_top(data))
    on_top = ((jnp.abs(rel[0]) < 0.03) & (jnp.abs(rel[1]) < 0.025)
              & (rel[2] > 0.0) & (rel[2] < PHONE[2] + 0.02))
    heading = base.wrap_half_pi(base.yaw_of(data.xmat[self._phone]) - base.yaw_of(base_rot))
    speed = jnp.linalg.norm(data.qvel[self._phone_v:self._phone_v + 3])
    gap = data.qpos[self._fingers[0]] + data.qpos[self._fingers[1]]
    return on_top & (jnp.abs(heading) < 0.3) & (speed < 0.05) & (gap > 2 * PHONE[1] + 0.006)

  def waypoints(self, data):
    phone_pos, phone_rot = data.xpos[self._phone], data.xmat[self._phone]
    phone_yaw = base.yaw_of(phone_rot)
    # Fingers close across the phone's width: at gripper yaw 0 they open along the world y axis,
    # which is the phone's width axis at phone yaw 0.
    grasp_rot = base.top_down(base.wrap_half_pi(phone_yaw))
    # TCP 3 mm above the phone's centre: the fingertips 6 mm below it, 4 mm above the table.
    grasp = phone_pos + jnp.array([0.0, 0.0, 0.003])
    lift = grasp.at[2].set(0.15)
    # Carry the phone (with its current offset in the hand) over the base, turned to its heading.
    tcp_pos, tcp_rot = data.site_xpos[self._tcp], data.site_xmat[self._tcp]
    turn = base.wrap_half_pi(base.yaw_of(data.xmat[self._base]) - phone_yaw)
    target = self._base_top(data) + jnp.array([0.0, 0.0, PHONE[2] + 0.006])
    place, target_rot = base.placement_of_held_object(tcp_pos, tcp_rot, phone_pos, target, turn)
    up = jnp.array([0.0, 0.0, 0.1])
    return base.stack_waypoints(
        (grasp + up, grasp_rot, 1.0),  # above the phone, open
        (grasp, grasp_rot, 1.0),       # around it
        (grasp, grasp_rot, 0.0),       # close
        (lift, grasp_rot, 0.0),        # lift
        (place + up, target_rot, 0.0),  # over the base, turned
        (place, target_rot, 0.0),      # lower onto it
        (place, target_rot, 1.0))      # release
