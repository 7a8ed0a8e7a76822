"""Checks that a dataset gives what the config asks for, before training starts.

Two passes. :func:`validate_features` reads only the dataset's ``features.json`` (no data): every
feature the mapping names must exist with the shapes the config expects. :func:`validate_episode`
checks what only decoded data shows (variable-size images, the output of a state or action
transform); the loader runs it on every decoded episode, and decodes its first episodes while it
is built, so a mismatch stops ``make_train_loader``, not step 10,000.

Every error is a ``ValueError`` that names the dataset, the feature path, what was expected and
what came.

Image size: a dataset's images must be ``config.model.image_size`` square unless its entry in
``config.data.datasets`` declares its stored size, ``image_size=(H, W)``; then images of exactly
that size are resized to the model's size. A size that matches neither is an error (a dataset
written at the wrong resolution is caught, a deliberate resize is one config line).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from fisjax import geometry
from fisjax.data.mappings import FeatureMapping, path_parts


def episode_indices(dataset: str, indices, num_episodes: int) -> list[int]:
  """``indices`` as ints, each checked to lie in ``[0, num_episodes)`` (ValueError naming the
  dataset and the first few outside)."""
  indices = [int(i) for i in indices]
  bad = [i for i in indices if not 0 <= i < num_episodes]
  if bad:
    raise ValueError(f"dataset {dataset!r}: episodes {bad[:5]} outside [0, {num_episodes})")
  return indices


def expected_image_size(entry: Mapping[str, Any], model_config) -> tuple[int, int] | None:
  """(H, W) of the images stored in the dataset of ``entry`` (see the module docstring); None
  for ``image_size="any"`` (every camera resized, whatever its size: the named OXE mixtures,
  whose cameras differ in size within a dataset)."""
  size = entry.get("image_size", None)
  if isinstance(size, str) and size == "any":
    return None
  if size is None:
    return (int(model_config.image_size), int(model_config.image_size))
  if isinstance(size, int):
    return (size, size)
  size = tuple(int(x) for x in size)
  if len(size) != 2:
    raise ValueError(f"dataset {entry['name']!r}: image_size {size}: expected (H, W)")
  return size


def _size_hint(entry, model_config) -> str:
  return (f"the model takes {model_config.image_size}x{model_config.image_size} "
          "(config.model.image_size); to resize this dataset's images, set "
          f"image_size=(H, W) to their stored size in its config.data.datasets entry "
          f"{entry['name']!r}")


def needs_point_cloud(model_config) -> bool:
  return ("point_cloud" in tuple(model_config.system1_inputs)
          or "point_cloud" in tuple(model_config.system2_inputs))


def cloud_bounds(model_config):
  """``config.model.pointcloud.bounds`` checked: [2, 3] float32 (min, max; metres) or None."""
  return geometry.check_bounds(model_config.pointcloud.get("bounds", None),
                               "config.model.pointcloud.bounds")


def point_cloud_source(source, mapping: FeatureMapping, model_config=None) -> str | None:
  """``"point_cloud"`` or ``"depth"``: where this dataset's clouds come from (None: nowhere).

  A stored cloud is preferred, except when ``model_config`` crops the clouds to a workspace box
  (``pointcloud.bounds``) and the dataset has depth: a stored cloud was sampled from the whole
  view, so cropping it would keep only the few of its points that lie in the box, while the
  depth map gives every pixel inside it to sample from.
  """
  depth = mapping.depth or {}
  has_depth = bool(depth) and all(source.feature(p) is not None for p in depth.values()) and all(
      source.feature((mapping.intrinsics or {}).get(cam, "")) is not None for cam in depth)
  if has_depth and model_config is not None and cloud_bounds(model_config) is not None:
    return "depth"
  if mapping.point_cloud and source.feature(mapping.point_cloud) is not None:
    return "point_cloud"
  return "depth" if has_depth else None


def required_paths(source, mapping: FeatureMapping, model_config, use_plan: bool) -> dict:
  """``{role: path}`` of the features the loader reads for ``model_config``."""
  name = source.name
  roles = {"state": mapping.state, "action": mapping.action, "language": mapping.language}
  for camera in model_config.cameras:
    if camera not in mapping.images:
      raise ValueError(f"dataset {name!r}: camera {camera!r} (config.model.cameras = "
                       f"{tuple(model_config.cameras)}) has no image key in its feature "
                       f"mapping; expected one of the mapped cameras "
                       f"{sorted(mapping.images)}, got {camera!r}")
    roles[f"images/{camera}"] = mapping.images[camera]
  if use_plan and mapping.plan:
    roles["plan"] = mapping.plan
  if needs_point_cloud(model_config):
    kind = point_cloud_source(source, mapping, model_config)
    if kind is None:
      wanted = [p for p in [mapping.point_cloud, *(mapping.depth or {}).values()] if p]
      raise ValueError(
          f"dataset {name!r}: the model takes a point cloud (config.model.system1_inputs / "
          f"system2_inputs), so the dataset needs a point cloud or depth + intrinsics; "
          f"expected feature(s) {wanted or '(none mapped)'}, got none of them. Features "
          f"present: {source.feature_paths()}. For a 2-D dataset, drop 'point_cloud' from "
          "the model's inputs.")
    if kind == "point_cloud":
      roles["point_cloud"] = mapping.point_cloud
    else:
      for camera, path in mapping.depth.items():
        roles[f"depth/{camera}"] = path
        roles[f"intrinsics/{camera}"] = mapping.intrinsics[camera]
        if mapping.extrinsics and camera in mapping.extrinsics:
          roles[f"extrinsics/{camera}"] = mapping.extrinsics[camera]
  return roles


def _shape(feature) -> tuple:
  return tuple(feature.shape)


def validate_features(source, mapping: FeatureMapping, entry: Mapping[str, Any], model_config,
                      roles: Mapping[str, str]) -> None:
  """Checks the dataset's declared features (no data read). See the module docstring."""
  name = source.name
  mapping_name = entry.get("mapping", "") or entry.get("format", "") or entry["name"]
  for role, path in ((r, p) for r, value in roles.items() for p in path_parts(value)):
    if source.feature(path) is None:
      raise ValueError(
          f"dataset {name!r}: feature {path!r} (the {role} of mapping {mapping_name!r}) is "
          f"missing; expected a feature at {path!r}, got only: {source.feature_paths()}")
  size = expected_image_size(entry, model_config)
  for camera in model_config.cameras:
    path = roles[f"images/{camera}"]
    shape = _shape(source.feature(path))
    if len(shape) != 3 or shape[-1] != 3:
      raise ValueError(f"dataset {name!r}: {path!r} has shape {shape}; expected RGB images "
                       f"(H, W, 3)")
    for got, want in zip(shape[:2], size or shape[:2]):
      if got is not None and got != want:
        raise ValueError(f"dataset {name!r}: images {path!r} are {shape}; expected "
                         f"{(*size, 3)}; {_size_hint(entry, model_config)}")
  _check_vector(name, roles["action"], _vector_shape(source, roles["action"]),
                mapping.action_transform, None, model_config.action_dim,
                "config.model.action_dim")
  _check_vector(name, roles["state"], _vector_shape(source, roles["state"]),
                mapping.state_transform, mapping.state_indices, model_config.state_dim,
                "config.model.state_dim")


