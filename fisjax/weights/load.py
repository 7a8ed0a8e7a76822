"""Checkpoint -> fisjax params: plan every key against the target tree first, then stream.

:func:`convert_checkpoint` is the engine. It matches every checkpoint key to a rule of the
layout's tables (:mod:`fisjax.weights.mappings`) and checks, from the file headers alone,
that every shape fits the target tree, every parameter the layout should provide is there,
and no key is left unexplained. Only then are tensors read, one at a time, rearranged, cast
and handed to a sink, so that converting 7B parameters holds the output plus one tensor.

:func:`load_pretrained` is the user entry: ``fisjax.init_params`` for everything, overwritten
by what the checkpoint provides, and a :class:`LoadReport`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import ml_dtypes
import numpy as np

from fisjax.weights import mappings
from fisjax.weights.readers import Checkpoint, open_checkpoint

DTYPES = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16)}


class CheckpointMismatch(ValueError):
  """A checkpoint does not fit the model: missing, mis-shaped or unexpected keys."""


# ------------------------------------------------------------------------------------------------
# Trees as flat {"a/b/c": leaf} dicts.

def flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
  out = {}
  for k, v in tree.items():
    path = f"{prefix}/{k}" if prefix else str(k)
    if isinstance(v, Mapping):
      out.update(flatten(v, path))
    else:
      out[path] = v
  return out


def unflatten(flat: Mapping[str, Any]) -> dict:
  tree: dict = {}
  for path, v in flat.items():
    node = tree
    *parents, leaf = path.split("/")
    for p in parents:
      node = node.setdefault(p, {})
    node[leaf] = v
  return tree


def _shape(s) -> str:
  return "[" + ", ".join(str(int(d)) for d in s) + "]"


# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class LoadReport:
  """What a conversion did.

  Attributes:
    layout: the detected (or forced) source layout, per checkpoint.
    sources: the checkpoint paths.
    dtype: the dtype of the returned params.
    mapped: fisjax path -> the checkpoint key it came from.
    left_at_init: fisjax paths no checkpoint provides (System 1's MLPs, the action head, the
      point tokenizer, ...): their values are ``fisjax.init_params``'s.
    skipped: checkpoint key -> why fisjax does not use it (final norms, pooling heads, vision
      blocks past ``vision.feature_layer``, buffers).
    unexpected: checkpoint keys that no rule explains (an error unless allowed).
    mis_shaped: messages naming the key, its shape and the shape fisjax needs.
    missing: fisjax parameters the layout should provide that the checkpoint lacks.
    resized: position embeddings resampled to the config's grid (``"path: [..] -> [..]"``).
  """
  layout: list[str] = dataclasses.field(default_factory=list)
  sources: list[str] = dataclasses.field(default_factory=list)
  dtype: str = "float32"
  mapped: dict[str, str] = dataclasses.field(default_factory=dict)
  left_at_init: list[str] = dataclasses.field(default_factory=list)
  skipped: dict[str, str] = dataclasses.field(default_factory=dict)
  unexpected: list[str] = dataclasses.field(default_factory=list)
  mis_shaped: list[str] = dataclasses.field(default_factory=list)
  missing: list[str] = dataclasses.field(default_factory=list)
  resized: list[str] = dataclasses.field(default_factory=list)

  def merge(self, other: LoadReport) -> None:
    self.layout += other.layout
    self.sources += other.sources
    self.mapped.update(other.mapped)
    self.skipped.update(other.skipped)
    for f in ("unexpected", "mis_shaped", "missing", "resized"):
      getattr(self, f).extend(getattr(other, f))

  def to_json(self) -> dict:
    return dataclasses.asdict(self)

  def summary(self) -> str:
    """A few lines for a terminal: counts, and the left-at-init params grouped by module."""
    groups: dict[str, int] = {}
    for p in self.left_at_init:
      top = "/".join(p.split("/")[:2] if p.startswith("vision/") else p.split("/")[:1])
      groups[top] = groups.get(top, 0) + 1
    reasons: dict[str, int] = {}
    for why in self.skipped.values():
      reasons[why] = reasons.get(why, 0) + 1
    lines = [f"layout {', '.join(self.layout)} from {', '.join(self.sources)} ({self.dtype})",
             f"  mapped: {len(self.mapped)} fisjax params from the checkpoint",
             f"  left at init: {len(self.left_at_init)} params"
             + ("".join(f"\n    {g}: {n}" for g, n in sorted(groups.items())) if groups else ""),
             f"  skipped: {len(self.skipped)} checkpoint keys"
             + "".join(f"\n    {n} x {why}" for why, n in sorted(reasons.items()))]
    for name in ("resized", "unexpected", "mis_shaped", "missing"):
      items = getattr(self, name)
      if items:
        lines.append(f"  {name}: {len(items)}" + "".join(f"\n    {m}" for m in items[:20]))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Step:
  key: str
  op: mappings.Op
  paths: tuple[str, ...]


def _hf_config(path: str) -> dict:
  """``config.json`` beside a checkpoint (file or directory), or {}."""
  d = path if os.path.isdir(path) else os.path.dirname(path)
  f = os.path.join(d, "config.json")
  if os.path.isfile(f):
    with open(f) as fh:
      return json.load(fh)
  return {}


def _get(config, dotted: str):
  node = config
  for part in dotted.split("."):
    node = node[part]
  return node


def plan(ckpt: Checkpoint, components: Sequence[mappings.Component], target: Mapping[str, Any],
         model_config=None, layout: str = "") -> tuple[list[_Step], LoadReport]:
  """Matches every key of ``ckpt`` and checks shapes; reads no tensor.

  Args:
    ckpt: an open checkpoint.
    components: from :func:`fisjax.weights.mappings.components_for`.
    target: flat fisjax path -> anything with ``.shape`` (``jax.ShapeDtypeStruct``).
    model_config: ``config.model``; when given, block counts are checked against its depth
      fields and vision blocks past ``vision.feature_layer`` are skipped. Without it (a
      standalone module) every block must exist in ``target``.
    layout: name for the report.

  Returns:
    ``(steps, report)``; the report's error lists are filled, not raised.
  """
  report = LoadReport(layout=[layout], sources=[ckpt.root])
  steps: list[_Step] = []
  claimed: dict[str, str] = {}
  keys = ckpt.keys()
  droppable_ok = set()
  for comp in components:
    sub = [k[len(comp.src_prefix):] for k in keys if k.startswith(comp.src_prefix)]
    found = comp.table.block_indices(sub)
    if model_config is not None and comp.depth_field:
      want = int(_get(model_config, comp.depth_field))
      if found and found != set(range(want)):
        report.mis_shaped.append(
            f"depth: the checkpoint has {len(found)} blocks under {comp.src_prefix or 'the root'!r}"
            f" ({comp.table.name}), config.model.{comp.depth_field} = {want}")
      else:
        droppable_ok.add(comp.dst)
  for key in keys:
    comp = next((c for c in components if key.startswith(c.src_prefix)), None)
    if comp is None:
      report.unexpected.append(f"{key!r} {_shape(ckpt.shape(key))}: outside every component of "
                               f"layout {layout}")
      continue
    rel = key[len(comp.src_prefix):]
    hit = comp.table.match(rel)
    if hit is None:
      why = comp.table.skip_reason(rel)
      if why is not None:
        report.skipped[key] = why
      else:
        report.unexpected.append(f"{key!r} {_shape(ckpt.shape(key))}: no rule of table "
                                 f"{comp.table.name} maps it")
      continue
    rule, rel_paths, groups = hit
    paths = tuple(f"{comp.dst}/{p}" if comp.dst else p for p in rel_paths)
    absent = [p for p in paths if p not in target]
    if absent:
      if rule.droppable and comp.dst in droppable_ok:
        report.skipped[key] = (f"vision block {groups.get('i')} is past vision.feature_layer "
                               "(not built)")
      else:
        report.unexpected.append(f"{key!r} {_shape(ckpt.shape(key))}: maps to fisjax "
                                 f"{absent[0]!r}, which this model does not have")
      continue
    t_shapes = tuple(tuple(target[p].shape) for p in paths)
    stored = ckpt.shape(key)
    need = tuple(rule.op.source_shape(stored, t_shapes))
    if need != stored:
      report.mis_shaped.append(
          f"{key!r} is {_shape(stored)} in the checkpoint; fisjax {paths[0]!r} "
          f"{_shape(t_shapes[0])} needs {_shape(need)} there")
      continue
    for p in paths:
      if p in claimed:
        report.unexpected.append(f"{key!r}: fisjax {p!r} is already given by {claimed[p]!r}")
      claimed[p] = key
    steps.append(_Step(key, rule.op, paths))
  for path in target:
    comp = next((c for c in components
                 if not c.dst or path == c.dst or path.startswith(c.dst + "/")), None)
    if comp is None or path in claimed:
      continue
    rel = path[len(comp.dst) + 1:] if comp.dst else path
    src = comp.table.source_key(rel)
    hint = f" (checkpoint key {comp.src_prefix + src!r})" if src else ""
    report.missing.append(f"fisjax {path!r} {_shape(target[path].shape)}{hint} is not in the "
                          "checkpoint")
  report.mapped = dict(claimed)
  return steps, report


def raise_if_bad(report: LoadReport, allow_unexpected: bool = False) -> None:
  """Raises :class:`CheckpointMismatch` listing every problem (or warns for unexpected keys)."""
  problems = [f"mis-shaped: {m}" for m in report.mis_shaped]
  problems += [f"missing: {m}" for m in report.missing]
  if report.unexpected and allow_unexpected:
    warnings.warn(f"{len(report.unexpected)} unexpected checkpoint keys ignored: "
                  + "; ".join(report.unexpected[:10]), stacklevel=3)
  else:
    problems += [f"unexpected: {m}" for m in report.unexpected]
  if problems:
    more = f"\n  ... and {len(problems) - 30} more" if len(problems) > 30 else ""
    raise CheckpointMismatch(
        f"checkpoint {', '.join(report.sources)} (layout {', '.join(report.layout)}) does not fit "
        f"the model: {len(problems)} problem(s)\n  " + "\n  ".join(problems[:30]) + more)


def stream(ckpt: Checkpoint, steps: Sequence[_Step], target: Mapping[str, Any], dtype: str,
           sink: Callable[[str, np.ndarray], None], report: LoadReport | None = None) -> None:
  """Reads, rearranges and casts one tensor at a time, handing each result to ``sink``."""
  out_dtype = DTYPES[dtype]
  for step in steps:
    x = ckpt.read(step.key)
    t_shapes = tuple(tuple(target[p].shape) for p in step.paths)
    outs = step.op.apply(x, t_shapes)
    del x
    for p, y in zip(step.paths, outs):
      if tuple(y.shape) != tuple(target[p].shape):  # a rule bug, never a user error
        raise AssertionError(f"{step.op.name} gave {_shape(y.shape)} for {p!r}, expected "
                             f"{_shape(target[p].shape)}")
      stored = ckpt.shape(step.key)
      if report is not None and step.op.resized(stored, tuple(y.shape)):
        report.resized.append(f"{p}: {_shape(stored)} -> {_shape(y.shape)}")
      sink(p, np.asarray(y, dtype=out_dtype, order="C"))
    del outs


def convert_checkpoint(path: str | os.PathLike, target: Mapping[str, Any], *,
                       layout: str | None = None, root: str | None = None,
                       dtype: str = "float32", allow_unexpected: bool = False,
                       model_config=None,
                       sink: Callable[[str, np.ndarray], None] | None = None):
  """Converts one checkpoint onto (part of) a target tree.

  Args:
    path: a safetensors file or directory (:func:`fisjax.weights.readers.open_checkpoint`).
    target: the fisjax params to fill, nested or flat, leaves with ``.shape``
      (``jax.eval_shape(...)`` output is enough).
    layout: one of ``fisjax.weights.mappings.LAYOUTS``; detected from the keys by default.
    root: place a single-component layout at this fisjax path instead of its default
      (``""`` for a standalone module: ``Llama``, ``ViT``).
    dtype: ``"float32"`` or ``"bfloat16"``.
    allow_unexpected: warn about (instead of failing on) keys no rule explains.
    model_config: ``config.model``, for block-count checks (see :func:`plan`).
    sink: ``sink(path, array)`` receives each converted array; by default they are collected.

  Returns:
    ``(flat dict path -> np.ndarray (empty when a sink is given), LoadReport)``.

  Raises:
    CheckpointMismatch: naming every missing, mis-shaped or unexpected key and both shapes.
  """
  if dtype not in DTYPES:
    raise ValueError(f"dtype: expected one of {sorted(DTYPES)}, got {dtype!r}")
  path = os.fspath(path)
  flat = target if all(not isinstance(v, Mapping) for v in target.values()) else flatten(target)
  hf = _hf_config(path)
  tied = bool(hf.get("tie_word_embeddings", False))
  with open_checkpoint(path) as ckpt:
    name, comps = mappings.components_for(ckpt.keys(), tied_embeddings=tied, layout=layout)
    if root is not None:
      if len(comps) != 1:
        raise ValueError(f"root: layout {name} has {len(comps)} components; root= applies to "
                         "single-component layouts only")
      comps = [dataclasses.replace(comps[0], dst=root)]
    steps, report = plan(ckpt, comps, flat, model_config=model_config, layout=name)
    report.dtype = dtype
    raise_if_bad(report, allow_unexpected)
    out: dict[str, np.ndarray] = {}
    stream(ckpt, steps, flat, dtype, sink or out.__setitem__, report)
  return out, report


# ------------------------------------------------------------------------------------------------
def _model_config(config):
  return config.model if "model" in config else config


def _check_llm_config(mc, hf: dict, source: str) -> None:
  """Fields that shapes cannot reveal (RoPE base, norm eps) must agree with ``config.json``."""
  text = hf.get("text_config", hf)
  if text.get("model_type", "llama") != "llama":
    return
  theta = text.get("rope_theta", (text.get("rope_parameters") or {}).get("rope_theta"))
  eps = text.get("rms_norm_eps")
  for field, value in (("rope_theta", theta), ("norm_eps", eps)):
    if value is not None and abs(float(value) - float(mc.llm[field])) > 1e-12 * max(1, value):
      raise CheckpointMismatch(f"{source}/config.json has {field}={value}, config.model.llm."
                               f"{field}={mc.llm[field]}: set the config field to the checkpoint's")
  # The architecture, named by setting (the shape checks would name a tensor instead; plan()
  # names config.model.llm.depth itself).
  sizes = (("hidden_size", "width"), ("num_attention_heads", "heads"),
           ("num_key_value_heads", "kv_heads"),
           ("intermediate_size", "mlp_dim"))
  for hf_field, field in sizes:
    value = text.get(hf_field)
    if value is not None and int(value) != int(mc.llm[field]):
      raise CheckpointMismatch(f"{source}/config.json has {hf_field}={value}, config.model.llm."
                               f"{field}={mc.llm[field]}: a checkpoint of another architecture")
  vocab = text.get("vocab_size")
  if vocab is not None and int(vocab) < int(mc.llm.vocab_size):  # a larger one may be padding
    raise CheckpointMismatch(f"{source}/config.json has vocab_size={vocab}, config.model.llm."
                             f"vocab_size={mc.llm.vocab_size}: a checkpoint of another vocabulary")


_INIT_FNS: dict = {}  # (config json, paths) -> jitted init: a second load reuses the compile


def init_leaves(config, rng, paths: Sequence[str]) -> dict[str, Any]:
  """``fisjax.init_params`` for ``paths`` only: the outer jit drops the unused initialisers, so
  a 7B model's LLM and vision weights are never drawn (nor held) just to be overwritten."""
  import jax  # noqa: PLC0415

  import fisjax  # noqa: PLC0415

  paths = tuple(paths)
  if not paths:
    return {}
  key = (config.to_json_best_effort(sort_keys=True), paths)
  if key not in _INIT_FNS:
    frozen = copy.deepcopy(config)

    def init(k):
      flat = flatten(fisjax.init_params(frozen, k))
      return {p: flat[p] for p in paths}

    if len(_INIT_FNS) >= 4:
      _INIT_FNS.pop(next(iter(_INIT_FNS)))
    _INIT_FNS[key] = jax.jit(init)
  return _INIT_FNS[key](rng)


