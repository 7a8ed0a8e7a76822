"""The backbone every model variant shares: vision towers, projector, point tokens, LLaMA, System 2.

::

    [vision | (points) | (state) | text] -> llm blocks 0 .. L-1 -> LM head     (System 2)
                                  latent = hidden states entering block L-k  (what System 1 reads)

Sequence details (what the official code does, and where we differ):

- Vision tokens: DINOv2 and SigLIP patch features of each view concatenated on channels (DINO
  first, as Prismatic) and mapped by Prismatic's "fused-gelu-mlp" ``projector``
  (Linear(C, 4C), GELU, Linear(4C, D), GELU, Linear(D, D)); views are concatenated in token
  order. Prismatic / OpenVLA / the official FiS code put ``<s>`` before the vision tokens:
  ``config.model.system2_layout="openvla"`` builds ``[BOS | vision | prompt]`` (``fis7b.py``'s
  default, so pretrained blocks see what they were trained on); ``"vision_first"`` (the tiny
  config's, trained from scratch) ``[vision | BOS prompt]``. Our text tokens carry their own
  BOS (``fisjax.tokenizers.build_prompt``), moved in front of the vision tokens by the layout.
- The latent: the official code's modified LLaMA applies the final RMSNorm after any block
  range, so the hidden states entering block L-k that System 1 reads (and System 2's last k
  blocks continue from) are normed: ``config.model.latent_norm=True`` (``fis7b.py``). With
  ``False`` (the tiny config's) they are the raw residual stream, as an unmodified LLaMA has.
- Point tokens, ``config.model.pointcloud.encoder``. Both run the tokens through BOTH towers'
  blocks, up to the same feature layer, as the official code does
  (``vision_backbone(pc_tokens, pc_forward=True)`` with one input per tower), and through the
  same ``projector``, so the point features land in the embedding space the projector was
  aligned to. ``"official"`` (``fis7b.py``): the authors' Point-PN stages
  (``point_tokenizer/point_pn``, fisjax/models/point_pn.py: 1024 -> 512 -> 256 -> 128 centres,
  kNN 64, 128 tokens of 768), plus a learned per-index ``point_tokenizer/token_pos``, then two
  fused-GELU MLPs ``point_tokenizer/{dino,siglip}_proj`` into the towers' widths; the towers
  read the tokens alone (no cls / register tokens, no patch position), as ``pc_forward=True``.
  ``"fisjax"`` (``tiny.py``): ``point_tokenizer/tokenizer`` (3 stages of FPS, kNN, LayerNorm
  MLP, max-pool) gives DINO-width tokens, plus ``point_tokenizer/pos_embed`` (an MLP of the
  centres' xyz, Point-MAE style: the tokens carry no order of their own), a single linear map
  ``point_tokenizer/siglip_in`` (DINO width -> SigLIP width), and the towers' cls / register
  tokens in front (dropped at the output): fewer new parameters (3.4M at 7B sizes, against
  14.2M for the official encoder, mostly its two MLPs).

Parameter paths: ``vision/{dino,siglip}/...`` (fisjax/models/vit.py), ``projector/fc{1,2,3}``,
``point_tokenizer/...``, ``llm/...`` (fisjax/models/llama.py),
``state_encoder/fc{1,2}`` (the state token, read by either system). A variant adds its own
System 1 parameters (fisjax/models/fis.py, fisjax/models/baselines/).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt8

from fisjax import actions as actions_lib
from fisjax import spec as spec_lib
from fisjax.models import layers, llama, vit
from fisjax.models.point_pn import PointPN
from fisjax.models.pointcloud import PointTokenizer, resolve_fps, validate_point_cloud

S1_INPUTS = ("image", "point_cloud", "state")
S2_INPUTS = ("image", "language", "point_cloud", "state")
SYSTEM2_LAYOUTS = ("vision_first", "openvla")


class S2Output(NamedTuple):
  """What System 2 gives.

  Attributes:
    latent: [B, T2, D] compute dtype, hidden states entering block L-k at every S2 position
      (passed through the LLM's final RMSNorm when ``config.model.latent_norm``).
    latent_mask: [B, T2] bool, False on padding and on target tokens (System 1 never sees the
      answer), True elsewhere.
    logits: [B, L, V] float32, next-token logits at the TEXT positions (``logits[:, i]``
      predicts ``tokens[:, i + 1]``).
    cognition: [B, D] compute dtype, the final normed hidden state at the last latent-valid
      position (the last prompt token): the condition of the ``separate_head`` variant.
  """
  latent: Float[Array, "b t2 d"]
  latent_mask: Bool[Array, "b t2"]
  logits: Float[Array, "b l v"]
  cognition: Float[Array, "b d"]


Obs = dict[str, jax.Array]  # the model's observation (docs/design.md, "Model observations")


def system2_layout(c) -> str:
  """``config.model.system2_layout``, validated; runs saved before the field: "vision_first"."""
  layout = c.get("system2_layout", "vision_first")
  if layout not in SYSTEM2_LAYOUTS:
    raise ValueError(f"config.model.system2_layout: expected one of {SYSTEM2_LAYOUTS}, got "
                     f"{layout!r}")
  return layout


def _insert_after_bos(c, text: jax.Array, obs: jax.Array) -> jax.Array:
  """``[text[:, :1] | obs | text[:, 1:]]`` ("openvla") or ``[obs | text]`` along axis 1."""
  if system2_layout(c) == "openvla":
    return jnp.concatenate([text[:, :1], obs.astype(text.dtype), text[:, 1:]], axis=1)
  return jnp.concatenate([obs.astype(text.dtype), text], axis=1)


def _zeros_bool(b, n):
  return jnp.zeros((b, n), bool)


def _ones_bool(b, n):
  return jnp.ones((b, n), bool)


#: Values of ``config.model.pointcloud.encoder``: "fisjax" (:class:`PointTokenizer`, an xyz MLP
#: position, a linear map into SigLIP's width, the towers' cls / register tokens in front) or
#: "official" (the authors' Point-PN stages, :mod:`fisjax.models.point_pn`, a learned per-index
#: token position, two fused-GELU projectors, the towers without cls / register tokens).
POINT_ENCODERS = ("fisjax", "official")


def point_encoder(c) -> str:
  """``config.model.pointcloud.encoder``, checked (configs saved before the field: "fisjax")."""
  enc = c.pointcloud.get("encoder", "fisjax")
  if enc not in POINT_ENCODERS:
    raise ValueError(f"config.model.pointcloud.encoder: expected one of {POINT_ENCODERS}, got "
                     f"{enc!r}")
  if enc == "official":
    p = c.pointcloud
    e = p.get("embed_dim", 96)
    if not isinstance(e, int) or e < 3 or e % 3:
      raise ValueError("config.model.pointcloud.embed_dim: expected a positive multiple of 3 "
                       f"(the offset embedding needs stage widths divisible by 6), got {e!r}")
    n = len(p.num_groups)
    blocks = tuple(p.get("blocks", (2, 1, 1)))
    for name, value in (("group_size", tuple(p.group_size)), ("blocks", blocks)):
      if len(value) != n:
        raise ValueError(f"config.model.pointcloud.{name}: expected one entry per stage "
                         f"({n}, as num_groups {tuple(p.num_groups)}), got {value}")
  return enc


class PointEncoder(nn.Module):
  """Point cloud -> tokens for the DINO and the SigLIP tower (see the module docstring).

  Params, ``pointcloud.encoder="fisjax"``: ``tokenizer/...`` (fisjax/models/pointcloud.py),
  ``pos_embed/fc{1,2}``, ``siglip_in``. ``"official"``: ``point_pn/...``
  (fisjax/models/point_pn.py), ``token_pos`` [G, C], ``dino_proj/fc{1,2,3}``,
  ``siglip_proj/fc{1,2,3}`` (Prismatic's fused-GELU MLP, C -> 4C -> tower width -> tower width).
  """
  model_config: Any
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, points: jax.Array, rng: jax.Array | None):
    c = self.model_config
    wd, ws = c.vision.dino.width, c.vision.siglip.width
    if point_encoder(c) == "official":
      p = c.pointcloud
      tokens, _ = PointPN(
          num_groups=tuple(p.num_groups), group_size=tuple(p.group_size),
          embed_dim=p.get("embed_dim", 96), blocks=tuple(p.get("blocks", (2, 1, 1))),
          random_centres=p.random_centres, dtype=self.dtype, fps=p.get("fps", "xla"),
          name="point_pn")(points, rng)
      # The official tokens_pos: torch.randn, one vector per token index.
      pos = self.param("token_pos", nn.initializers.normal(1.0), tokens.shape[1:], jnp.float32)
      x = tokens.astype(self.dtype) + pos.astype(self.dtype)[None]
      w = x.shape[-1]
      return (layers.MLP((4 * w, wd, wd), act="gelu", dtype=self.dtype, name="dino_proj")(x),
              layers.MLP((4 * w, ws, ws), act="gelu", dtype=self.dtype, name="siglip_proj")(x))
    # .get: configs saved in checkpoints before the field existed have no pointcloud.fps.
    tokens, centres = PointTokenizer(
        num_groups=tuple(c.pointcloud.num_groups), group_size=tuple(c.pointcloud.group_size),
        width=wd, random_centres=c.pointcloud.random_centres, dtype=self.dtype,
        fps=c.pointcloud.get("fps", "xla"), name="tokenizer")(points, rng)
    x = tokens.astype(self.dtype) + layers.MLP((128, wd), act="gelu", dtype=self.dtype,
                                               name="pos_embed")(centres)
    return x, layers.dense(ws, self.dtype, "siglip_in")(x)


class VLM(nn.Module):
  """The shared backbone; ``config`` is ``config.model``. Variants subclass it (their ``setup``
  calls ``super().setup()`` first) and add System 1.

  Methods (apply with ``method=VLM.<name>``; pass ``rngs={"points": key}`` when
  ``pointcloud.random_centres``):
    system2(obs) -> S2Output
    system2_latent(obs) -> (latent, latent_mask): System 2 up to block L-k, for inference
    s2_prefill(obs, decode_len) / s2_decode_step(cache, tokens, positions): System 2 with a
      KV cache, for greedy decoding of its tokens (the same function as ``system2``)
    encode_images / encode_points / encode_images_and_points / encode_state
    init_all(obs, timesteps, noisy_actions): touches every parameter (for init)
  """
  config: Any

  def setup(self):
    c = self.config
    check_config(c)
    self.dtype = layers.compute_dtype(c.dtype)
    d = c.llm.width
    self.vision = vit.DinoSigLIP(c, self.dtype)
    vis = c.vision.dino.width + c.vision.siglip.width
    self.projector = layers.MLP((4 * vis, d, d), act="gelu", dtype=self.dtype)
    self.point_tokenizer = PointEncoder(c, self.dtype)
    self.llm = llama.Llama(c.llm, self.dtype)
    self.state_encoder = layers.MLP((d, d), act=c.get("s1_act", "gelu"), dtype=self.dtype)

  # --- encoders -----------------------------------------------------------------------------

  def encode_images(self, images: UInt8[Array, "b v s s 3"]) -> Float[Array, "b n d"]:
    """[B, V, S, S, 3] uint8 -> [B, V * patches, D] vision tokens."""
    return self.projector(self.vision(images))

  def encode_points(self, points: Float[Array, "b n 3"]) -> Float[Array, "b g d"]:
    """[B, N, 3] float32 (metres, world frame) -> [B, G, D] point tokens."""
    rng = self.make_rng("points") if self.config.pointcloud.random_centres else None
    dino_in, siglip_in = self.point_tokenizer(points, rng)
    return self.projector(self.vision.encode_tokens(dino_in, siglip_in, self._point_prefix()))

  def encode_images_and_points(self, images: UInt8[Array, "b v s s 3"],
                               points: Float[Array, "b n 3"]):
    """:meth:`encode_images` and :meth:`encode_points` with the point tokens packed beside the
    image patches in one pass of each tower and of the projector (``vit.ViT.encode_packed``;
    equal up to float rounding): -> ([B, V * patches, D], [B, G, D])."""
    rng = self.make_rng("points") if self.config.pointcloud.random_centres else None
    dino_in, siglip_in = self.point_tokenizer(points, rng)
    feats, point_feats = self.vision.encode_packed(images, dino_in, siglip_in,
                                                   self._point_prefix())
    n = feats.shape[1]
    out = self.projector(jnp.concatenate([feats, point_feats.astype(feats.dtype)], axis=1))
    return out[:, :n], out[:, n:]

  def _point_prefix(self) -> bool:
    """Whether the point tokens get the towers' cls / register tokens in front: the fisjax
    encoder's yes; the official code's ``pc_forward=True`` feeds the tokens to the blocks alone."""
    return point_encoder(self.config) == "fisjax"

  def encode_state(self, state: Float[Array, "b s"]) -> Float[Array, "b 1 d"]:
    """[B, S] float32 -> [B, 1, D] state token."""
    return self.state_encoder(state)[:, None]

  def _encode(self, obs, inputs) -> dict:
    """``{input name: tokens [B, n, D]}`` of the non-text observations in ``inputs``."""
    out = {}
    if ("image" in inputs and "point_cloud" in inputs
        and self.config.vision.get("pack_points", True)):
      out["image"], out["point_cloud"] = self.encode_images_and_points(obs["images"],
                                                                       obs["point_cloud"])
    else:
      if "image" in inputs:
        out["image"] = self.encode_images(obs["images"])
      if "point_cloud" in inputs:
        out["point_cloud"] = self.encode_points(obs["point_cloud"])
    if "state" in inputs:
      out["state"] = self.encode_state(obs["state"])
    return out

  def _observation_tokens(self, obs, inputs, encoded: dict | None = None) -> jax.Array:
    """Tokens of the non-text observations a system reads, in the order image, points, state;
    from ``encoded`` (:meth:`_encode` of a superset of ``inputs``) when given."""
    enc = self._encode(obs, inputs) if encoded is None else encoded
    parts = [enc[name] for name in ("image", "point_cloud", "state") if name in inputs]
    if not parts:
      return jnp.zeros((_batch_size(obs), 0, self.config.llm.width), self.dtype)
    return jnp.concatenate([p.astype(self.dtype) for p in parts], axis=1)

  # --- System 2 -----------------------------------------------------------------------------

  def _s2_sequence(self, obs, encoded=None):
    """(x [B, T2, D], valid [B, T2], positions [B, T2], number of non-text tokens).

    ``system2_layout="openvla"``: ``[BOS | vision | (points) | (state) | text after BOS]``, as
    Prismatic / OpenVLA build it; ``"vision_first"``: ``[vision | ... | BOS text]``. Either way
    ``h[:, n_pre:]`` are the hidden states that predict ``tokens[:, 1:]`` and the next token.
    """
    pre = self._observation_tokens(obs, self.config.system2_inputs, encoded)
    text = self.llm.embed_tokens(obs["tokens"]).astype(self.dtype)
    b, n_pre = pre.shape[:2]
    obs_valid = _ones_bool(b, n_pre)
    x = _insert_after_bos(self.config, text, pre)
    valid = _insert_after_bos(self.config, obs["token_mask"], obs_valid)
    positions = jnp.broadcast_to(jnp.arange(x.shape[1], dtype=jnp.int32), valid.shape)
    return x, valid, positions, n_pre

  def system2(self, obs: Obs) -> S2Output:
    """The whole VLM over ``[vision | (points) | (state) | text]``.

    Args:
      obs: ``images`` [B, V, S, S, 3] uint8 (if "image" in system2_inputs), ``point_cloud``,
        ``state`` (if listed), ``tokens`` [B, L] int32, ``token_mask`` [B, L] bool, and in
        training ``target_mask`` [B, L] bool.

    Returns:
      :class:`S2Output`.
    """
    c = self.config
    depth, k = c.llm.depth, c.s1_blocks
    latent, latent_mask, (positions, mask, n_pre) = self._s2_latent(obs)
    h, _ = self.llm.run_blocks(latent, positions, mask, depth - k, depth)
    logits = self.llm.logits(h[:, n_pre:])
    last = jnp.maximum(jnp.sum(latent_mask, axis=1) - 1, 0)
    normed = self.llm.normed(jnp.take_along_axis(h, last[:, None, None], axis=1)[:, 0])
    return S2Output(latent=latent, latent_mask=latent_mask, logits=logits, cognition=normed)

  def system2_latent(self, obs: Obs) -> tuple[Float[Array, "b t2 d"], Bool[Array, "b t2"]]:
    """Only what System 1 reads from System 2: ``(latent [B, T2, D], latent_mask [B, T2])``.

    Runs blocks ``0 .. L-k-1``; the last k blocks, the LM head and the cognition feature of
    :meth:`system2` are not computed (at inference System 1 is those k blocks).
    """
    latent, latent_mask, _ = self._s2_latent(obs)
    return latent, latent_mask

  def _s2_latent(self, obs, encoded=None):
    """(latent, latent_mask, (positions, mask, number of non-text tokens)) of System 2."""
    c = self.config
    x, valid, positions, n_pre = self._s2_sequence(obs, encoded)
    mask = layers.causal_mask(valid)
    latent, _ = self.llm.run_blocks(x, positions, mask, 0, c.llm.depth - c.s1_blocks)
    latent = self._latent_norm(latent)
    target = obs.get("target_mask")
    if target is None:
      target = jnp.zeros_like(obs["token_mask"])
    latent_mask = valid & ~_insert_after_bos(c, target, _zeros_bool(x.shape[0], n_pre))
    return latent, latent_mask, (positions, mask, n_pre)

  def _latent_norm(self, h):
    """The hidden states entering block L-k as System 1 and System 2's last k blocks read them:
    final-RMSNormed with ``latent_norm`` (the official code's LLaMA norms after any block
    range), unchanged otherwise."""
    if self.config.get("latent_norm", False):
      return self.llm.normed(h).astype(self.dtype)
    return h

  def _s2_cached(self, x, positions, mask, cache: llama.KVCache):
    """All LLM blocks on ``x`` with a cache of all blocks, in the two ranges of :meth:`system2`
    (blocks 0 .. L-k-1, :meth:`_latent_norm`, blocks L-k .. L-1), so the cached decode is the
    same function."""
    c = self.config
    split = c.llm.depth - c.s1_blocks
    part = lambda lo, hi: cache._replace(k=cache.k[lo:hi], v=cache.v[lo:hi])
    x, low = self.llm.run_blocks(x, positions, mask, 0, split, part(0, split))
    x, high = self.llm.run_blocks(self._latent_norm(x), positions, mask, split, c.llm.depth,
                                  part(split, c.llm.depth))
    return x, high._replace(k=low.k + high.k, v=low.v + high.v)

  def s2_prefill(self, obs, decode_len: int):
    """System 2 on the prompt with a KV cache of all blocks and ``decode_len`` free slots.

    Returns:
      (cache, logits [B, V] float32 at the last prompt token, position [B] int32 of the next
      token, which goes into slot ``T2`` of the cache).
    """
    c = self.config
    x, valid, positions, _ = self._s2_sequence(obs)
    b, t2 = valid.shape
    cache = llama.init_cache(c.llm, b, t2 + decode_len, c.llm.depth, self.dtype)
    cache = llama.write_valid(cache, valid)
    h, cache = self._s2_cached(x, positions, llama.cache_mask(cache.valid, 0, t2), cache)
    n_valid = jnp.sum(valid, axis=1).astype(jnp.int32)
    last = jnp.take_along_axis(h, (n_valid - 1)[:, None, None], axis=1)
    return cache, self.llm.logits(last)[:, 0], n_valid

  def s2_decode_step(self, cache, tokens: Int[Array, " b"], positions: Int[Array, " b"]):
    """One greedy-decoding step: tokens at positions -> (logits [B, V] float32, cache)."""
    b = tokens.shape[0]
    x = self.llm.embed_tokens(tokens[:, None]).astype(self.dtype)
    cache = llama.write_valid(cache, _ones_bool(b, 1))
    h, cache = self._s2_cached(x, positions[:, None],
                               llama.cache_mask(cache.valid, cache.index, 1), cache)
    return self.llm.logits(h)[:, 0], cache

  def init_all(self, obs, timesteps, noisy_actions):
    """Runs every part the backbone uses, so ``init`` creates all parameters."""
    del timesteps, noisy_actions
    return self.system2(obs).logits


# --- configuration, validation, init ---------------------------------------------------------


def check_config(c) -> None:
  """Checks ``config.model`` for combinations the model cannot run; ValueError naming the field."""
  for name, allowed in (("system1_inputs", S1_INPUTS), ("system2_inputs", S2_INPUTS)):
    bad = [x for x in c[name] if x not in allowed]
    if bad:
      raise ValueError(f"config.model.{name}: unknown inputs {bad}; allowed {allowed}")
  if "language" not in c.system2_inputs:
    raise ValueError("config.model.system2_inputs must include 'language' (System 2 is a "
                     f"language model over the prompt), got {tuple(c.system2_inputs)}")
  if not 1 <= c.s1_blocks < c.llm.depth:
    raise ValueError(f"config.model.s1_blocks: expected 1 <= k < llm.depth={c.llm.depth}, "
                     f"got {c.s1_blocks}")
  if c.llm.width % c.llm.heads or c.llm.heads % c.llm.kv_heads:
    raise ValueError(f"config.model.llm: width {c.llm.width}, heads {c.llm.heads} and kv_heads "
                     f"{c.llm.kv_heads} must divide evenly")
  if (c.llm.width // c.llm.heads) % 2:
    raise ValueError("config.model.llm: the head width must be even for rotary embeddings")
  resolve_fps(c.pointcloud.get("fps", "xla"))  # ValueError naming config.model.pointcloud.fps
  point_encoder(c)  # ValueError naming config.model.pointcloud.encoder (or its sizes)
  spec_lib.state_source(c)  # ValueError naming config.model.state_source
  system2_layout(c)  # ValueError naming config.model.system2_layout
  actions_lib.translation(c)  # ValueError naming config.model.action_translation


def num_tokens(c, inputs, text_len: int = 0) -> int:
  """Tokens a system's observations give (plus ``text_len`` text tokens)."""
  n = text_len
  if "image" in inputs:
    n += len(c.cameras) * (c.image_size // c.vision.patch_size) ** 2
  if "point_cloud" in inputs:
    n += c.pointcloud.num_groups[-1]
  if "state" in inputs:
    n += 1
  return n


def _batch_size(obs) -> int:
  for key in ("tokens", "images", "point_cloud", "state"):
    if key in obs:
      return obs[key].shape[0]
  raise ValueError(f"obs: no observation keys found, got keys {sorted(obs)}")


def _shape_str(x) -> str:
  return f"{list(np.shape(x))} {getattr(x, 'dtype', type(x).__name__)}"


def _check(obs, key: str, want: spec_lib.ArraySpec, batch):
  """Raises ValueError unless ``obs[key]`` matches ``want`` after a batch axis (of ``batch``)."""
  expected = want.describe("B")
  if key not in obs:
    raise ValueError(f"obs[{key!r}]: missing; expected shape {expected}, got keys "
                     f"{sorted(obs)}")
  x = obs[key]
  shape = tuple(np.shape(x))
  if not want.matches(x, shape[:1] if batch is None else (batch,)):
    what = f"batch {batch}, " if batch is not None and shape and shape[0] != batch else ""
    raise ValueError(f"obs[{key!r}]: expected shape {expected} ({what}B the batch size), got "
                     f"{_shape_str(x)}")


def validate_obs(obs, model_config, system: str = "s1", require_targets: bool = False) -> None:
  """Checks an observation dict against the contract (docs/design.md) before it enters the model.

  Shapes and dtypes are checked always (they are static, so this also works on tracers);
  values (non-finite points) only on concrete arrays. Call it outside ``jit``.

  Args:
    obs: the observation dict.
    model_config: ``config.model``.
    system: ``"s2"`` (System 2: images, tokens, ... as ``system2_inputs``) or ``"s1"``
      (System 1's ``system1_inputs``; only for a variant with a System 1).
    require_targets: also require ``target_mask`` (training batches for ``L_slow``).

  Raises:
    ValueError: naming the key, the expected and the received shape and dtype.
  """
  c = model_config
  if system not in ("s1", "s2"):
    raise ValueError(f"validate_obs: system must be 's1' or 's2', got {system!r}")
  if not hasattr(obs, "keys"):
    raise ValueError(f"obs: expected a dict of arrays, got {type(obs).__name__}")
  inputs = c.system2_inputs if system == "s2" else c.system1_inputs
  want = spec_lib.model_obs(c, inputs, text=system == "s2")
  batch = None
  for key in ("images", "point_cloud", "state"):
    if key in want:
      _check(obs, key, want[key], batch)
      batch = np.shape(obs[key])[0]
  if "point_cloud" in want:
    validate_point_cloud(obs["point_cloud"], c.pointcloud.num_points, name="obs['point_cloud']")
  if system == "s2":
    _check(obs, "tokens", want["tokens"], batch)
    batch, length = np.shape(obs["tokens"])
    if length > c.text.max_len:
      raise ValueError(f"obs['tokens']: expected shape [B, L] int32 with L <= text.max_len="
                       f"{c.text.max_len}, got {_shape_str(obs['tokens'])}")
    total = num_tokens(c, inputs, length)
    if total > c.llm.max_seq_len:
      raise ValueError(f"obs['tokens']: expected shape [B, L] int32 with L <= "
                       f"{c.llm.max_seq_len - num_tokens(c, inputs)} (llm.max_seq_len="
                       f"{c.llm.max_seq_len} minus the observation tokens), got "
                       f"{_shape_str(obs['tokens'])}")
    mask = spec_lib.ArraySpec((length,), want["token_mask"].dtype)
    _check(obs, "token_mask", mask, batch)
    if require_targets or "target_mask" in obs:
      _check(obs, "target_mask", mask, batch)
  else:
    total = (num_tokens(c, c.system2_inputs, c.text.max_len) + num_tokens(c, inputs)
             + 1 + c.action_chunk)
    if total > c.llm.max_seq_len:
      raise ValueError(f"System 1 sequence: expected at most llm.max_seq_len="
                       f"{c.llm.max_seq_len} tokens, the config gives {total}")


def dummy_obs(model_config, batch: int = 1) -> dict:
  """Zero observations of the contract's shapes for every key either system might read."""
  c = model_config
  s = c.image_size
  length = c.text.max_len
  # A valid cloud: distinct points (FPS and kNN need no duplicates to be well defined).
  pts = np.stack(np.meshgrid(*[np.linspace(0, 1, 16)] * 3), -1).reshape(-1, 3)
  pts = np.resize(pts, (c.pointcloud.num_points, 3)).astype(np.float32)
  return {
      "images": jnp.zeros((batch, len(c.cameras), s, s, 3), jnp.uint8),
      "point_cloud": jnp.broadcast_to(jnp.asarray(pts), (batch, c.pointcloud.num_points, 3)),
      "state": jnp.zeros((batch, c.state_dim), jnp.float32),
      "tokens": jnp.zeros((batch, length), jnp.int32),
      "token_mask": jnp.ones((batch, length), bool),
      "target_mask": jnp.zeros((batch, length), bool),
  }

