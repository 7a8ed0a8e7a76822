"""Key maps from checkpoint layouts onto fisjax parameter paths: one small table per source.

A :class:`Table` lists, for one component (an LLM, a vision tower, a projector) in one source
layout, which checkpoint key becomes which fisjax parameter and how the tensor is rearranged
(:class:`Op`), and which keys are deliberately not used (:class:`Skip`, with the reason).
``{i}`` in a template is a block index. Targets are relative to the component's place in the
fisjax tree (``llm``, ``vision/dino``, ...), which :func:`components_for` decides from the keys.

Conventions on the fisjax side (``fisjax/models/llama.py`` and ``vit.py``): Dense kernels are
``[in, out]`` (the transpose of torch's ``Linear.weight [out, in]``), convolution kernels
``[kh, kw, in, out]`` (torch ``[out, in, kh, kw]``), norms have ``scale``/``bias``, position
embeddings are ``[1, T, W]``, LayerScale vectors ``ls1``/``ls2``.

The sources:

- ``llama_hf``: ``LlamaForCausalLM`` (LLaMA-2). HF's q/k projections are already permuted for
  its ``rotate_half`` RoPE, which fisjax uses too, so they map without a permutation.
- ``siglip_hf``: ``SiglipVisionModel`` (or the vision half of ``SiglipModel``).
- ``dinov2_hf``: ``Dinov2Model`` / ``Dinov2WithRegistersModel``, with both the key names that
  transformers 5 writes (``attention.q_proj``) and those of the checkpoints on the Hub, written
  by transformers 4 (``attention.attention.query``).
- ``timm_vit``: timm's ``VisionTransformer`` (``vit_so400m_patch14_siglip_224``,
  ``vit_large_patch14_reg4_dinov2``): fused ``qkv``, LayerScale ``gamma`` (or ``scale_factor``,
  the name OpenVLA's HF code patches it to). timm's reg4 DINOv2 has the class position folded
  into ``cls_token`` and a position embedding over the patches only; the converter gives fisjax
  a zero class position, which computes the same thing.
- ``projector``: Prismatic's fused-GELU MLP, as ``fc1/fc2/fc3`` (OpenVLA's HF layout) or as
  ``projector.{0,2,4}`` (Prismatic's own ``nn.Sequential``).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable

import numpy as np

from fisjax.weights import posembed

Shape = tuple[int, ...]


# ------------------------------------------------------------------------------------------------
# Ops: how one checkpoint tensor becomes one or more fisjax arrays.

@dataclasses.dataclass(frozen=True)
class Op:
  """A tensor rearrangement.

  Attributes:
    name: for reports.
    apply: ``(x, target_shapes) -> tuple of arrays`` (one per target path).
    source_shape: ``(stored_shape, target_shapes) -> the stored shape this op needs``; equal
      to ``stored_shape`` when the op accepts it (position embeddings accept any grid).
  """
  name: str
  apply: Callable[[np.ndarray, tuple[Shape, ...]], tuple[np.ndarray, ...]]
  source_shape: Callable[[Shape, tuple[Shape, ...]], Shape]
  # (stored shape, output shape) -> whether the op resized (reported in the LoadReport).
  resized: Callable[[Shape, Shape], bool] = lambda stored, out: False


SAME = Op("same", lambda x, t: (x,), lambda s, t: t[0])
LINEAR = Op("linear", lambda x, t: (x.T,), lambda s, t: t[0][::-1])  # [out, in] -> [in, out]
CONV = Op("conv", lambda x, t: (x.transpose(2, 3, 1, 0),),
          lambda s, t: (t[0][3], t[0][2], t[0][0], t[0][1]))  # [O, I, kh, kw] -> [kh, kw, I, O]
# timm's fused qkv: weight [3W, W] -> q, k, v kernels [W, W]; bias [3W] -> three [W].
QKV_WEIGHT = Op("qkv", lambda x, t: tuple(w.T for w in np.split(x, 3, axis=0)),
                lambda s, t: (3 * t[0][1], t[0][0]))
QKV_BIAS = Op("qkv", lambda x, t: tuple(np.split(x, 3, axis=0)), lambda s, t: (3 * t[0][0],))
# A tied LM head (tie_word_embeddings): the embedding [V, D] is also the head kernel [D, V].
TIED_EMBED = Op("tied", lambda x, t: (x, x.T), lambda s, t: t[0])


def pos_embed_op(method: str, class_row: bool) -> Op:
  """Position embedding -> fisjax ``pos_embed [1, class_row + G*G, W]``, resized if needed.

  The stored tensor is ``[N, W]`` (HF SigLIP's ``nn.Embedding``) or ``[1, N, W]``; its rows are
  a square grid, plus a leading class row or not. When fisjax has a class row and the source
  has none (timm's reg4 DINOv2, whose class position is folded into ``cls_token``), a zero row
  is put in front. The grid is resampled with ``method`` (:mod:`fisjax.weights.posembed`) when
  the config's image size gives another grid.
  """
  def rows(s: Shape) -> int | None:
    if len(s) == 2:
      return s[0]
    if len(s) == 3 and s[0] == 1:
      return s[1]
    return None

  def has_class(n: int) -> bool | None:
    if class_row and math.isqrt(n - 1) ** 2 == n - 1 and n > 1:
      return True
    if math.isqrt(n) ** 2 == n:
      return False
    return None

  def source_shape(s: Shape, t: tuple[Shape, ...]) -> Shape:
    n = rows(s)
    if n is None or s[-1] != t[0][-1] or has_class(n) is None:
      return t[0]  # not a [N, W] / [1, N, W] grid of the right width: report the fisjax shape
    return s

  def apply(x: np.ndarray, t: tuple[Shape, ...]) -> tuple[np.ndarray, ...]:
    x = x.reshape((1,) + x.shape[-2:])
    if class_row and not has_class(x.shape[1]):
      x = np.concatenate([np.zeros_like(x[:, :1]), x], axis=1)
    grid = math.isqrt(t[0][1] - int(class_row))
    return (posembed.resize_pos_embed(x, int(class_row), grid, method),)

  def resized(stored: Shape, out: Shape) -> bool:
    return math.isqrt(rows(stored)) ** 2 != math.isqrt(out[1] - int(class_row)) ** 2

  return Op(f"pos_embed({method})", apply, source_shape, resized)


def _vocab_rows(transpose: bool) -> Op:
  """Embedding / LM head ``[V', D]`` with ``V' >= V``: rows past the config's vocabulary dropped.

  OpenVLA pads LLaMA-2's 32000-piece vocabulary (+ its ``<PAD>`` id 32000) to 32064 rows
  (``pad_to_multiple_of=64``); its action tokens are ids ``32000 - 1 .. 32000 - 256`` (counted
  from the tokenizer's 32000, not from the padded size), so with ``llm.vocab_size = 32000`` the
  fisjax :class:`~fisjax.tokenizers.ActionTokenizer` gives OpenVLA's ids and the dropped rows
  are ones no target ever uses.
  """
  def source_shape(s: Shape, t: tuple[Shape, ...]) -> Shape:
    rows, d = (t[0][1], t[0][0]) if transpose else t[0]
    return s if len(s) == 2 and s[1] == d and s[0] >= rows else (rows, d)

  def apply(x: np.ndarray, t: tuple[Shape, ...]) -> tuple[np.ndarray, ...]:
    rows = t[0][1] if transpose else t[0][0]
    return (x[:rows].T if transpose else x[:rows],)

  return Op("vocab_rows", apply, source_shape, lambda stored, out: stored[0] != max(out))


# ------------------------------------------------------------------------------------------------
# Tables.

@dataclasses.dataclass(frozen=True)
class Rule:
  """``src`` (checkpoint key template) -> ``dst`` (fisjax path templates) through ``op``.

  ``droppable``: the fisjax model may not build this parameter (vision blocks past
  ``vision.feature_layer``); then the key is skipped, not an error.
  """
  src: str
  dst: tuple[str, ...]
  op: Op = SAME
  droppable: bool = False


@dataclasses.dataclass(frozen=True)
class Skip:
  """Checkpoint keys (a template; ``*`` matches anything) that fisjax does not use, and why."""
  src: str
  why: str


def _regex(template: str) -> re.Pattern:
  pattern = re.escape(template).replace(r"\{i\}", r"(?P<i>\d+)").replace(r"\*", ".*")
  return re.compile(pattern + "$")


@dataclasses.dataclass(frozen=True)
class Table:
  """The key map of one component in one source layout.

  Attributes:
    name: the layout's name (``llama_hf``, ...).
    rules, skips: see :class:`Rule`, :class:`Skip`.
    block: template of a key every block has (counts the checkpoint's blocks).
    strip: optional inner prefixes removed before matching (``vision_model.``).
  """
  name: str
  rules: tuple[Rule, ...]
  skips: tuple[Skip, ...] = ()
  block: str | None = None
  strip: tuple[str, ...] = ()

  def __post_init__(self):
    object.__setattr__(self, "_compiled", [(_regex(r.src), r) for r in self.rules])
    object.__setattr__(self, "_skips", [(_regex(s.src), s) for s in self.skips])

  def match(self, key: str) -> tuple[Rule, tuple[str, ...], dict] | None:
    """``(rule, fisjax paths relative to the component, groups)`` for a key, or None."""
    for prefix in self.strip:
      if key.startswith(prefix):
        key = key[len(prefix):]
        break
    for regex, rule in self._compiled:
      m = regex.match(key)
      if m:
        groups = m.groupdict()
        return rule, tuple(d.format(**groups) for d in rule.dst), groups
    return None

  def skip_reason(self, key: str) -> str | None:
    for prefix in self.strip:
      if key.startswith(prefix):
        key = key[len(prefix):]
        break
    for regex, skip in self._skips:
      if regex.match(key):
        return skip.why
    return None

  def source_key(self, path: str) -> str | None:
    """The checkpoint key (template filled in) that would give fisjax ``path`` (for messages)."""
    for rule in self.rules:
      for d in rule.dst:
        m = _regex(d).match(path)
        if m:
          return rule.src.format(**m.groupdict())
    return None

  def block_indices(self, keys) -> set[int]:
    if self.block is None:
      return set()
    regex = _regex(self.block + "*")
    found = set()
    for key in keys:
      for prefix in ("",) + self.strip:
        if key.startswith(prefix):
          m = regex.match(key[len(prefix):])
          if m:
            found.add(int(m.group("i")))
    return found


def _linear(src: str, dst: str, bias: bool = True, **kw) -> list[Rule]:
  rules = [Rule(f"{src}.weight", (f"{dst}/kernel",), LINEAR, **kw)]
  if bias:
    rules.append(Rule(f"{src}.bias", (f"{dst}/bias",), SAME, **kw))
  return rules


def _norm(src: str, dst: str, bias: bool = True, **kw) -> list[Rule]:
  rules = [Rule(f"{src}.weight", (f"{dst}/scale",), SAME, **kw)]
  if bias:
    rules.append(Rule(f"{src}.bias", (f"{dst}/bias",), SAME, **kw))
  return rules


def llama_hf(tied: bool = False, padded_vocab: bool = False) -> Table:
  """``LlamaForCausalLM`` -> ``fisjax.models.llama.Llama`` (relative to ``llm``).

  ``padded_vocab``: the embedding and head may have more rows than ``llm.vocab_size``
  (OpenVLA's padding, see :func:`_vocab_rows`); they are cut to the config's vocabulary.
  """
  b = "model.layers.{i}"
  rules = [
      *_norm(f"{b}.input_layernorm", "block_{i}/attn_norm", bias=False),
      *[r for p in "qkvo" for r in _linear(f"{b}.self_attn.{p}_proj", f"block_{{i}}/attn/{p}",
                                           bias=False)],
      *_norm(f"{b}.post_attention_layernorm", "block_{i}/mlp_norm", bias=False),
      *[r for p in ("gate", "up", "down")
        for r in _linear(f"{b}.mlp.{p}_proj", f"block_{{i}}/mlp/{p}", bias=False)],
      *_norm("model.norm", "final_norm", bias=False),
  ]
  if tied:
    rules.append(Rule("model.embed_tokens.weight", ("embed/embedding", "lm_head/kernel"),
                      TIED_EMBED))
  elif padded_vocab:
    rules += [Rule("model.embed_tokens.weight", ("embed/embedding",), _vocab_rows(False)),
              Rule("lm_head.weight", ("lm_head/kernel",), _vocab_rows(True))]
  else:
    rules += [Rule("model.embed_tokens.weight", ("embed/embedding",)),
              *_linear("lm_head", "lm_head", bias=False)]
  skips = (Skip(f"{b}.self_attn.rotary_emb.inv_freq",
                "a RoPE buffer (fisjax computes the frequencies from llm.rope_theta)"),)
  return Table("llama_hf", tuple(rules), skips, block=f"{b}.")


def _vit_block(prefix: str, norm1: str, attn: dict[str, str], norm2: str, fc1: str, fc2: str,
               ls: tuple[str, ...] = ()) -> list[Rule]:
  """The rules of one pre-LN ViT block (``prefix`` holds ``{i}``)."""
  d = "block_{i}"
  rules = [*_norm(f"{prefix}.{norm1}", f"{d}/norm1", droppable=True),
           *_norm(f"{prefix}.{norm2}", f"{d}/norm2", droppable=True),
           *_linear(f"{prefix}.{fc1}", f"{d}/mlp/fc1", droppable=True),
           *_linear(f"{prefix}.{fc2}", f"{d}/mlp/fc2", droppable=True)]
  for p, src in attn.items():
    rules += _linear(f"{prefix}.{src}", f"{d}/attn/{p}", droppable=True)
  for j, src in enumerate(ls):
    rules.append(Rule(f"{prefix}.{src}", (f"{d}/ls{j % 2 + 1}",), SAME, droppable=True))
  return rules


def siglip_hf() -> Table:
  """``SiglipVisionModel`` -> the SigLIP ``ViT`` (relative to ``vision/siglip``)."""
  e = "embeddings"
  rules = [Rule(f"{e}.patch_embedding.weight", ("patch_embed/kernel",), CONV),
           Rule(f"{e}.patch_embedding.bias", ("patch_embed/bias",)),
           Rule(f"{e}.position_embedding.weight", ("pos_embed",), pos_embed_op("plain", False)),
           *_vit_block("encoder.layers.{i}", "layer_norm1",
                       {"q": "self_attn.q_proj", "k": "self_attn.k_proj", "v": "self_attn.v_proj",
                        "o": "self_attn.out_proj"}, "layer_norm2", "mlp.fc1", "mlp.fc2")]
  skips = (Skip("post_layernorm.*", "the final LayerNorm (fisjax takes features before it)"),
           Skip("head.*", "the attention-pool (MAP) head (unused by Prismatic and FiS)"),
           Skip("text_model.*", "SigLIP's text tower"),
           Skip("logit_scale", "SigLIP's contrastive temperature"),
           Skip("logit_bias", "SigLIP's contrastive bias"),
           Skip("embeddings.position_ids", "a buffer"))
  return Table("siglip_hf", tuple(rules), skips, block="encoder.layers.{i}.",
               strip=("vision_model.",))


def dinov2_hf(registers: bool) -> Table:
  """``Dinov2Model`` / ``Dinov2WithRegistersModel`` -> the DINOv2 ``ViT`` (``vision/dino``).

  The two HF classes resize position embeddings differently (``Dinov2WithRegistersModel``
  with antialiasing), hence ``registers``.
  """
  e = "embeddings"
  method = "antialias" if registers else "plain"
  rules = [Rule(f"{e}.patch_embeddings.projection.weight", ("patch_embed/kernel",), CONV),
           Rule(f"{e}.patch_embeddings.projection.bias", ("patch_embed/bias",)),
           Rule(f"{e}.position_embeddings", ("pos_embed",), pos_embed_op(method, True)),
           Rule(f"{e}.cls_token", ("cls_token",)),
           Rule(f"{e}.register_tokens", ("reg_tokens",))]
  ls = ("layer_scale1.lambda1", "layer_scale2.lambda1")
  # transformers 5 names, then the transformers 4 names of the checkpoints on the Hub.
  rules += _vit_block("encoder.layer.{i}", "norm1",
                      {p: f"attention.{p}_proj" for p in "qkvo"}, "norm2", "mlp.fc1", "mlp.fc2",
                      ls)
  old = {"q": "attention.attention.query", "k": "attention.attention.key",
         "v": "attention.attention.value", "o": "attention.output.dense"}
  rules += [r for r in _vit_block("encoder.layer.{i}", "norm1", old, "norm2", "mlp.fc1",
                                  "mlp.fc2") if "attn" in r.dst[0]]
  skips = (Skip(f"{e}.mask_token", "the iBOT mask token (pretraining only)"),
           Skip("layernorm.*", "the final LayerNorm (fisjax takes features before it)"),
           Skip("classifier.*", "an image-classification head"))
  return Table("dinov2_hf", tuple(rules), skips, block="encoder.layer.{i}.",
               strip=("dinov2.",))


def timm_vit(class_token: bool) -> Table:
  """timm ``VisionTransformer`` -> a fisjax ``ViT`` (SigLIP without, DINOv2 with class token)."""
  rules = [Rule("patch_embed.proj.weight", ("patch_embed/kernel",), CONV),
           Rule("patch_embed.proj.bias", ("patch_embed/bias",)),
           Rule("pos_embed", ("pos_embed",), pos_embed_op("antialias", class_token))]
  if class_token:
    rules += [Rule("cls_token", ("cls_token",)), Rule("reg_token", ("reg_tokens",))]
  b = "blocks.{i}"
  rules += [Rule(f"{b}.attn.qkv.weight", tuple(f"block_{{i}}/attn/{p}/kernel" for p in "qkv"),
                 QKV_WEIGHT, droppable=True),
            Rule(f"{b}.attn.qkv.bias", tuple(f"block_{{i}}/attn/{p}/bias" for p in "qkv"),
                 QKV_BIAS, droppable=True)]
  rules += [r for r in _vit_block(b, "norm1", {"o": "attn.proj"}, "norm2", "mlp.fc1", "mlp.fc2",
                                  ("ls1.gamma", "ls2.gamma", "ls1.scale_factor",
                                   "ls2.scale_factor"))]
  skips = (Skip("norm.*", "the final LayerNorm (fisjax takes features before it)"),
           Skip("fc_norm.*", "the pooled-feature LayerNorm"),
           Skip("attn_pool.*", "the attention-pool (MAP) head (unused by Prismatic and FiS)"),
           Skip("head.*", "a classification head"))
  return Table("timm_siglip" if not class_token else "timm_dinov2", tuple(rules), skips,
               block=f"{b}.")


def projector() -> Table:
  """Prismatic's fused-GELU MLP projector -> ``projector/fc{1,2,3}``."""
  rules = []
  for j, native in zip((1, 2, 3), (0, 2, 4)):
    rules += _linear(f"fc{j}", f"fc{j}") + _linear(f"projector.{native}", f"fc{j}")
  return Table("prismatic_projector", tuple(rules))


# ------------------------------------------------------------------------------------------------
# Layouts: which tables, at which key prefix, fill which fisjax subtree.

@dataclasses.dataclass(frozen=True)
class Component:
  """One table applied to the keys under ``src_prefix``, writing under fisjax ``dst``.

  ``depth_field``: the config field that must equal the checkpoint's block count.
  """
  table: Table
  src_prefix: str
  dst: str
  depth_field: str | None = None


LLM = ("llm", "llm.depth")
SIGLIP = ("vision/siglip", "vision.siglip.depth")
DINO = ("vision/dino", "vision.dino.depth")


def _tower(keys: list[str], prefix: str) -> tuple[Table, tuple[str, str]]:
  """A timm tower under ``prefix``: DINOv2 if it has a class token, else SigLIP."""
  dino = f"{prefix}cls_token" in keys
  return timm_vit(class_token=dino), (DINO if dino else SIGLIP)


def components_for(keys: list[str], tied_embeddings: bool = False,
                   layout: str | None = None) -> tuple[str, list[Component]]:
  """Detects a checkpoint's layout from its keys.

  Args:
    keys: all checkpoint keys.
    tied_embeddings: LLaMA layouts only: the LM head is the embedding (no ``lm_head.weight``).
    layout: force one of ``LAYOUTS`` instead of detecting.

  Returns:
    ``(layout name, components)``.
  """
  keyset = set(keys)
  has = lambda prefix: any(k.startswith(prefix) for k in keys)
  if layout is None:
    if has("vision_backbone.") or has("language_model.") or has("llm_backbone."):
      layout = "prismatic"
    elif has("model.layers.") or "model.embed_tokens.weight" in keyset:
      layout = "llama_hf"
    elif has("vision_model.") or "embeddings.patch_embedding.weight" in keyset:
      layout = "siglip_hf"
    elif "embeddings.patch_embeddings.projection.weight" in keyset or has("dinov2."):
      layout = "dinov2_hf"
    elif "patch_embed.proj.weight" in keyset:
      layout = "timm_vit"
    else:
      raise ValueError(f"cannot tell the checkpoint layout from its {len(keys)} keys (first: "
                       f"{sorted(keys)[:5]}); pass layout= one of {LAYOUTS}")
  if layout not in LAYOUTS:
    raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
  if layout == "llama_hf":
    return layout, [Component(llama_hf(tied_embeddings), "", *LLM)]
  if layout == "siglip_hf":
    return layout, [Component(siglip_hf(), "", *SIGLIP)]
  if layout == "dinov2_hf":
    registers = any(k.endswith("embeddings.register_tokens") for k in keys)
    return layout, [Component(dinov2_hf(registers), "", *DINO)]
  if layout == "timm_vit":
    return layout, [Component(*_tower_component(keys, ""))]
  comps = []
  # OpenVLA's HF layout and Prismatic's own (training checkpoints, flattened with ".").
  for prefix in ("vision_backbone.featurizer.", "vision_backbone.fused_featurizer.",
                 "vision_backbone.dino_featurizer.", "vision_backbone.siglip_featurizer."):
    if has(prefix):
      comps.append(Component(*_tower_component(keys, prefix)))
  if has("projector."):  # fc1/fc2/fc3 (OpenVLA) or projector.0/2/4 (Prismatic)
    comps.append(Component(projector(), "projector.", "projector"))
  for prefix in ("language_model.", "llm_backbone.llm."):
    if has(prefix):
      comps.append(Component(llama_hf(tied_embeddings, padded_vocab=True), prefix, *LLM))
  return layout, comps


def _tower_component(keys: list[str], prefix: str):
  table, (dst, depth_field) = _tower(keys, prefix)
  return table, prefix, dst, depth_field


LAYOUTS = ("prismatic", "llama_hf", "siglip_hf", "dinov2_hf", "timm_vit")
