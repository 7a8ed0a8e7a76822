"""Open X-Embodiment and DROID by name: feature mappings and the named training mixtures.

Every mapping gives the layout OpenVLA (prismatic/vla/datasets/rlds/oxe) trains on, written
here in NumPy from the datasets' published feature specs:

- action, 7: end-effector delta xyz (m) + delta roll/pitch/yaw (rad) + gripper, 1 = open and
  0 = closed (fisjax's convention; a relative gripper command, +1 close / -1 open, is turned
  into the absolute state it leaves the gripper in).
- state, 8 (OpenVLA's encodings, so that one mixture has one state size; use
  ``config.model.state_dim = 8``): ``POS_EULER`` EE xyz + rpy + 0 + gripper; ``POS_QUAT`` EE
  xyz + quaternion + gripper; ``JOINT`` joints (zero-padded to 7) + gripper; zeros where the
  dataset has none.
- cameras: ``front`` the primary third-person view, ``secondary`` another one, ``wrist``.

Use one by its name (``mapping="fractal20220817_data"``), or a whole mixture::

    --config.data.mixture=oxe_magic_soup --config.data.mixture_data_dir=/path/to/oxe

which expands to one ``config.data.datasets`` entry per member, with the mixture's weight,
each under ``data_dir/<name>/<version>`` (the folders ``gsutil`` copies from
``gs://gresearch/robotics``).
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from typing import Any

import numpy as np

from fisjax.data.mappings import MAPPINGS, FeatureMapping

STATE_DIM = 8
ACTION_DIM = 7


# -- gripper conventions ---------------------------------------------------------------------

def rel2abs_gripper(command: np.ndarray) -> np.ndarray:
  """[T] relative gripper commands (+1 close, -1 open, ~0 no change) -> [T] absolute, 1 = open.

  Each step gets the state the gripper is in after that step's command; before the first
  command it is in the opposite state of that command (a first "close" means it was open),
  and open where there is no command at all (OpenVLA's ``rel2abs_gripper_actions``).
  """
  command = np.asarray(command, np.float64).reshape(-1)
  signed = np.where(command < -0.1, 1.0, np.where(command > 0.1, -1.0, 0.0))  # +1 open
  nonzero = np.flatnonzero(signed)
  state = -signed[nonzero[0]] if nonzero.size else 1.0
  out = np.empty_like(signed)
  for t, s in enumerate(signed):
    state = s if s != 0 else state
    out[t] = state
  return (out / 2 + 0.5).astype(np.float32)


def binarize_gripper(opening: np.ndarray) -> np.ndarray:
  """[T] continuous gripper opening (1 open, 0 closed) -> [T] in {0, 1}: a value between 0.05
  and 0.95 (mid-motion) takes the value the gripper reaches next (OpenVLA's rule)."""
  opening = np.asarray(opening, np.float64).reshape(-1)
  out = np.empty_like(opening)
  carry = opening[-1] if opening.size else 0.0
  for t in range(opening.size - 1, -1, -1):
    if opening[t] > 0.95 or opening[t] < 0.05:
      carry = float(opening[t] > 0.95)
    out[t] = carry
  return out.astype(np.float32)


# -- state and action transforms (each of per-step arrays [T, D_raw] -> [T, D]) --------------

def _cat(*parts) -> np.ndarray:
  return np.concatenate([np.asarray(p, np.float32).reshape(len(p), -1) for p in parts], axis=1)


def _zeros(x, n):
  return np.zeros((len(x), n), np.float32)


def euler_pad_gripper(state: np.ndarray) -> np.ndarray:
  """[T, 7] EE xyz + rpy + gripper -> [T, 8] ``POS_EULER``: xyz + rpy + 0 + gripper."""
  return _cat(state[:, :6], _zeros(state, 1), state[:, 6:7])


def _joints_gripper(joints: np.ndarray, gripper: np.ndarray | None) -> np.ndarray:
  joints = np.asarray(joints, np.float32)[:, :7]
  padded = _cat(joints, _zeros(joints, 7 - joints.shape[1]))
  return _cat(padded, _zeros(joints, 1) if gripper is None else gripper)


def rt1_action(action: np.ndarray) -> np.ndarray:
  """[T, 7] world_vector + rotation_delta + gripper_closedness_action -> EE delta, 1 = open."""
  return _cat(action[:, :6], rel2abs_gripper(action[:, 6]))


def bridge_oxe_action(action: np.ndarray) -> np.ndarray:
  """[T, 7] world_vector + rotation_delta + open_gripper (bool, 1 open): as it is, float."""
  return _cat(action[:, :6], action[:, 6:7])


def bridge_orig_action(action: np.ndarray) -> np.ndarray:
  """[T, 7] EE delta + continuous gripper opening -> gripper binarised (1 open)."""
  return _cat(action[:, :6], binarize_gripper(action[:, 6]))


def taco_play_state(robot_obs: np.ndarray) -> np.ndarray:
  """[T, 15] robot_obs (EE xyz, rpy, gripper width, joints 7, gripper action) -> POS_EULER."""
  return _cat(robot_obs[:, :6], _zeros(robot_obs, 1), robot_obs[:, 7:8])


def taco_play_action(action: np.ndarray) -> np.ndarray:
  """[T, 7] rel_actions_world (gripper -1 close / +1 open) -> gripper clipped to {0, 1}."""
  return _cat(action[:, :6], np.clip(action[:, 6:7], 0, 1))


def jaco_play_state(pose: np.ndarray) -> np.ndarray:
  """[T, 7] end_effector_cartesian_pos -> its first 6 + 0 + its last (the gripper)."""
  return _cat(pose[:, :6], _zeros(pose, 1), pose[:, 6:7])


def jaco_play_action(action: np.ndarray) -> np.ndarray:
  """[T, 4] world_vector + gripper_closedness_action -> xyz delta, no rotation, 1 = open."""
  return _cat(action[:, :3], _zeros(action, 3), rel2abs_gripper(action[:, 3]))


def language_table_state(xy: np.ndarray) -> np.ndarray:
  """[T, 2] effector_translation -> [T, 8] (x, y, then zeros)."""
  return _cat(xy, _zeros(xy, STATE_DIM - 2))


def language_table_action(action: np.ndarray) -> np.ndarray:
  """[T, 2] planar xy delta -> [T, 7] (dx, dy, 0, 0, 0, 0, 1): no z, no rotation, open."""
  return _cat(action, _zeros(action, 4), np.ones((len(action), 1), np.float32))


def language_table_text(codes: Any) -> list[str]:
  """Per-step int32 [512] unicode code points, zero-padded -> the instruction strings."""
  out = []
  for row in np.asarray(codes).reshape(len(codes), -1):
    end = np.flatnonzero(row == 0)
    row = row[:end[0]] if end.size else row
    out.append("".join(chr(int(c)) for c in row))
  return out


def droid_state(state: np.ndarray) -> np.ndarray:
  """[T, 7] cartesian_position (xyz + euler) + gripper_position -> POS_EULER padding."""
  return _cat(state[:, :6], _zeros(state, 1), state[:, 6:7])


def droid_action(action: np.ndarray) -> np.ndarray:
  """[T, 7] action_dict cartesian_velocity + gripper_position (1 = closed) -> 1 = open."""
  return _cat(action[:, :6], 1.0 - action[:, 6:7])


def joint_state(state: np.ndarray) -> np.ndarray:
  """[T, J + 1] joints then gripper -> [T, 8] ``JOINT``."""
  return _joints_gripper(state[:, :-1], state[:, -1:])


def joints_only_state(state: np.ndarray) -> np.ndarray:
  """[T, J] joints (no gripper in the state) -> [T, 8] ``JOINT`` with gripper 0."""
  return _joints_gripper(state, None)


def euler_from_quaternion(q: np.ndarray) -> np.ndarray:
  """[T, 4] quaternions (x, y, z, w) -> [T, 3] roll, pitch, yaw (rad) with R = Rz Ry Rx."""
  q = np.asarray(q, np.float64)
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
  roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
  pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
  yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
  return np.stack([roll, pitch, yaw], axis=1).astype(np.float32)


def no_state(values: np.ndarray) -> np.ndarray:
  """Any per-step feature [T, ...] -> [T, 8] zeros: the dataset has no proprioception."""
  return np.zeros((len(values), STATE_DIM), np.float32)


def delta_open_gripper(action: np.ndarray) -> np.ndarray:
  """[T, 7] EE delta + gripper 1 = closed -> gripper 1 = open (``1 - g``)."""
  return _cat(action[:, :6], 1.0 - action[:, 6:7])


def delta_open_gripper_clipped(action: np.ndarray) -> np.ndarray:
  """[T, 7] EE delta + gripper (1 = closed, -1 or 0 = open) -> ``1 - clip(g, 0, 1)``."""
  return _cat(action[:, :6], 1.0 - np.clip(action[:, 6:7], 0, 1))


def rt1_closed_action(action: np.ndarray) -> np.ndarray:
  """[T, 7] world_vector + rotation_delta + gripper_closedness (absolute, 1 = closed)."""
  return _cat(action[:, :6], 1.0 - np.clip(action[:, 6:7], 0, 1))


def no_gripper_action(action: np.ndarray) -> np.ndarray:
  """[T, 6] world_vector + rotation_delta, no gripper command -> gripper 0 (OpenVLA's)."""
  return _cat(action[:, :6], _zeros(action, 1))


def quat_action(action: np.ndarray) -> np.ndarray:
  """[T, 8] xyz + quaternion delta + gripper 1 = closed -> xyz + rpy + ``1 - clip(g)``."""
  return _cat(action[:, :3], euler_from_quaternion(action[:, 3:7]),
              1.0 - np.clip(action[:, 7:8], 0, 1))


def quat_action_open(action: np.ndarray) -> np.ndarray:
  """[T, 8] xyz + quaternion delta + gripper already 1 = open -> xyz + rpy + gripper."""
  return _cat(action[:, :3], euler_from_quaternion(action[:, 3:7]), action[:, 7:8])


def drop_last(action: np.ndarray) -> np.ndarray:
  """[T, 8] -> [T, 7]: the last entry (a terminate flag) dropped."""
  return np.asarray(action[:, :7], np.float32)


def hydra_state(state: np.ndarray) -> np.ndarray:
  """[T, 27] -> POS_EULER from EE xyz (0:3), rpy (7:10) and the gripper (-3)."""
  return _cat(state[:, :3], state[:, 7:10], _zeros(state, 1), state[:, -3:-2])


def first8_state(state: np.ndarray) -> np.ndarray:
  """[T, >= 8] -> its first 8 (7 joints + gripper, or xyz + quaternion + gripper)."""
  return np.asarray(state[:, :8], np.float32)


def furniture_state(state: np.ndarray) -> np.ndarray:
  """[T, 35] -> POS_QUAT: EE xyz + quaternion (0:7) + the gripper (last)."""
  return _cat(state[:, :7], state[:, -1:])


def fanuc_state(state: np.ndarray) -> np.ndarray:
  """[T, 13] -> JOINT: 6 joints (0:6), 0, gripper (6)."""
  return _cat(state[:, :6], _zeros(state, 1), state[:, 6:7])


def fanuc_action(action_and_state: np.ndarray) -> np.ndarray:
  """[T, 6 + 13] EE delta + the state -> gripper 1 - its state's gripper (6) (OpenVLA's)."""
  return _cat(action_and_state[:, :6], 1.0 - action_and_state[:, 12:13])


def stretch_state(state: np.ndarray) -> np.ndarray:
  """[T, 4] xyz + gripper -> POS_EULER with zero rotation."""
  return _cat(state[:, :3], _zeros(state, 4), state[:, -1:])


def state_pad(state: np.ndarray) -> np.ndarray:
  """[T, 7] -> [T, 8]: a zero appended (OpenVLA's ``None`` gripper)."""
  return _cat(state, _zeros(state, 1))


# -- mappings ----------------------------------------------------------------------------------

_OBS, _ACT = "steps/observation/", "steps/action/"
_NLI = _OBS + "natural_language_instruction"

OXE_MAPPINGS: dict[str, FeatureMapping] = {
    # RT-1 robot (Google): one 256x320 camera, EE pose as xyz + quaternion.
    "fractal20220817_data": FeatureMapping(
        images={"front": _OBS + "image"},
        state=(_OBS + "base_pose_tool_reached", _OBS + "gripper_closed"),
        action=(_ACT + "world_vector", _ACT + "rotation_delta",
                _ACT + "gripper_closedness_action"),
        action_transform=rt1_action, language=_NLI),
    # QT-Opt's KUKA data: the RT-1 action layout; its state features are zlib-encoded and
    # named with a "/" inside one key (the reader resolves it).
    "kuka": FeatureMapping(
        images={"front": _OBS + "image"},
        state=(_OBS + "clip_function_input/base_pose_tool_reached", _OBS + "gripper_closed"),
        action=(_ACT + "world_vector", _ACT + "rotation_delta",
                _ACT + "gripper_closedness_action"),
        action_transform=rt1_action, language=_NLI),
    # BridgeData V2 as in the Open X-Embodiment bucket (the project's own release: bridge_orig).
    "bridge_oxe": FeatureMapping(
        images={"front": _OBS + "image"}, state=_OBS + "state",
        state_transform=euler_pad_gripper,
        action=(_ACT + "world_vector", _ACT + "rotation_delta", _ACT + "open_gripper"),
        action_transform=bridge_oxe_action, language=_NLI),
    # BridgeData V2, the project's own release (OpenVLA's "bridge_orig"): 4 cameras, 256x256.
    "bridge_orig": FeatureMapping(
        images={"front": _OBS + "image_0", "secondary": _OBS + "image_1"},
        state=_OBS + "state", state_transform=euler_pad_gripper,
        action="steps/action", action_transform=bridge_orig_action,
        language="steps/language_instruction"),
    "taco_play": FeatureMapping(
        images={"front": _OBS + "rgb_static", "wrist": _OBS + "rgb_gripper"},
        state=_OBS + "robot_obs", state_transform=taco_play_state,
        action=_ACT + "rel_actions_world", action_transform=taco_play_action, language=_NLI),
    "jaco_play": FeatureMapping(
        images={"front": _OBS + "image", "wrist": _OBS + "image_wrist"},
        state=_OBS + "end_effector_cartesian_pos", state_transform=jaco_play_state,
        action=(_ACT + "world_vector", _ACT + "gripper_closedness_action"),
        action_transform=jaco_play_action, language=_NLI),
    "language_table": FeatureMapping(
        images={"front": _OBS + "rgb"},
        state=_OBS + "effector_translation", state_transform=language_table_state,
        action="steps/action", action_transform=language_table_action,
        language=_OBS + "instruction", language_transform=language_table_text),
    # DROID (1.0.0): two exterior cameras and a wrist camera, 180x320; float64 vectors.
    "droid": FeatureMapping(
        images={"front": _OBS + "exterior_image_1_left",
                "secondary": _OBS + "exterior_image_2_left",
                "wrist": _OBS + "wrist_image_left"},
        state=(_OBS + "cartesian_position", _OBS + "gripper_position"),
        state_transform=droid_state,
        action=("steps/action_dict/cartesian_velocity", "steps/action_dict/gripper_position"),
        action_transform=droid_action, language="steps/language_instruction"),
}

_WV, _RD = _ACT + "world_vector", _ACT + "rotation_delta"
_LANG = "steps/language_instruction"


def _external(images, state, state_transform, action_transform, action="steps/action"):
  """The common layout of the "converted externally to RLDS" datasets."""
  return FeatureMapping(images=images, state=state, state_transform=state_transform,
                        action=action, action_transform=action_transform, language=_LANG)


_IW = {"front": _OBS + "image", "wrist": _OBS + "wrist_image"}
OXE_MAPPINGS.update({
    "berkeley_cable_routing": FeatureMapping(
        images={"front": _OBS + "image", "secondary": _OBS + "top_image",
                "wrist": _OBS + "wrist45_image"},
        state=_OBS + "robot_state", state_transform=state_pad,
        action=(_WV, _RD), action_transform=no_gripper_action, language=_NLI),
    "roboturk": FeatureMapping(
        images={"front": _OBS + "front_rgb"}, state=_WV, state_transform=no_state,
        action=(_WV, _RD, _ACT + "gripper_closedness_action"),
        action_transform=rt1_closed_action, language=_NLI),
    "viola": FeatureMapping(
        images={"front": _OBS + "agentview_rgb", "wrist": _OBS + "eye_in_hand_rgb"},
        state=(_OBS + "joint_states", _OBS + "gripper_states"),
        action=(_WV, _RD, _ACT + "gripper_closedness_action"),
        action_transform=rt1_closed_action, language=_NLI),
    "toto": FeatureMapping(
        images={"front": _OBS + "image"}, state=_OBS + "state", state_transform=state_pad,
        action=(_WV, _RD, _ACT + "open_gripper"), action_transform=bridge_oxe_action,
        language=_NLI),
    "stanford_hydra_dataset_converted_externally_to_rlds": _external(
        _IW, _OBS + "state", hydra_state, delta_open_gripper),
    "austin_buds_dataset_converted_externally_to_rlds": _external(
        _IW, _OBS + "state", first8_state, delta_open_gripper_clipped),
    "furniture_bench_dataset_converted_externally_to_rlds": _external(
        _IW, _OBS + "state", furniture_state, quat_action),
    "ucsd_kitchen_dataset_converted_externally_to_rlds": _external(
        {"front": _OBS + "image"}, _OBS + "state", joints_only_state, drop_last),
    "austin_sailor_dataset_converted_externally_to_rlds": _external(
        _IW, _OBS + "state", first8_state, delta_open_gripper_clipped),
    "austin_sirius_dataset_converted_externally_to_rlds": _external(
        _IW, _OBS + "state", first8_state, delta_open_gripper_clipped),
    "dlr_edan_shared_control_converted_externally_to_rlds": _external(
        {"front": _OBS + "image"}, _OBS + "state", state_pad, delta_open_gripper),
    "iamlab_cmu_pickup_insert_converted_externally_to_rlds": _external(
        _IW, _OBS + "state", first8_state, quat_action_open),
    "utaustin_mutex": _external(_IW, _OBS + "state", first8_state, delta_open_gripper_clipped),
    "berkeley_fanuc_manipulation": _external(
        _IW, _OBS + "state", fanuc_state, fanuc_action,
        action=("steps/action", _OBS + "state")),
    "cmu_stretch": _external({"front": _OBS + "image"}, _OBS + "state", stretch_state,
                             drop_last),
})
for _name, _mapping in OXE_MAPPINGS.items():
  MAPPINGS.setdefault(_name, _mapping)

# The names -> the OXE folder names.
ALIASES = {
    "fractal": "fractal20220817_data", "bridge": "bridge_orig",
    "stanford_hydra": "stanford_hydra_dataset_converted_externally_to_rlds",
    "austin_buds": "austin_buds_dataset_converted_externally_to_rlds",
    "furniture_bench": "furniture_bench_dataset_converted_externally_to_rlds",
    "ucsd_kitchen": "ucsd_kitchen_dataset_converted_externally_to_rlds",
    "austin_sailor": "austin_sailor_dataset_converted_externally_to_rlds",
    "austin_sirius": "austin_sirius_dataset_converted_externally_to_rlds",
    "dlr_edan": "dlr_edan_shared_control_converted_externally_to_rlds",
    "iamlab_cmu": "iamlab_cmu_pickup_insert_converted_externally_to_rlds",
    "berkeley_fanuc": "berkeley_fanuc_manipulation",
}

# -- mixtures: (OXE folder name, sampling weight) ------------------------------------------------

# OpenVLA's "Open X Magic Soup" (prismatic/vla/datasets/rlds/oxe/mixtures.py).
OXE_MAGIC_SOUP = (
    ("fractal20220817_data", 0.54087122203), ("kuka", 0.8341046294), ("bridge_orig", 1.0),
    ("taco_play", 2.0), ("jaco_play", 1.0), ("berkeley_cable_routing", 1.0),
    ("roboturk", 2.0), ("viola", 2.0), ("berkeley_autolab_ur5", 2.0), ("toto", 1.0),
    ("language_table", 0.1), ("stanford_hydra_dataset_converted_externally_to_rlds", 2.0),
    ("austin_buds_dataset_converted_externally_to_rlds", 1.0),
    ("nyu_franka_play_dataset_converted_externally_to_rlds", 3.0),
    ("furniture_bench_dataset_converted_externally_to_rlds", 0.1),
    ("ucsd_kitchen_dataset_converted_externally_to_rlds", 2.0),
    ("austin_sailor_dataset_converted_externally_to_rlds", 1.0),
    ("austin_sirius_dataset_converted_externally_to_rlds", 1.0),
    ("dlr_edan_shared_control_converted_externally_to_rlds", 1.0),
    ("iamlab_cmu_pickup_insert_converted_externally_to_rlds", 1.0),
    ("utaustin_mutex", 1.0), ("berkeley_fanuc_manipulation", 2.0), ("cmu_stretch", 1.0),
)
# OpenVLA's Magic Soup++: the above, plus BC-Z, FMB, DobbE and DROID.
OXE_MAGIC_SOUP_PLUS = OXE_MAGIC_SOUP + (
    ("bc_z", 0.2), ("fmb_dataset", 1.0), ("dobbe", 0.2), ("droid", 0.06))
# The FiS paper's pretraining mixture (appendix table "dataset name and sampling weight"), the
# Open X-Embodiment and DROID part of it; RoboMIND, RDT's data and QUT are not RLDS in the OXE
# bucket and are left to the user. Weights in per cent of samples.
FIS_PRETRAIN = (
    ("fractal20220817_data", 6.8), ("kuka", 10.5), ("bridge_oxe", 4.9), ("taco_play", 2.5),
    ("jaco_play", 0.4), ("berkeley_cable_routing", 0.2), ("roboturk", 2.0), ("viola", 0.8),
    ("berkeley_autolab_ur5", 1.0), ("toto", 1.7), ("language_table", 3.7),
    ("stanford_hydra_dataset_converted_externally_to_rlds", 3.8),
    ("austin_buds_dataset_converted_externally_to_rlds", 1.8),
    ("nyu_franka_play_dataset_converted_externally_to_rlds", 0.7),
    ("furniture_bench_dataset_converted_externally_to_rlds", 2.1),
    ("ucsd_kitchen_dataset_converted_externally_to_rlds", 0.05),
    ("austin_sailor_dataset_converted_externally_to_rlds", 1.9),
    ("austin_sirius_dataset_converted_externally_to_rlds", 1.5),
    ("dlr_edan_shared_control_converted_externally_to_rlds", 0.05),
    ("iamlab_cmu_pickup_insert_converted_externally_to_rlds", 0.7), ("utaustin_mutex", 1.9),
    ("berkeley_fanuc_manipulation", 0.6), ("cmu_stretch", 0.1), ("bc_z", 6.3),
    ("fmb_dataset", 6.0), ("dobbe", 1.2), ("droid", 14.2),
    ("stanford_kuka_multimodal_dataset_converted_externally_to_rlds", 0.3),
    ("stanford_robocook_converted_externally_to_rlds", 0.2),
    ("columbia_cairlab_pusht_real", 0.05),
    ("ucsd_pick_and_place_dataset_converted_externally_to_rlds", 0.8),
    ("maniskill_dataset_converted_externally_to_rlds", 7.5),
    ("berkeley_rpt_converted_externally_to_rlds", 0.05), ("roboset", 5.2),
    ("bridge_orig", 9.3),  # the table's "BridgeData V2" beside its OXE "Bridge"
)

MIXTURES: dict[str, tuple[tuple[str, float], ...]] = {
    "oxe_magic_soup": OXE_MAGIC_SOUP,
    "oxe_magic_soup_plus": OXE_MAGIC_SOUP_PLUS,
    "fis_pretrain": FIS_PRETRAIN,
    "bridge": (("bridge_orig", 1.0),),
    "droid": (("droid", 1.0),),
}


def canonical(name: str) -> str:
  """An OXE dataset's folder name from the issue's short name (``fractal``) or itself."""
  return ALIASES.get(name, name)


def mixture_entries(data) -> list[dict]:
  """``config.data.datasets`` entries of ``config.data.mixture``, read from
  ``config.data.mixture_data_dir``.

  Raises:
    ValueError: for an unknown mixture (the nearest names suggested), or one whose members
      have no mapping here yet (named, with what to do).
  """
  name = data.mixture
  if name not in MIXTURES:
    near = difflib.get_close_matches(name, list(MIXTURES), n=3)
    hint = f" Did you mean {' or '.join(map(repr, near))}?" if near else ""
    raise ValueError(f"config.data.mixture: unknown mixture {name!r}; expected one of "
                     f"{sorted(MIXTURES)}.{hint}")
  data_dir = data.get("mixture_data_dir", "") or ""
  if not data_dir:
    raise ValueError(f"config.data.mixture={name!r} needs config.data.mixture_data_dir: the "
                     "folder holding the datasets' <name>/<version> folders")
  members = MIXTURES[name]
  skip = set(data.get("mixture_skip", ()) or ())
  unmapped = [m for m, _ in members if m not in MAPPINGS and m not in skip]
  if unmapped:
    raise ValueError(
        f"config.data.mixture={name!r}: datasets {unmapped} have no feature mapping in "
        f"fisjax yet; register one (fisjax.data.register_mapping) or leave them out with "
        f"config.data.mixture_skip={tuple(unmapped)}")
  return [dict(name=m, data_dir=data_dir, weight=float(w), mapping=m, version="",
               split="train", image_size="any") for m, w in members if m not in skip]


def mapped_names() -> Sequence[str]:
  """The OXE datasets that have a mapping here."""
  return tuple(OXE_MAPPINGS)