def _vector_shape(source, value) -> tuple:
  """The per-step shape of a role's concatenated paths (a scalar counts as one dimension)."""
  parts = path_parts(value)
  shapes = [_shape(source.feature(p)) for p in parts]
  if len(parts) == 1:
    return shapes[0]
  dims = [1 if s == () else (s[0] if len(s) == 1 else -1) for s in shapes]
  if -1 in dims:
    raise ValueError(f"dataset {source.name!r}: {parts} have shapes {shapes}; expected "
                     f"vectors or scalars per step to concatenate")
  return (None if None in dims else sum(dims),)


def _check_vector(name, path, shape, transform, indices, dim, field) -> None:
  if len(shape) != 1:
    raise ValueError(f"dataset {name!r}: {path!r} has shape {shape}; expected a vector per "
                     f"step ({field} = {dim})")
  raw = shape[0]
  if indices is not None:
    bad = [i for i in indices if raw is not None and not -raw <= i < raw]
    if bad:
      raise ValueError(f"dataset {name!r}: {path!r} has {raw} dimensions; the mapping's "
                       f"indices {tuple(indices)} expected at most {raw}, got {bad}")
    raw = len(indices)
  if transform is None and raw is not None and raw != dim:
    raise ValueError(f"dataset {name!r}: {path!r} gives {raw}-dimensional vectors; expected "
                     f"{dim} ({field} = {dim}), got shape {shape}")


def validate_episode(name: str, entry: Mapping[str, Any], model_config,
                     roles: Mapping[str, str], images: Mapping[str, np.ndarray],
                     state: np.ndarray, action: np.ndarray, episode_index: int) -> None:
  """Checks one decoded, mapped episode (shapes only decoded data shows)."""
  size = expected_image_size(entry, model_config)
  for camera, array in images.items():
    if array.shape[1:] != (*(size or array.shape[1:3]), 3):
      raise ValueError(f"dataset {name!r}, episode {episode_index}: images "
                       f"{roles[f'images/{camera}']!r} are {tuple(array.shape[1:])}; expected "
                       f"{(*size, 3)}; {_size_hint(entry, model_config)}")
  for key, array, dim, field in ((roles["action"], action, model_config.action_dim,
                                  "config.model.action_dim"),
                                 (roles["state"], state, model_config.state_dim,
                                  "config.model.state_dim")):
    if array.ndim != 2 or array.shape[1] != dim:
      raise ValueError(f"dataset {name!r}, episode {episode_index}: {key!r} (after the "
                       f"mapping's transform) has shape {tuple(array.shape)}; expected "
                       f"[T, {dim}] ({field} = {dim})")
