"""A Franka Emika Panda in MJCF, built from primitive geoms, and the scene builder.

The kinematic chain is the real Panda's (Franka's modified Denavit-Hartenberg table, Craig's
convention, ``T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)``):

    joint   a (m)     d (m)    alpha (rad)
      1     0         0.333    0
      2     0         0        -pi/2
      3     0         0.316     pi/2
      4     0.0825    0         pi/2
      5    -0.0825    0.384    -pi/2
      6     0         0         pi/2
      7     0.088     0         pi/2
  flange    0         0.107    0

Each MJCF body sits at the DH frame of its joint (body ``pos`` = ``(a, -d sin(alpha), d cos(alpha))``,
``quat`` = RotX(alpha)), so a test can check MuJoCo's forward kinematics against the table. The
hand is turned -45 degrees about the flange axis, as on the real robot, and the tool centre point
(site ``tcp``) is 0.1034 m past the flange, between the fingertips.

Geometry is capsules and boxes only: ``mjx.ray`` cannot render cylinders, and mesh geoms make
ray-cast rendering about 100x slower (DESIGN.md sections 5 and 6). Link masses are the real
robot's; inertias come from the geoms (MuJoCo's ``inertiafromgeom``), which is close enough with
gravity compensated (``gravcomp``) as the real controller does.

Contacts are limited to what a manipulation task needs, so that MJX stays fast: the arm links
collide with nothing; the hand and fingers collide with the table and with task objects; task
objects collide with the table, the gripper and each other. The collision classes below say this
with ``contype``/``conaffinity`` bits; a task picks one of them for each of its geoms.
"""

from __future__ import annotations

import numpy as np

#: Joint names, in qpos order: the seven arm joints, then the two finger slides.
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_left", "finger_right")

#: Joint limits of the Panda (rad), from Franka's datasheet.
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
#: Joint torque limits (N m) and velocity limits (rad/s).
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
QD_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])

#: Modified DH parameters (a, d, alpha) of joints 1-7, and the flange offset along z7.
DH = ((0.0, 0.333, 0.0), (0.0, 0.0, -np.pi / 2), (0.0, 0.316, np.pi / 2),
      (0.0825, 0.0, np.pi / 2), (-0.0825, 0.384, -np.pi / 2), (0.0, 0.0, np.pi / 2),
      (0.088, 0.0, np.pi / 2))
FLANGE = 0.107
#: Flange to tool centre point (m), between the fingertips of the Franka Hand.
TCP_OFFSET = 0.1034
#: Widest gripper opening (m); each finger slides 0..MAX_OPENING/2.
MAX_OPENING = 0.08

#: Home arm configuration (rad): the TCP 0.45 m in front of the base and 0.35 m above the table,
#: pointing straight down (q6 = q2 - q4), the fingers opening along the world y axis. q2 and q4
#: solved to 1e-7 m against MuJoCo's forward kinematics (the rounded -0.3 / -2.35 put the TCP 5 mm
#: off).
HOME_QPOS = np.array([0.0, -0.31101535, 0.0, -2.34742294, 0.0, 2.03640759, np.pi / 4])

#: Masses (kg) of link1..link7, the hand and each finger (Franka's published values).
LINK_MASSES = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)
HAND_MASS = 0.73
FINGER_MASS = 0.015

# Position servos: stiffness kp (N m/rad) per arm joint, with the real torque limits. Chosen so
# the arm tracks a keyframe over a few tenths of a second without oscillating at the timestep.
_KP = (4500.0, 4500.0, 3500.0, 3500.0, 1000.0, 1000.0, 500.0)
# Joint damping (N m s/rad). A saturated servo moves its joint at most at torque limit / damping:
# 87 / 80 = 1.1 rad/s for joints 1-2 (Franka's limit is 2.175 rad/s), so a keyframe that needs
# more than ~0.8 rad of the shoulder is not finished within one keyframe's 0.7 s. Halving it
# (Franka's velocity limits) was tried: the IK then tracks long keyframes to < 5 mm, but the
# harder accelerations shake the watering can in its grasp (water_plants' expert fell from
# 64/64 to 73/128), so the experts' dynamics are kept until they are re-tuned for it.
_DAMPING = (80.0, 80.0, 60.0, 60.0, 6.0, 6.0, 3.0)
# The gripper's servo acts on the mean finger position (a tendon): 70 N is the Franka Hand's
# continuous grasp force.
_GRIP_KP = 1000.0
_GRIP_FORCE = 70.0

#: Physics options: the timestep (s) and a small Newton solver budget keep MJX fast; implicitfast
#: integration keeps the stiff servos stable at this timestep.
TIMESTEP = 0.004
SOLVER_ITERATIONS = 4
LS_ITERATIONS = 8

