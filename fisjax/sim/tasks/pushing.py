"""Pushing with the closed gripper: where to put the TCP so the finger pads touch a surface.

The articulated tasks (close_laptop_lid, toilet_seat_down, close_fridge) and sweep_to_dustpan
push with the closed fingers. With the gripper closed, the two finger pads form one block in the
TCP frame (x along the palm's thin side, y along the opening direction, z along the fingers,
pointing away from the hand):

    x in [-0.009, 0.009] m,  y in [-0.016, 0.016] m,  z in [-0.045, 0.009] m

(the TCP sits 9 mm above the fingertips; the pads are 5.4 cm long). The palm is 4.7 cm further
up the fingers and much wider (19 cm along y), so a push is planned with the pads below it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: Closed finger pads in the TCP frame (m): half width along x, half width along y, extent past
#: the TCP along +z (the fingertips) and back along -z (the pad tops).
PAD_HALF_X, PAD_HALF_Y, PAD_TIP, PAD_TOP = 0.009, 0.016, 0.009, 0.045


def pad_support(direction_tcp: jax.Array) -> jax.Array:
  """How far (m) the closed pads reach from the TCP along a unit direction [3] (TCP frame).

  This is the support function of the pad block: a plane with unit normal ``n`` (world) is just
  touched by the pads when the TCP is ``pad_support(R_tcp^T (-n))`` off the plane along ``n``.
  """
  d = direction_tcp
  along_z = jnp.where(d[2] > 0, PAD_TIP * d[2], -PAD_TOP * d[2])
  return PAD_HALF_X * jnp.abs(d[0]) + PAD_HALF_Y * jnp.abs(d[1]) + along_z


def flap_axes(angle: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Directions [3] of a flap hinged about the fixture's -y axis, open by ``angle`` (rad).

  Closed (angle 0), the flap lies flat and extends from its hinge along the fixture's +x; opening
  turns it up about -y. Returns ``along`` (from the hinge to the free edge) and ``normal`` (the
  outer face's normal, +z when closed), both in the fixture frame.
  """
  c, s = jnp.cos(angle), jnp.sin(angle)
  return jnp.stack([c, 0.0 * c, s]), jnp.stack([-s, 0.0 * c, c])


def door_axes(angle: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Directions [3] of a door hinged about the fixture's -z axis, open by ``angle`` (rad).

  Closed, the door extends from its hinge along the fixture's +y with its outer face towards +x;
  opening swings the free edge out towards +x. Returns ``along`` and the outer ``normal``.
  """
  c, s = jnp.cos(angle), jnp.sin(angle)
  return jnp.stack([s, c, 0.0 * c]), jnp.stack([c, -s, 0.0 * c])


def off_face(point: jax.Array, normal: jax.Array, tcp_rot: jax.Array,
             clearance: jax.Array) -> jax.Array:
  """TCP position [3] (world) with the closed pads ``clearance`` metres off a face.

  Args:
    point: [3] a point on the face (m, world).
    normal: [3] the face's outward unit normal (world), pointing to the side the pads are on.
    tcp_rot: [3, 3] the TCP rotation the gripper will have there (world from TCP).
    clearance: gap between the pads and the face's plane (m); negative presses into it.
  """
  return point + (pad_support(tcp_rot.T @ -normal) + clearance) * normal


def behind_flap(frame_pos: jax.Array, frame_rot: jax.Array, hinge, push_at: float,
                thickness: float, angle: jax.Array, tcp_rot: jax.Array,
                clearance: jax.Array) -> jax.Array:
  """TCP position [3] (world) with the closed pads ``clearance`` off a flap's outer face.

  The flap (see :func:`flap_axes`) is hinged at ``hinge`` [3] (fixture frame, on its inner face),
  ``thickness`` m thick, open by ``angle``; the pads touch its outer face ``push_at`` m from the
  hinge. ``frame_pos`` [3] / ``frame_rot`` [3, 3] place the fixture in the world.
  """
  along, normal = flap_axes(angle)
  local = jnp.asarray(hinge, jnp.float32) + push_at * along + thickness * normal
  return off_face(frame_pos + frame_rot @ local, frame_rot @ normal, tcp_rot, clearance)
