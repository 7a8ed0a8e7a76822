"""A fresh run's params from pretrained weights (``config.init.weights``), with a load report.

::

    python train.py --config configs/fis7b.py:finetune --config.init.weights=/ckpt/openvla-7b
    python train.py --config configs/tiny.py --config.init.weights=/ckpt/fis-tiny-init

A source is either a directory written by ``python -m fisjax.weights.convert`` (``params/``,
``load_report.json``, ``config.json``; :mod:`fisjax.weights.checkpoint`) or raw checkpoints
(HF LLaMA / SigLIP / DINOv2, timm, Prismatic / OpenVLA; several together), converted on the fly
by :func:`fisjax.weights.load_pretrained`, tensor by tensor. Either way every shape is checked
against the config from file headers / metadata before a tensor is read or anything compiles,
and the leaves no source holds (System 1's MLPs, the point tokenizer, a projector a raw LLM
lacks) are drawn as ``fisjax.init_params`` draws them for this run's seed, so that they equal a
fresh run's. The report (mapped / left at init / skipped, with shapes) goes to
``<workdir>/init_report.json``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from fisjax.weights import checkpoint as weights_checkpoint
from fisjax.weights import load as load_lib

REPORT_FILE = "init_report.json"

#: Size settings a converted directory's config.json must share with the run's config.
ARCHITECTURE = ("llm.width", "llm.depth", "llm.heads", "llm.kv_heads", "llm.mlp_dim",
                "llm.vocab_size", "vision.patch_size", "vision.feature_layer", "image_size",
                *(f"vision.{t}.{f}" for t in ("siglip", "dino")
                  for f in ("width", "depth", "heads", "mlp_dim")), "vision.dino.num_registers")


def sources(config) -> list[str]:
  """``config.init.weights`` as a list of paths ([] = start from ``init_params``)."""
  init = config.get("init", None)
  value = () if init is None else init.get("weights", ())
  value = (value,) if isinstance(value, str) else tuple(value or ())
  return [os.path.expanduser(os.fspath(v)) for v in value if str(v)]


def is_converted(path: str) -> bool:
  """A directory written by ``python -m fisjax.weights.convert``."""
  return os.path.isdir(os.path.join(path, weights_checkpoint.PARAMS_DIR))


def _get(tree: dict, dotted: str):
  for part in dotted.split("."):
    if not isinstance(tree, dict) or part not in tree:
      return None
    tree = tree[part]
  return tree


def _check_architecture(path: str, config) -> None:
  """The converted directory's config.json against the run's size settings."""
  f = os.path.join(path, weights_checkpoint.CONFIG_FILE)
  if not os.path.isfile(f):
    return
  with open(f) as fh:
    saved = json.load(fh).get("model", {})
  mine = json.loads(config.model.to_json_best_effort())
  for key in ARCHITECTURE:
    have, want = _get(saved, key), _get(mine, key)
    if have is not None and want is not None and have != want:
      raise ValueError(f"config.init.weights: {path} was converted for config.model.{key}="
                       f"{have!r}, this config has {want!r}: set --config.model.{key}={have!r} "
                       "or convert again for this config")


def _stored_shapes(path: str) -> dict[str, tuple[int, ...]]:
  import orbax.checkpoint as ocp  # noqa: PLC0415  (orbax only when a source is read)
  params = os.path.join(path, weights_checkpoint.PARAMS_DIR)
  with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as ckptr:
    meta = ckptr.metadata(params)
  tree = meta.item_metadata.tree if hasattr(meta, "item_metadata") else meta.tree
  return {p: tuple(m.shape) for p, m in load_lib.flatten(tree).items()}


def _shape(s) -> list[int]:
  return [int(d) for d in s]


def check_converted(path: str, target: dict[str, Any], config,
                    was_init: Sequence[str] = ()) -> list[str]:
  """Raises ValueError for a converted directory that does not fit ``target`` (flat path ->
  ShapeDtypeStruct): another architecture, a mis-shaped or unknown key. Returns the paths the
  directory provides from a checkpoint (``was_init``: those its conversion left at init, which
  are drawn afresh, so their shapes do not matter); reads metadata only."""
  _check_architecture(path, config)
  stored = {p: s for p, s in _stored_shapes(path).items() if p not in set(was_init)}
  problems = [f"{p!r}: expected {_shape(target[p].shape)}, found {_shape(s)}"
              for p, s in stored.items() if p in target and tuple(target[p].shape) != s]
  problems += [f"{p!r} {_shape(s)}: not a parameter of this model" for p, s in stored.items()
               if p not in target]
  if problems:
    raise ValueError(f"config.init.weights: {path} does not fit the config ({len(problems)} "
                     "problem(s)):\n  " + "\n  ".join(problems[:20]))
  return [p for p in target if p in stored]


def load(config, target: Any, rng: jax.Array) -> tuple[dict, dict]:
  """The model params of ``config.init.weights``, placed in ``target``'s shardings.

  Args:
    config: the run's config.
    target: the train state's abstract model params (``jax.ShapeDtypeStruct`` with ``sharding``;
      no ``"lora"``), i.e. ``jax.eval_shape(init_fn)`` with the run's shardings (none: the
      first local device).
    rng: the key ``init_params`` gets in a fresh run (the state's ``init_rng``): the leaves left
      at init get exactly a fresh run's values.

  Returns:
    ``(params, report)``: float32 params (as ``init_params``), report JSON-able (see
    :func:`report_json`).

  Raises:
    ValueError: naming ``config.init.weights``, for a path that does not exist, a source of
      another architecture (the setting, both values) or a mis-shaped key (both shapes), before
      any tensor is read.
  """
  paths = sources(config)
  device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(
      a.shape, a.dtype, sharding=getattr(a, "sharding", None) or device), target)
  for p in paths:
    if not os.path.exists(p):
      raise ValueError(f"config.init.weights: {p!r} does not exist")
  flat_target = load_lib.flatten(target)
  converted = [p for p in paths if is_converted(p)]
  if converted and len(paths) > 1:
    raise ValueError(f"config.init.weights: {converted[0]} is a converted directory (python -m "
                     f"fisjax.weights.convert); it must be the only source, got {paths}")
  if converted:
    path = converted[0]
    saved_report = os.path.join(path, weights_checkpoint.REPORT_FILE)
    saved = {}
    if os.path.isfile(saved_report):
      with open(saved_report) as f:
        saved = json.load(f)
    was_init = saved.get("left_at_init", [])
    present = set(check_converted(path, flat_target, config, was_init))
    report = load_lib.LoadReport(
        layout=[f"converted from {', '.join(saved.get('layout', ['?']))}"], sources=[path])
    report.skipped = dict(saved.get("skipped", {}))
    report.left_at_init = sorted(p for p in flat_target if p not in present)
    report.mapped = {p: saved.get("mapped", {}).get(p, p) for p in flat_target if p in present}
    as_f32 = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, np.float32,
                                                         sharding=a.sharding), target)
    subset = load_lib.unflatten({p: a for p, a in load_lib.flatten(as_f32).items()
                                 if p in present})
    restored = load_lib.flatten(_restore_subset(path, subset))
    flat = {p: restored[p] for p in report.mapped}
    flat.update(load_lib.init_leaves(config, rng, report.left_at_init))
  else:
    try:  # (its left-at-init leaves are init_params's for ``rng``)
      params, report = load_lib.load_pretrained(config, paths, rng=rng, as_numpy=True)
    except load_lib.CheckpointMismatch as e:
      raise ValueError(f"config.init.weights: {e}") from e
    flat = load_lib.flatten(params)
  out = {}
  for p, a in flat_target.items():
    v = flat[p]
    if isinstance(v, jax.Array) and v.sharding == a.sharding:
      out[p] = v.astype(np.float32)
    else:
      host = np.asarray(v, np.float32)
      out[p] = jax.make_array_from_callback(host.shape, a.sharding, lambda idx, h=host: h[idx])
  return load_lib.unflatten(out), report_json(report, flat_target)


def _restore_subset(path: str, subset: dict) -> dict:
  """``restore_params`` of the leaves in ``subset`` (partial when the directory holds more)."""
  import orbax.checkpoint as ocp  # noqa: PLC0415
  params = os.path.join(os.path.abspath(path), weights_checkpoint.PARAMS_DIR)
  restore_args = jax.tree.map(
      lambda a: ocp.ArrayRestoreArgs(sharding=a.sharding, global_shape=a.shape, dtype=a.dtype),
      subset)
  with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as ckptr:
    return ckptr.restore(params, args=ocp.args.PyTreeRestore(subset, restore_args=restore_args,
                                                             partial_restore=True))


def report_json(report: load_lib.LoadReport, target: dict[str, Any]) -> dict:
  """The report with shapes: ``mapped`` {path: {"from": key, "shape"}}, ``left_at_init``
  {path: shape}, ``skipped`` {key: why}, plus layout, sources and any resized tables."""
  return {
      "sources": list(report.sources), "layout": list(report.layout),
      "mapped": {p: {"from": k, "shape": _shape(target[p].shape)}
                 for p, k in sorted(report.mapped.items())},
      "left_at_init": {p: _shape(target[p].shape) for p in report.left_at_init},
      "skipped": dict(sorted(report.skipped.items())),
      "resized": list(report.resized),
      "summary": report.summary(),
  }


def write_report(workdir: str, report: dict) -> str:
  path = os.path.join(workdir, REPORT_FILE)
  with open(path, "w") as f:
    json.dump(report, f, indent=1)
  return path


def summary_block(report: dict, path: str, sources_: Sequence[str]) -> str:
  """The short block train.py prints: counts by module, where the full report is."""
  return (f"init.weights: starting from {', '.join(sources_)}\n{report['summary']}\n"
          f"  (every path and shape: {path})")
