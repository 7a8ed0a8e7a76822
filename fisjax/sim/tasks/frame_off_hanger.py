"""frame_off_hanger: take a picture frame off its hanger and put it on the table (RLBench's
take_frame_off_hanger).

Scene: a picture frame (four box bars around a visual picture, free joint) hanging on a hanger (a
fixture): a board standing on a foot with two horizontal capsule pegs sticking out of its face.
The pegs pass through the frame's opening, 5 cm either side of its middle, and the frame's top
bar rests on them: the gripper can then hold the bar at the middle, above the frame's centre of
mass, without a finger meeting a peg (a grasp off the middle lets the frame turn in the hand).
The hanger stands on the robot's right, its pegs pointing towards the middle of the table (the
hanger's +y axis), so the front camera sees the frame's face.

Randomised at reset (uniform):
  hanger centre x in [0.48, 0.58] m, y in [-0.24, -0.18] m, yaw in [-0.3, 0.3] rad;
  the frame's centre plane [0.066, 0.074] m out from the board along the pegs (it hangs centred
  on them, at rest).

Success: the frame is off the hanger and resting on the table: its lowest corner within 1 cm of
the table, its top below the pegs, still (speed under 5 cm/s), and released (the gripper open
wider than the frame is thick).

Expert: grasp the frame's top bar at its middle from above (one finger between the frame and the
board); lift it off the pegs, pull it along them past their tips, carry it 20 cm out from the
board, lower it upright onto the table, open the gripper and move up.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fisjax.sim import panda
from fisjax.sim.tasks import base

#: Frame (m): outer half width (x) and half height (z), half depth (y), bar half width. The frame
#: is 2.4 cm deep: the gripper's position servo squeezes harder the wider it is held open.
FRAME_W, FRAME_H, FRAME_D, BAR = 0.08, 0.06, 0.012, 0.008
#: Hanger (m): board half sizes; peg height, radius and length (from the board's face, +y).
BOARD = (0.11, 0.008, 0.115)
PEG_Z, PEG_RADIUS, PEG_LEN = 0.2, 0.006, 0.09
#: The two pegs' offsets along the board (m).
PEG_X = 0.05
#: Height of the frame's centre above the hanger's origin when its top bar rests on the pegs.
HANG_Z = PEG_Z + PEG_RADIUS + 2 * BAR - FRAME_H
#: Where the expert puts the frame down: this far out from the board (m, hanger frame).
PLACE_Y = 0.2


def _frame() -> str:
  bars = (("top", 0, FRAME_H - BAR, FRAME_W, BAR), ("bottom", 0, -FRAME_H + BAR, FRAME_W, BAR),
          ("left", -FRAME_W + BAR, 0, BAR, FRAME_H - 2 * BAR),
          ("right", FRAME_W - BAR, 0, BAR, FRAME_H - 2 * BAR))
  geoms = "".join(
      f'<geom name="frame_{n}" type="box" pos="{x} 0 {z}" size="{sx} {FRAME_D} {sz}" '
      f'mass="0.025" friction="1.5 0.01 0.001" rgba="0.75 0.6 0.2 1" {panda.OBJECT}/>'
      for n, x, z, sx, sz in bars)
  # The picture fills the opening below the pegs (visual; the pegs pass above it).
  inner_w, inner_bottom, top = FRAME_W - 2 * BAR, -FRAME_H + 2 * BAR, FRAME_H - 2 * BAR - 0.036
  return geoms + (
      f'<geom name="frame_picture" type="box" pos="0 0 {(inner_bottom + top) / 2}" '
      f'size="{inner_w} 0.002 {(top - inner_bottom) / 2}" mass="0.005" rgba="0.3 0.55 0.8 1" '
      f'{panda.VISUAL}/>'
      f'<geom name="frame_sun" type="sphere" pos="0.03 0 {top - 0.014}" size="0.008" '
      f'mass="0.001" rgba="0.95 0.85 0.3 1" {panda.VISUAL}/>')


def _pegs() -> str:
  return "".join(
      f'<geom name="hanger_peg{i}" type="capsule" fromto="{x} 0 {PEG_Z} {x} {PEG_LEN} {PEG_Z}" '
      f'size="{PEG_RADIUS}" rgba="0.25 0.25 0.28 1" {panda.WORLD}/>'
      for i, x in enumerate((-PEG_X, PEG_X)))


class FrameOffHanger(base.Task):
  name = "frame_off_hanger"
  instructions = ("take the frame off the hanger", "take the picture frame off the pegs",
                  "take down the picture frame and put it on the table",
                  "remove the frame from the hanger")
  plan = ("grasp the frame", "lift it off the pegs", "put it on the table", "release it")
  waypoint_phases = (0, 0, 0, 1, 1, 2, 2, 3, 3)
  max_keyframes = 14
  recolourable = ("frame_top", "frame_bottom", "frame_left", "frame_right", "frame_picture",
                  "hanger_board")
  distractor_regions = (((0.36, 0.18), (0.64, 0.3)), ((0.68, 0.1), (0.76, 0.3)))
  objects = f"""
    <body name="frame" pos="0.5 -0.14 {HANG_Z}">
      <freejoint name="frame"/>
      {_frame()}
    </body>
    <body name="hanger" pos="0.5 -0.21 0">
      <geom name="hanger_board" type="box" size="{panda._fmt(BOARD)}"
            pos="0 {-BOARD[1]} {BOARD[2]}" rgba="0.85 0.83 0.78 1" {panda.WORLD}/>
      <geom name="hanger_foot" type="box" size="{BOARD[0]} 0.05 0.008" pos="0 {-BOARD[1]} 0.008"
            rgba="0.85 0.83 0.78 1" {panda.VISUAL}/>
      {_pegs()}
    </body>"""

  def __init__(self, mj_model):
    super().__init__(mj_model)
    self._frame = self.body("frame")
    self._frame_q = self.qadr("frame")
    self._frame_v = self.dofadr("frame")
    self._hanger = self.body("hanger")
    self._fingers = tuple(self.qadr(j) for j in panda.FINGER_JOINTS)
    self._tcp = int(mj_model.site("tcp").id)

  def randomise(self, data, layout, rng):
    k_hanger, k_frame = jax.random.split(rng)
    hanger = base.uniform(k_hanger, (0.48, -0.24, -0.3), (0.58, -0.18, 0.3))
    along = base.uniform(k_frame, 0.066, 0.074)
    layout = layout.place(self._hanger, jnp.array([hanger[0], hanger[1], 0.0]), hanger[2])
    rot = base.rot_z(hanger[2])
    pos = jnp.array([hanger[0], hanger[1], 0.0]) + rot @ jnp.array([0.0, along, HANG_Z])
    data = base.set_free_pose(data, self._frame_q, pos, base.yaw_quat(hanger[2]))
    return data, layout

  def _in_hanger(self, data, local):
    """World position of a point given in the hanger's frame."""
    return data.xpos[self._hanger] + data.xmat[self._hanger] @ local

  def success(self, data):
    pos, rot = data.xpos[self._frame], data.xmat[self._frame]
    # Vertical reach of the frame's outer box from its centre, in any orientation.
    reach = jnp.abs(rot[2]) @ jnp.array([FRAME_W, FRAME_D, FRAME_H])
    on_table = pos[2] - reach < 0.01
    below_peg = pos[2] + reach < PEG_Z - PEG_RADIUS
    speed = jnp.linalg.norm(data.qvel[self._frame_v:self._frame_v + 3])
    gap = data.qpos[self._fingers[0]] + data.qpos[self._fingers[1]]
    return on_table & below_peg & (speed < 0.05) & (gap > 2 * FRAME_D + 0.01)

  def waypoints(self, data):
    pos, rot = data.xpos[self._frame], data.xmat[self._frame]
    # Fingers close across the top bar (the frame's y axis: at gripper yaw 0 they open along
    # world y, across a frame at heading 0), at its middle; the TCP at the bar's centre line.
    grasp_rot = base.top_down(base.wrap_half_pi(base.yaw_of(rot)))
    grasp = pos + rot @ jnp.array([0.0, 0.0, FRAME_H - BAR])
    up = jnp.array([0.0, 0.0, 0.1])
    # Then move the frame (with its current offset in the hand) through hanger-frame targets:
    # lifted 2 cm off the pegs, pulled out past their tips, over the table spot, on the table.
    tcp_pos, tcp_rot = data.site_xpos[self._tcp], data.site_xmat[self._tcp]
    along = data.xmat[self._hanger].T @ (pos - data.xpos[self._hanger])  # in the hanger frame

    def holding(local):
      target = self._in_hanger(data, local)
      return base.placement_of_held_object(tcp_pos, tcp_rot, pos, target, 0.0)

    lifted = jnp.array([along[0], along[1], HANG_Z + 0.02])
    pulled = lifted.at[1].set(PEG_LEN + FRAME_D + 0.04)
    place = jnp.array([0.0, PLACE_Y, FRAME_H + 0.004])
    lift_pos, lift_rot = holding(lifted)
    pull_pos, pull_rot = holding(pulled)
    over_pos, over_rot = holding(place.at[2].set(HANG_Z + 0.02))
    place_pos, place_rot = holding(place)
    return base.stack_waypoints(
        (grasp + up, grasp_rot, 1.0),      # above the top bar, open
        (grasp, grasp_rot, 1.0),           # around it
        (grasp, grasp_rot, 0.0),           # close
        (lift_pos, lift_rot, 0.0),         # lift off the pegs
        (pull_pos, pull_rot, 0.0),         # pull it past their tips
        (over_pos, over_rot, 0.0),         # over the table spot
        (place_pos, place_rot, 0.0),       # down onto the table, upright
        (place_pos, place_rot, 1.0),       # release
        (place_pos + up, place_rot, 1.0))  # move up
