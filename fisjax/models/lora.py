"""LoRA on the LLM blocks' dense layers, as a transformation of the params tree.

A LoRA run's params are the model's own tree plus one subtree ``"lora"`` that mirrors the paths
of the adapted kernels::

    params["llm"]["block_3"]["attn"]["q"]["kernel"]            [D_in, D_out]  the base weight
    params["lora"]["llm"]["block_3"]["attn"]["q"]["a"]         [D_in, r]      N(0, 1 / D_in)
    params["lora"]["llm"]["block_3"]["attn"]["q"]["b"]         [r, D_out]     zeros

and the model computes ``x @ kernel + (alpha / r) (x @ a) @ b`` (Hu et al. 2021; ``b = 0`` at
the start, so the first step's model is the base model). Because the adapter lives beside the
model's params rather than in its init, the model's params are unchanged, and the FSDP sharding
rules (on shapes) apply to the factors as to any parameter. Two ways to run it:

- training, :func:`attach`: the factors are put beside their kernel (``lora_a`` = (alpha / r) a,
  ``lora_b`` = b), and :class:`fisjax.models.layers.Dense` adds the low-rank path inside the
  block. No merged kernel exists and the frozen kernel gets no gradient: merging outside the
  blocks kept every block's merged kernel alive through the backward pass (12 GiB of bf16
  kernels at fis7b's size) and formed each one's full-size gradient (docs/benchmarks.md,
  "Training memory").
- inference and export, :func:`merge`: ``kernel + (alpha / r) a @ b``, the model's own tree.

Targets (``config.model.lora.targets``) are regular expressions that must match the whole dense
name inside a block, ``q``, ``k``, ``v``, ``o`` (``attn``), ``gate``, ``up``, ``down`` (``mlp``),
or its ``group/name`` form (``attn/q``); see :mod:`fisjax.models.llama`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from fisjax.models import init_rng, layers

#: The params key of the adapter subtree.
KEY = "lora"
#: Kernels LoRA may adapt: ``llm/block_{i}/{group}/{name}/kernel``.
_BLOCK_KERNEL = re.compile(r"^llm/block_(\d+)/(\w+)/(\w+)/kernel$")


def _paths(tree: Any) -> dict[str, Any]:
  """``{"a/b/c": leaf}`` of a nested dict (leaves may be ``jax.ShapeDtypeStruct``)."""
  out = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
    out["/".join(str(getattr(k, "key", k)) for k in path)] = leaf
  return out


def enabled(lora_config: Mapping | None) -> bool:
  """True when ``config.model.lora`` asks for adapters (``rank > 0``)."""
  return lora_config is not None and int(lora_config.get("rank", 0)) > 0


def target_paths(params: Mapping, targets: Sequence[str] | str) -> list[str]:
  """The kernels of ``params`` (base tree, no ``"lora"``) that ``targets`` select, sorted.

  Raises:
    ValueError: a pattern that matches no kernel, naming ``config.model.lora.targets``, the
      pattern and the names there are.
  """
  targets = (targets,) if isinstance(targets, str) else tuple(targets)
  if not targets:
    raise ValueError("config.model.lora.targets: empty; expected dense names such as "
                     "('q', 'k', 'v', 'o', 'gate', 'up', 'down')")
  names, hits, used = set(), [], set()
  for path in _paths({k: v for k, v in params.items() if k != KEY}):
    m = _BLOCK_KERNEL.match(path)
    if m is None:
      continue
    group, name = m.group(2), m.group(3)
    names.add(name)
    for t in targets:
      if re.fullmatch(t, name) or re.fullmatch(t, f"{group}/{name}"):
        hits.append(path)
        used.add(t)
  unused = [t for t in targets if t not in used]
  if unused:
    raise ValueError(f"config.model.lora.targets: {unused} match no dense layer of the LLM "
                     f"blocks (llm/block_<i>/<group>/<name>/kernel); the names are "
                     f"{sorted(names) or 'none (the params have no llm blocks)'}")
  return sorted(set(hits))


def _set(tree: dict, path: str, value: Any) -> None:
  *parents, leaf = path.split("/")
  for p in parents:
    tree = tree.setdefault(p, {})
  tree[leaf] = value


def init(params: Mapping, lora_config: Mapping, rng: jax.Array) -> dict:
  """The adapter subtree for ``params`` (float32 factors; ``a`` random, ``b`` zero).

  Args:
    params: the model's params (or their ``jax.eval_shape``), without ``"lora"``.
    lora_config: ``config.model.lora`` (``rank``, ``alpha``, ``targets``).
    rng: PRNG key for the ``a`` factors (one draw, cut in path order).

  Returns:
    ``{"llm": {"block_i": {group: {name: {"a": [D_in, r], "b": [r, D_out]}}}}}``.
  """
  rank = int(lora_config["rank"])
  if rank < 1:
    raise ValueError(f"config.model.lora.rank: expected >= 1 for adapters, got {rank}")
  flat = _paths(params)
  paths = target_paths(params, lora_config["targets"])
  d_ins = [flat[path].shape[0] for path in paths]
  # One draw for every ``a`` (the init PRNG): one threefry draw per adapter took minutes to
  # compile at 7B (224 adapters).
  noise = jax.random.normal(init_rng.init_key(rng), (sum(d_ins) * rank,), jnp.float32)
  out: dict = {}
  start = 0
  for path, d_in in zip(paths, d_ins):
    a = noise[start: start + d_in * rank].reshape(d_in, rank) / d_in ** 0.5
    start += d_in * rank
    _set(out, path[: -len("/kernel")], {"a": a, "b": jnp.zeros((rank, flat[path].shape[1]),
                                                            jnp.float32)})
  return out


def scale(lora_config: Mapping) -> float:
  """``alpha / rank``, the factor of ``a @ b``."""
  return float(lora_config["alpha"]) / int(lora_config["rank"])


def merge(params: Mapping, lora_config: Mapping | None, dtype: Any = None) -> dict:
  """The model's params with the adapters folded in: ``kernel + scale * a @ b``; the
  ``"lora"`` subtree is dropped. Params without it come back unchanged.

  Args:
    params: a LoRA run's params (base tree + ``"lora"``).
    lora_config: ``config.model.lora`` (for ``alpha`` and ``rank``); may be None only when
      ``params`` has no adapters.
    dtype: dtype of each merged kernel; default that of the base kernel. The train step passes
      the compute dtype: the model casts kernels to it anyway, so the sum is rounded once.

  Returns:
    A nested dict shaped as the model's params (``fisjax.init_params``).
  """
  def fold(node, a, b, s):
    w = node["kernel"]
    delta = jnp.matmul(a.astype(jnp.float32), b.astype(jnp.float32))
    node["kernel"] = (w.astype(jnp.float32) + s * delta).astype(dtype or w.dtype)
  return _each_adapted_node(params, lora_config, fold)


def attach(params: Mapping, lora_config: Mapping | None) -> dict:
  """The model's params with each adapter beside its kernel, for the low-rank path inside the
  blocks (:class:`fisjax.models.layers.Dense`); the ``"lora"`` subtree is dropped. Params
  without it come back unchanged. Same model as :func:`merge` (up to rounding).

  Args:
    params: a LoRA run's params (base tree + ``"lora"``).
    lora_config: ``config.model.lora``; may be None only when ``params`` has no adapters.

  Returns:
    The model's params where each adapted dense node holds ``kernel`` [D_in, D_out] (the base
    weight, as stored), ``lora_a`` [D_in, r] = (alpha / r) a and ``lora_b`` [r, D_out] = b.
  """
  def place(node, a, b, s):
    node[layers.LORA_A], node[layers.LORA_B] = s * a, b  # (x @ s a) @ b = s (x @ a) @ b
  return _each_adapted_node(params, lora_config, place)


def _each_adapted_node(params: Mapping, lora_config: Mapping | None, edit) -> dict:
  """A copy of ``params`` without the ``"lora"`` subtree, ``edit(node, a, b, scale)`` applied
  to each dense node that has an adapter (``node`` is the copy's dict, edited in place)."""
  if KEY not in params:
    return dict(params)
  if not enabled(lora_config):
    raise ValueError("params hold LoRA adapters but config.model.lora.rank is 0: the run's "
                     "config must come with its params")
  s = scale(lora_config)
  adapters = _paths(params[KEY])
  out = jax.tree.map(lambda x: x, {k: v for k, v in params.items() if k != KEY})
  for path in sorted({p.rsplit("/", 1)[0] for p in adapters}):
    node = out
    for p in path.split("/"):
      node = node[p]
    edit(node, adapters[path + "/a"], adapters[path + "/b"], s)
  return out
