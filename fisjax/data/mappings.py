"""Per-dataset feature mappings: where an RLDS dataset keeps what fisjax needs.

An RLDS episode is a nested dict: ``steps/...`` features have one value per step,
``episode_metadata/...`` features one value per episode. A :class:`FeatureMapping` names, as such
``/``-separated paths, the features that become our observation, state, action and text. Any path
may point into ``steps/`` or ``episode_metadata/``; a per-episode value is repeated over the steps.

A dataset in ``config.data.datasets`` picks its mapping by name (``mapping="bridge"``). New
datasets register theirs with :func:`register_mapping`, in the user's own code, before the loader
is built::

    register_mapping("my_robot", FeatureMapping(
        images={"front": "steps/observation/exterior_image_1_left"},
        state="steps/observation/cartesian_position",
        action="steps/action", language="steps/language_instruction"))
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

# A function of a per-step array [T, D_raw] that gives the array fisjax uses [T, D].
ArrayTransform = Callable[[np.ndarray], np.ndarray]
# One feature path, or several whose per-step values are concatenated ([T] scalars as [T, 1]).
Paths = str | tuple[str, ...]


def path_parts(value: Paths) -> tuple[str, ...]:
  """The feature paths of a role: ``"a"`` -> ``("a",)``, ``("a", "b")`` as it is."""
  return (value,) if isinstance(value, str) else tuple(value)


def gather(raw: Mapping[str, Any], value: Paths) -> np.ndarray:
  """[T, D]: the per-step arrays at ``value``'s paths of an episode, concatenated (float32)."""
  parts = [np.asarray(raw[p], np.float32) for p in path_parts(value)]
  parts = [x[:, None] if x.ndim == 1 else x for x in parts]
  return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)


def flat_paths(roles: Mapping[str, Paths]) -> list[str]:
  """Every feature path of a ``{role: path or paths}`` dict, sorted, once each."""
  return sorted({p for value in roles.values() for p in path_parts(value)})


@dataclasses.dataclass(frozen=True)
class FeatureMapping:
  """Where one dataset's features live, and how they become ours.

  Attributes:
    images: camera name (as in ``config.model.cameras``) -> path of a uint8 [H, W, 3] image.
    state: path of the robot state, float [S_raw]; or a tuple of paths, concatenated.
    action: path of the action, float [A_raw]; or a tuple of paths, concatenated (e.g. Open
      X-Embodiment's ``world_vector``, ``rotation_delta``, ``gripper_closedness_action``).
    language: path of the instruction text (per step or per episode).
    state_indices: optional indices into the raw state (e.g. ``(0, 1, 2, 6)``); applied before
      ``state_transform``.
    state_transform: optional function [T, S_raw] -> [T, S] applied after ``state_indices``.
    action_transform: optional function [T, A_raw] -> [T, A].
    plan: optional path of the per-step sub-task plan text (used by ``L_slow``).
    point_cloud: optional path of a world-frame point cloud, float [N, 3], metres.
    depth: optional camera -> path of a z-depth map [H, W] (``depth_scale`` turns it into
      metres; 0 = no surface). Used for point clouds where ``point_cloud`` is None.
    intrinsics: camera -> path of its [3, 3] K (needed with ``depth``).
    extrinsics: camera -> path of its [4, 4] camera-to-world transform; a camera without one
      gives points in its own camera frame.
    depth_scale: stored depth units -> metres (e.g. 0.001 for uint16 millimetres).
    action_norm_mask: per action dimension, True where BOUNDS_Q99 normalisation applies.
      None: every dimension but the last (the gripper, OpenVLA's convention).
    state_norm_mask: the same for the state. None: every dimension but the last (the gripper).
    language_transform: optional function of the stored instruction (per step: a list of ``T``
      values) -> ``T`` strings (e.g. language_table's unicode code points).
  """

  images: Mapping[str, str]
  state: Paths
  action: Paths
  language: str
  state_indices: tuple[int, ...] | None = None
  state_transform: ArrayTransform | None = None
  action_transform: ArrayTransform | None = None
  plan: str | None = None
  point_cloud: str | None = None
  depth: Mapping[str, str] | None = None
  intrinsics: Mapping[str, str] | None = None
  extrinsics: Mapping[str, str] | None = None
  depth_scale: float = 1.0
  action_norm_mask: tuple[bool, ...] | None = None
  state_norm_mask: tuple[bool, ...] | None = None
  language_transform: Callable[[Any], Any] | None = None

  def paths(self) -> dict[str, str]:
    """Every feature path this mapping reads, as ``{role: path}`` (roles like ``images/front``)."""
    out = {"state": self.state, "action": self.action, "language": self.language}
    for group in ("images", "depth", "intrinsics", "extrinsics"):
      for camera, path in (getattr(self, group) or {}).items():
        out[f"{group}/{camera}"] = path
    for role in ("plan", "point_cloud"):
      if getattr(self, role):
        out[role] = getattr(self, role)
    return out

  def fingerprint(self) -> str:
    """A string that changes when the mapped action/state values would change (for caches)."""
    def name(fn):
      return None if fn is None else f"{fn.__module__}.{fn.__qualname__}"
    return repr((self.state, self.action, self.state_indices, name(self.state_transform),
                 name(self.action_transform), self.action_norm_mask, self.state_norm_mask))


