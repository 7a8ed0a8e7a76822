"""The on-disk form of converted pretrained params (what ``python -m fisjax.weights.convert``
writes and a trainer starts from).

Layout of ``<out>/``::

    params/             an orbax PyTree checkpoint of the params tree (the nested dict of
                        ``fisjax.init_params``), in the dtype of the conversion
    load_report.json    the LoadReport (mapped, left at init, skipped keys, ...)
    config.json         the fisjax config the params were converted for

This is not a training checkpoint (no optimizer state, step or data position), so it lives
outside ``<workdir>/checkpoints`` where the trainer's resume logic looks: a run starts from it
with :func:`restore_params` and initialises its optimizer state afresh.
"""

from __future__ import annotations

import json
import os
from typing import Any

PARAMS_DIR = "params"
REPORT_FILE = "load_report.json"
CONFIG_FILE = "config.json"


def save_params(out_dir: str | os.PathLike, params: Any, report: Any = None,
                config: Any = None) -> str:
  """Writes ``params`` (JAX leaves; NumPy ones are moved to JAX first) as ``<out_dir>/params``
  and the side files.

  Returns:
    The params directory. Refuses to overwrite an existing one (``FileExistsError``).
  """
  import jax  # noqa: PLC0415
  import jax.numpy as jnp  # noqa: PLC0415
  import orbax.checkpoint as ocp  # noqa: PLC0415

  out_dir = os.path.abspath(os.fspath(out_dir))
  path = os.path.join(out_dir, PARAMS_DIR)
  if os.path.exists(path):
    raise FileExistsError(f"{path} exists: choose another --out or remove it")
  os.makedirs(out_dir, exist_ok=True)
  # Measured on a 1.6 GiB bf16 conversion (benchmarks/convert_memory.py): NumPy leaves or
  # orbax's default compression each add ~1.4-1.8 GiB of buffers during the write; JAX arrays
  # written uncompressed add none (and weights barely compress).
  params = jax.tree.map(jnp.asarray, params)
  with ocp.Checkpointer(ocp.PyTreeCheckpointHandler(use_compression=False)) as ckptr:
    ckptr.save(path, args=ocp.args.PyTreeSave(params))
  if report is not None:
    with open(os.path.join(out_dir, REPORT_FILE), "w") as f:
      json.dump(report.to_json() if hasattr(report, "to_json") else report, f, indent=1)
  if config is not None:
    with open(os.path.join(out_dir, CONFIG_FILE), "w") as f:
      f.write(config.to_json_best_effort(indent=1) if hasattr(config, "to_json_best_effort")
              else json.dumps(config, indent=1))
  return path


def restore_params(out_dir: str | os.PathLike, abstract: Any = None) -> Any:
  """Reads ``<out_dir>/params``.

  Args:
    out_dir: what :func:`save_params` (or the convert command) wrote.
    abstract: optional pytree of ``jax.ShapeDtypeStruct`` with ``sharding`` (e.g. the trainer's
      abstract params): arrays are read straight into those shardings and dtypes. By default
      they are restored as stored, on the default device.

  Returns:
    The params tree.
  """
  import jax  # noqa: PLC0415
  import orbax.checkpoint as ocp  # noqa: PLC0415

  path = os.path.join(os.path.abspath(os.fspath(out_dir)), PARAMS_DIR)
  if not os.path.isdir(path):
    raise FileNotFoundError(f"no converted params at {path} (write them with python -m "
                            "fisjax.weights.convert)")
  with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as ckptr:
    if abstract is None:
      meta = ckptr.metadata(path)
      tree = meta.item_metadata.tree if hasattr(meta, "item_metadata") else meta.tree
      device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
      abstract = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device),
                              tree)
    restore_args = jax.tree.map(
        lambda a: ocp.ArrayRestoreArgs(sharding=a.sharding, global_shape=a.shape, dtype=a.dtype),
        abstract)
    return ckptr.restore(path, args=ocp.args.PyTreeRestore(abstract, restore_args=restore_args))