def abstract_params(config) -> dict:
  """``jax.eval_shape`` of ``fisjax.init_params``: the target tree, no memory."""
  import jax  # noqa: PLC0415

  import fisjax  # noqa: PLC0415

  return jax.eval_shape(lambda k: fisjax.init_params(config, k), jax.random.key(0))


def load_pretrained(config, path: str | os.PathLike | Sequence[str | os.PathLike], *,
                    rng=None, dtype: str = "float32", layout: str | None = None,
                    allow_unexpected: bool = False, as_numpy: bool = False):
  """FiS params from pretrained checkpoints: ``init_params``, overwritten by the checkpoint.

  ::

      params, report = fisjax.weights.load_pretrained(config, "/ckpt/openvla-7b")
      print(report.summary())

  Args:
    config: the full config or ``config.model``.
    path: a checkpoint (file or directory; the layout is detected: OpenVLA / Prismatic, HF
      LLaMA / SigLIP / DINOv2, timm ViT), or a list of them that together fill the model
      (e.g. a LLaMA-2 directory, a SigLIP file and a DINOv2 file). A parameter given by two
      checkpoints is an error.
    rng: PRNG key for the parameters left at init (default ``jax.random.key(config.seed)``).
    dtype: ``"float32"`` (training, fp32 master weights) or ``"bfloat16"``.
    layout: force a layout (single checkpoint only).
    allow_unexpected: warn about keys no rule explains instead of failing.
    as_numpy: return NumPy arrays (host memory only) instead of JAX arrays.

  Returns:
    ``(params, report)``: params a nested dict shaped as ``fisjax.init_params(config, rng)``,
    report a :class:`LoadReport`.

  Raises:
    CheckpointMismatch: a missing, mis-shaped or (unless allowed) unexpected key, named with
      both shapes; or a config field the checkpoint's config.json contradicts.
  """
  import jax  # noqa: PLC0415

  mc = _model_config(config)
  paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
  if layout is not None and len(paths) != 1:
    raise ValueError("layout: applies to a single checkpoint, got several paths")
  target = flatten(abstract_params(config))
  out: dict[str, Any] = {}
  report = LoadReport(dtype=dtype)

  def sink(p, arr):
    if p in out:
      raise CheckpointMismatch(f"fisjax {p!r} is given by two of the checkpoints {paths}")
    out[p] = arr if as_numpy else jax.device_put(arr)

  for p in paths:
    p = os.fspath(p)
    hf = _hf_config(p)
    if hf:
      _check_llm_config(mc, hf, p)
    _, r = convert_checkpoint(p, target, layout=layout, dtype=dtype,
                              allow_unexpected=allow_unexpected, model_config=mc, sink=sink)
    report.merge(r)
  report.dtype = dtype
  report.left_at_init = sorted(p for p in target if p not in out)
  if rng is None:
    rng = jax.random.key(int(config.get("seed", 0)) if "model" in config else 0)
  init = init_leaves(config, rng, report.left_at_init)
  for p, v in init.items():
    v = v.astype(DTYPES[dtype]) if dtype != "float32" else v
    out[p] = np.asarray(v) if as_numpy else v
  return unflatten({p: out[p] for p in target}), report