def _mask_or_default(mask: tuple[bool, ...] | None, dim: int) -> np.ndarray:
  if mask is None:
    return np.arange(dim) < dim - 1
  if len(mask) != dim:
    raise ValueError(f"normalisation mask {tuple(mask)} has {len(mask)} entries; expected one "
                     f"per dimension ({dim})")
  return np.asarray(mask, bool)


def action_norm_mask(mapping: FeatureMapping, dim: int) -> np.ndarray:
  """[A] bool: True on the action dimensions that BOUNDS_Q99 normalises."""
  return _mask_or_default(mapping.action_norm_mask, dim)


def state_norm_mask(mapping: FeatureMapping, dim: int) -> np.ndarray:
  """[S] bool: True on the state dimensions that BOUNDS_Q99 normalises."""
  return _mask_or_default(mapping.state_norm_mask, dim)


_SIM_CAMERA = "front"

MAPPINGS: dict[str, FeatureMapping] = {
    # The built-in MJX suite (docs/design.md, "The sim dataset").
    "fisjax_sim": FeatureMapping(
        # The first camera is "image"; the wrist view is there when collected with it
        # (config.model.cameras = ("front", "wrist")).
        images={_SIM_CAMERA: "steps/observation/image", "wrist": "steps/observation/image_wrist"},
        state="steps/observation/state",
        action="steps/action",
        language="steps/language_instruction",
        plan="steps/plan",
        point_cloud="steps/observation/point_cloud",
        depth={_SIM_CAMERA: "steps/observation/depth"},
        intrinsics={_SIM_CAMERA: "episode_metadata/intrinsics"},
        extrinsics={_SIM_CAMERA: "episode_metadata/extrinsics"},
    ),
    # Open X-Embodiment / BridgeData V2 ("bridge_orig" layout): 256x256 over-the-shoulder camera
    # `image_0`, state = EE xyz + rpy + gripper (7), action = EE delta xyz + rpy + gripper (7).
    # No depth: use it with a config whose System 1 takes no point cloud.
    "bridge": FeatureMapping(
        images={_SIM_CAMERA: "steps/observation/image_0"},
        state="steps/observation/state",
        action="steps/action",
        language="steps/language_instruction",
    ),
}


def register_mapping(name: str, mapping: FeatureMapping, overwrite: bool = False) -> None:
  """Adds ``mapping`` to the registry under ``name``."""
  if name in MAPPINGS and not overwrite:
    raise ValueError(f"a mapping named {name!r} is already registered; pass overwrite=True")
  MAPPINGS[name] = mapping


def get_mapping(name: str) -> FeatureMapping:
  """The registered mapping ``name``; a typo is an error that suggests the nearest names."""
  if name not in MAPPINGS:
    near = difflib.get_close_matches(name, list(MAPPINGS), n=3)
    hint = f" Did you mean {' or '.join(map(repr, near))}?" if near else ""
    raise ValueError(f"unknown feature mapping {name!r}; registered: {sorted(MAPPINGS)}.{hint}")
  return MAPPINGS[name]