# Collision classes as MJCF attributes (contype/conaffinity bits: 1 world, 2 gripper, 4 object,
# 8 articulated part). Two geoms touch if one's contype shares a bit with the other's conaffinity.
#: The table and static fixtures that free objects and the gripper can rest on or bump into.
WORLD = 'contype="1" conaffinity="0"'
#: The hand and fingers.
GRIPPER = 'contype="2" conaffinity="1"'
#: Free objects: touch the world, the gripper and each other.
OBJECT = 'contype="4" conaffinity="7"'
#: Moving parts of articulated fixtures (lids, doors): touch only the gripper. Their joint limits,
#: not contacts, stop them at the closed position, which saves many contact pairs.
ARTICULATED = 'contype="8" conaffinity="2"'
#: Visual only: rendered, never in contact.
VISUAL = 'contype="0" conaffinity="0"'

#: Cameras in every scene: a front view of the workspace and one on the hand.
CAMERAS = ("front", "wrist")
#: Where the front camera sits and what it looks at (m, world frame): in front of the robot and a
#: little to its left, so that lids and doors opening towards or away from the robot show depth.
FRONT_CAMERA_POS = (1.0, 0.3, 0.55)
FRONT_CAMERA_TARGET = (0.5, 0.0, 0.08)
FRONT_CAMERA_FOVY = 45.0

#: Region of the table where task objects go (m, world frame): x in [0.3, 0.7], y in [-0.3, 0.3].
WORKSPACE = ((0.3, -0.3), (0.7, 0.3))


def _fmt(values) -> str:
  return " ".join(f"{float(v):.6g}" for v in values)


def _dh_body_frame(a: float, d: float, alpha: float) -> tuple[str, str]:
  """MJCF pos and quat of a body at the DH frame (a, d, alpha) of its parent."""
  pos = (a, -d * np.sin(alpha), d * np.cos(alpha))
  quat = (np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0)
  return _fmt(np.where(np.abs(pos) < 1e-12, 0.0, pos)), _fmt(quat)


def _capsule(fromto, radius, mass, rgba="0.92 0.92 0.94 1") -> str:
  return (f'<geom type="capsule" fromto="{_fmt(fromto)}" size="{radius}" mass="{mass:.4g}" '
          f'rgba="{rgba}" {VISUAL}/>')


# Capsules (fromto in the link's own frame, radius) approximating each link's silhouette; the
# link's mass is split evenly between them.
_LINK_GEOMS = (
    ((0, 0, -0.19, 0, 0, -0.06, 0.06),),  # link1: the column above the base
    ((0, 0, -0.06, 0, 0, 0.06, 0.06), (0, 0, 0, 0, -0.15, 0, 0.055)),  # shoulder + upper arm
    ((0, 0, -0.15, 0, 0, 0, 0.055),),  # link3: upper arm up to the elbow
    ((0, 0, -0.055, 0, 0, 0.055, 0.055), (0, 0, 0, -0.07, 0.1, 0, 0.05)),  # elbow + forearm root
    ((0, 0, -0.28, 0, 0, -0.03, 0.05),),  # link5: forearm
    ((0, 0, -0.045, 0, 0, 0.045, 0.045), (0, 0, 0, 0.088, 0, 0, 0.045)),  # wrist
    ((0, 0, -0.03, 0, 0, 0.07, 0.04),),  # link7: the flange end
)


def _arm_body(i: int, inner: str) -> str:
  """Body of link i (1-based) around ``inner`` (the next link)."""
  a, d, alpha = DH[i - 1]
  pos, quat = _dh_body_frame(a, d, alpha)
  geoms = _LINK_GEOMS[i - 1]
  mass = LINK_MASSES[i - 1] / len(geoms)
  geom_xml = "".join(_capsule(g[:6], g[6], mass) for g in geoms)
  j = i - 1
  return (f'<body name="link{i}" pos="{pos}" quat="{quat}" gravcomp="1">'
          f'<joint name="joint{i}" range="{Q_MIN[j]} {Q_MAX[j]}" damping="{_DAMPING[j]}"/>'
          f"{geom_xml}{inner}</body>")


def _hand_body() -> str:
  """The Franka Hand on the flange: palm box, two finger pads, the TCP site and wrist camera."""
  half = MAX_OPENING / 2
  # Finger pads: boxes whose inner faces meet at y = 0 when closed; each slides 0..half outwards.
  pad = 'type="box" size="0.009 0.008 0.027" friction="1.5 0.01 0.001"'
  fingers = "".join(
      f'<body name="{name}" pos="0 0 0.0584" gravcomp="1">'
      f'<joint name="{name}" type="slide" axis="0 {sign} 0" range="0 {half}" damping="5" '
      f'armature="0.05"/>'
      f'<geom name="{name}_pad" {pad} pos="0 {sign * 0.008} 0.027" mass="{FINGER_MASS}" '
      f'rgba="0.25 0.25 0.27 1" {GRIPPER}/></body>'
      for name, sign in zip(FINGER_JOINTS, (1, -1)))
  # The wrist camera looks along the fingers (MuJoCo cameras look down their -z axis).
  return (f'<body name="hand" pos="0 0 {FLANGE}" quat="{_fmt((np.cos(-np.pi / 8), 0, 0, np.sin(-np.pi / 8)))}" '
          f'gravcomp="1">'
          f'<geom name="palm" type="box" size="0.022 0.095 0.026" pos="0 0 0.03" mass="{HAND_MASS}" '
          f'rgba="0.92 0.92 0.94 1" {GRIPPER}/>'
          f'<site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0"/>'
          f'<camera name="wrist" pos="0.06 0 0.02" xyaxes="0 1 0 1 0 0" fovy="70"/>'
          f"{fingers}</body>")


