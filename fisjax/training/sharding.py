"""The device mesh and every sharding rule of training, in one place.

The mesh has two named axes:

- ``"data"``: pure data parallelism; parameters are replicated along it.
- ``"fsdp"``: fully sharded data parallelism (ZeRO-3 style); large parameters and their optimizer
  state are split along it, and it also splits the batch, as FSDP does.

A batch is therefore sharded on its leading axis over ``("data", "fsdp")``, and a parameter is
sharded on at most one of its dimensions over ``"fsdp"``. The rule for parameters works on shapes
(:func:`param_partition_spec`): an array of at least ``fsdp_min_size`` elements has its largest
dimension that ``fsdp`` divides sharded on ``"fsdp"``; everything else is replicated. Because the
rule depends only on the shape, the optimizer's moments (which have their parameter's shape) get
their parameter's sharding without any bookkeeping, and scalars such as Adam's step count are
replicated. Changing the parallelism is a change of ``config.train.mesh``, not of code.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.experimental import mesh_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

MESH_AXES = ("data", "fsdp")
#: The mesh axes that split a batch's leading axis.
BATCH_AXES = ("data", "fsdp")


def mesh_shape(mesh_config: Mapping[str, int], num_devices: int) -> dict[str, int]:
  """Resolves ``{"data": -1, "fsdp": 2}`` against ``num_devices`` into concrete axis sizes.

  At most one axis may be ``-1`` ("all remaining devices"); the product must equal
  ``num_devices``.
  """
  unknown = set(mesh_config) - set(MESH_AXES)
  if unknown:
    raise ValueError(f"config.train.mesh: unknown axes {sorted(unknown)}; expected {MESH_AXES}")
  sizes = {axis: int(mesh_config.get(axis, 1)) for axis in MESH_AXES}
  free = [axis for axis, size in sizes.items() if size == -1]
  if len(free) > 1:
    raise ValueError(f"config.train.mesh: at most one axis may be -1, got {sizes}")
  if any(size == 0 or size < -1 for size in sizes.values()):
    raise ValueError(f"config.train.mesh: axis sizes must be positive or -1, got {sizes}")
  fixed = math.prod(size for size in sizes.values() if size != -1)
  if free:
    if num_devices % fixed:
      raise ValueError(f"config.train.mesh={sizes}: the fixed axes ({fixed} devices) do not "
                       f"divide the {num_devices} devices")
    sizes[free[0]] = num_devices // fixed
  if math.prod(sizes.values()) != num_devices:
    raise ValueError(f"config.train.mesh={sizes} needs {math.prod(sizes.values())} devices, "
                     f"but there are {num_devices}")
  return sizes


def make_mesh(mesh_config: Mapping[str, int], devices: Sequence[jax.Device] | None = None) -> Mesh:
  """A ``Mesh`` with axes ``("data", "fsdp")`` over all devices of all processes.

  Args:
    mesh_config: ``config.train.mesh``, e.g. ``{"data": -1, "fsdp": 1}``.
    devices: defaults to ``jax.devices()``, i.e. every device of every process once
      ``jax.distributed.initialize()`` has run.
  """
  devices = list(jax.devices() if devices is None else devices)
  sizes = mesh_shape(mesh_config, len(devices))
  shape = tuple(sizes[axis] for axis in MESH_AXES)
  try:
    # Orders devices so that the fsdp axis (the one with the most traffic) stays within a host /
    # fast interconnect where the topology allows.
    device_array = mesh_utils.create_device_mesh(shape, devices)
  except Exception:
    device_array = np.asarray(devices, dtype=object).reshape(shape)
  return Mesh(device_array, MESH_AXES)


def param_partition_spec(shape: Sequence[int], fsdp_size: int, min_size: int) -> P:
  """The sharding rule for one parameter (or optimizer-state) array of ``shape``.

  Arrays of fewer than ``min_size`` elements, or with no dimension that ``fsdp_size`` divides,
  are replicated. Otherwise the largest dimension divisible by ``fsdp_size`` (the first such on a
  tie) is sharded on ``"fsdp"``.
  """
  shape = tuple(int(d) for d in shape)
  if fsdp_size <= 1 or not shape or math.prod(shape) < min_size:
    return P()
  candidates = [(d, -i) for i, d in enumerate(shape) if d % fsdp_size == 0]
  if not candidates:
    return P()
  _, neg_axis = max(candidates)
  spec = [None] * len(shape)
  spec[-neg_axis] = "fsdp"
  return P(*spec)


def state_shardings(abstract_state: Any, mesh: Mesh, min_size: int) -> Any:
  """``NamedSharding`` for every leaf of a train state (params, optimizer state, EMA, step, rng).

  Args:
    abstract_state: a pytree of arrays or ``jax.ShapeDtypeStruct`` (e.g. from ``jax.eval_shape``).
    mesh: from :func:`make_mesh`.
    min_size: ``config.train.fsdp_min_size``, elements.
  """
  fsdp = mesh.shape["fsdp"]
  return jax.tree.map(
      lambda x: NamedSharding(mesh, param_partition_spec(np.shape(x), fsdp, min_size)),
      abstract_state)


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis over ``("data", "fsdp")``, the rest replicated."""
  return NamedSharding(mesh, P(BATCH_AXES))


def batch_divisor(mesh: Mesh) -> int:
  """The global batch size must be a multiple of this (devices along the batch axes)."""
  return math.prod(mesh.shape[axis] for axis in BATCH_AXES)


def make_global_batch(local_batch: Any, mesh: Mesh) -> Any:
  """Turns this process's NumPy batch into global ``jax.Array`` s sharded by :func:`batch_sharding`.

  Every process passes its own rows (``global_batch / process_count`` of them, in process order);
  ``jax.make_array_from_process_local_data`` assembles the global arrays without moving data
  between hosts. On one process this is a plain sharded ``device_put``.

  Raises:
    ValueError: naming the key whose batch size does not split evenly over the batch devices.
  """
  sharding = batch_sharding(mesh)
  local_divisor = max(1, batch_divisor(mesh) // jax.process_count())

  def put(path, x):
    x = np.asarray(x)
    if x.ndim == 0 or x.shape[0] % local_divisor:
      name = jax.tree_util.keystr(path)
      raise ValueError(
          f"batch{name}: the host-local batch has shape {x.shape}; its leading axis must be a "
          f"multiple of {local_divisor} (the mesh's data*fsdp = {batch_divisor(mesh)} devices over "
          f"{jax.process_count()} processes). Change config.data.batch_size or config.train.mesh.")
    global_shape = (x.shape[0] * jax.process_count(), *x.shape[1:])
    return jax.make_array_from_process_local_data(sharding, x, global_shape)

  return jax.tree_util.tree_map_with_path(put, local_batch)