def robot_xml() -> dict[str, str]:
  """MJCF fragments of the Panda: ``worldbody`` (the arm on a base at the origin) and ``extra``
  (the finger coupling, the gripper tendon and the actuators)."""
  inner = _hand_body()
  for i in range(7, 0, -1):
    inner = _arm_body(i, inner)
  base = ('<body name="link0">'
          '<geom type="capsule" fromto="0 0 0.06 0 0 0.13" size="0.065" rgba="0.92 0.92 0.94 1" '
          f'{VISUAL}/>{inner}</body>')
  arm_actuators = "".join(
      f'<position name="actuator{i + 1}" joint="joint{i + 1}" kp="{_KP[i]}" '
      f'ctrlrange="{Q_MIN[i]} {Q_MAX[i]}" forcerange="{-TAU_MAX[i]} {TAU_MAX[i]}"/>'
      for i in range(7))
  half = MAX_OPENING / 2
  extra = (
      # The two fingers move together: an equality keeps them equal, the servo drives their mean.
      f'<equality><joint joint1="{FINGER_JOINTS[0]}" joint2="{FINGER_JOINTS[1]}" '
      'solref="0.01 1" solimp="0.95 0.99 0.001"/></equality>'
      f'<tendon><fixed name="grip"><joint joint="{FINGER_JOINTS[0]}" coef="0.5"/>'
      f'<joint joint="{FINGER_JOINTS[1]}" coef="0.5"/></fixed></tendon>'
      f"<actuator>{arm_actuators}"
      f'<position name="gripper" tendon="grip" kp="{_GRIP_KP}" ctrlrange="0 {half}" '
      f'forcerange="{-_GRIP_FORCE} {_GRIP_FORCE}"/></actuator>')
  return {"worldbody": base, "extra": extra}


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
  """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` (MuJoCo looks down -z)."""
  pos, target, up = (np.asarray(v, np.float64) for v in (pos, target, up))
  forward = target - pos
  forward /= np.linalg.norm(forward)
  x = np.cross(forward, up)
  x /= np.linalg.norm(x)
  y = np.cross(x, forward)
  return _fmt(np.concatenate([x, y]))


def distractor_xml(i: int) -> str:
  """A visual-only distractor body, placed on the table by ``reset`` (parked below it here)."""
  shapes = ('type="box" size="0.025 0.025 0.025"', 'type="sphere" size="0.03"',
            'type="capsule" size="0.02 0.03"', 'type="box" size="0.04 0.015 0.02"')
  return (f'<body name="distractor{i}" pos="0 0 -1">'
          f'<geom name="distractor{i}" {shapes[i % len(shapes)]} rgba="0.5 0.5 0.5 1" {VISUAL}/>'
          "</body>")


def build_scene(objects: str = "", *, extra: str = "", assets: str = "", num_distractors: int = 0,
                name: str = "scene") -> str:
  """One MJCF string: the Panda on a table, lights, the cameras and a task's objects.

  Args:
    objects: MJCF bodies/geoms of the task, placed in ``<worldbody>``.
    extra: top-level MJCF elements of the task (``<equality>``, ``<tendon>``, ``<contact>``...).
    assets: ``<asset>`` children of the task (materials, textures).
    num_distractors: visual distractor bodies to add (``distractor0..``), moved by ``reset``.
    name: the model name.

  Returns:
    An MJCF document for ``mujoco.MjModel.from_xml_string``. The table top is the plane z = 0,
    the robot base stands at the origin facing +x.
  """
  robot = robot_xml()
  distractors = "".join(distractor_xml(i) for i in range(num_distractors))
  front = look_at_xyaxes(FRONT_CAMERA_POS, FRONT_CAMERA_TARGET)
  return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true" inertiafromgeom="true"/>
  <option timestep="{TIMESTEP}" iterations="{SOLVER_ITERATIONS}" ls_iterations="{LS_ITERATIONS}"
          integrator="implicitfast" cone="pyramidal"/>
  <default><joint armature="0.1"/><geom solref="0.01 1"/></default>
  <visual><global offwidth="640" offheight="640"/></visual>
  <asset>{assets}</asset>
  <worldbody>
    <light name="key" pos="0.6 0.4 1.6" dir="-0.2 -0.2 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <light name="fill" pos="1.5 -0.5 1.0" dir="-1 0.3 -0.6" directional="true" diffuse="0.3 0.3 0.3"/>
    <geom name="table" type="plane" size="0.8 0.7 0.05" pos="0.35 0 0" rgba="0.62 0.5 0.38 1" {WORLD}/>
    <camera name="front" pos="{_fmt(FRONT_CAMERA_POS)}" xyaxes="{front}" fovy="{FRONT_CAMERA_FOVY}"/>
    {robot["worldbody"]}
    {objects}
    {distractors}
  </worldbody>
  {robot["extra"]}
  {extra}
</mujoco>
"""
