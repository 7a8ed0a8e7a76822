"""FiS-VLA: one VLM whose last ``s1_blocks`` transformer blocks are also System 1 (paper 3.2-3.3).

::

    System 2 (every n-th step):  [vision | (points) | (state) | text]  -> blocks 0 .. L-1 -> LM head
                                                      latent = hidden states entering block L-k
    System 1 (every step):       [latent | image | points | state | timestep | H noisy actions]
                                 -> the SAME blocks L-k .. L-1 -> final norm -> action head -> eps

System 1 owns no transformer parameters: it calls ``llm/block_{L-k} .. llm/block_{L-1}`` and
``llm/final_norm``, the variables System 2 uses. Its own parameters are four small MLPs:
``state_encoder`` (state -> one token), ``timestep_embed`` (DiT sinusoidal + MLP),
``action_embed`` (noisy action -> token) and ``action_head`` (hidden -> predicted noise). Which
observations each system reads is ``config.model.system1_inputs`` / ``system2_inputs`` (the
paper's variants 1-3 are config). ``config.model.variant`` picks the model:

- ``"fis"``: the paper.
- ``"autoregressive"``: OpenVLA-like. No System 1; actions are System 2's discretised action
  tokens, decoded greedily with the KV cache (:meth:`FiSVLA.s2_prefill`,
  :meth:`FiSVLA.s2_decode_step`), after the language plan when it was trained with one
  (``fisjax.sampling.autoregressive_actions``).
- ``"separate_head"``: CogACT-like. System 1 is a separate small diffusion transformer
  (``diffusion_head``), conditioned on System 2's final, normed hidden state at the last prompt
  token (``S2Output.cognition``), with in-context conditioning as CogACT's DiT: one condition
  token (cognition projection + timestep embedding) before the H action tokens.

Sequence details (what the official code does, and where we differ):

- Vision tokens: DINOv2 and SigLIP patch features of each view concatenated on channels (DINO
  first, as Prismatic) and mapped by Prismatic's "fused-gelu-mlp" ``projector``
  (Linear(C, 4C), GELU, Linear(4C, D), GELU, Linear(D, D)); views are concatenated in token
  order. The official code puts ``<s>`` before the vision tokens; our text tokens carry their
  own BOS (``fisjax.tokenizers.build_prompt``), so S2 is ``[vision | text]``.
- Point tokens: ``point_tokenizer/tokenizer`` (3 stages of FPS, kNN, MLP, max-pool) gives DINO-
  width tokens, plus ``point_tokenizer/pos_embed`` (an MLP of the centres' xyz, Point-MAE style:
  the tokens carry no order of their own). They then run through BOTH towers' blocks, up to the
  same feature layer, as the official code does (``vision_backbone(pc_tokens, pc_forward=True)``
  with one input per tower), and through the same ``projector``. The SigLIP tower's input is a
  single linear map ``point_tokenizer/siglip_in`` (DINO width -> SigLIP width). The official code
  uses two full fused-GELU MLP projectors here (``projector_3d_dino`` / ``_siglip``) and a learned
  per-index token position; we keep the path (tokens -> both towers -> pretrained projector, so
  the point features land in the embedding space the projector was aligned to) with the fewest
  new parameters: 1.2M at 7B sizes, against ~18M for the two MLPs. Running both towers costs a
  second small tower call on ``G`` tokens (64 at 7B) and needs no new projector: feeding zeros in
  place of the SigLIP channels would put the projector's input off its training distribution,
  and a separate point projector would bypass the vision-language alignment the paper counts on.
- The official code inserts System 1's tokens right after the prompt, inside the latent
  sequence; ours appends them after the latent (contract in docs/design.md) and masks the
  latent's padding and target tokens, which is the same attention pattern. RoPE positions of
  System 1's tokens continue from the number of valid latent tokens (the prompt's end), so the
  relative positions are the official ones whatever the padding.
- The action head reads the outputs AT the H action positions, after the shared final norm
  (HF's last ``hidden_states`` entry is normed), and its last layer starts at zero (official
  ``FinalLayer``), so an untrained model predicts eps = 0.

Parameter paths: ``vision/{dino,siglip}/...`` (fisjax/models/vit.py), ``projector/fc{1,2,3}``,
``point_tokenizer/{tokenizer,pos_embed,siglip_in}``, ``llm/...`` (fisjax/models/llama.py),
``state_encoder/fc{1,2}``, ``timestep_embed/fc{1,2}``, ``action_embed/fc{1,2}``,
``action_head/fc{1,2}``, and for ``separate_head`` only ``diffusion_head/...``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from fisjax import actions as actions_lib
from fisjax.models import init_rng, layers, llama, vit
from fisjax.models.pointcloud import PointTokenizer, resolve_fps, validate_point_cloud

VARIANTS = ("fis", "autoregressive", "separate_head")
S1_INPUTS = ("image", "point_cloud", "state")
S2_INPUTS = ("image", "language", "point_cloud", "state")


class S2Output(NamedTuple):
  """What System 2 gives.

  Attributes:
    latent: [B, T2, D] compute dtype, hidden states entering block L-k at every S2 position.
    latent_mask: [B, T2] bool, False on padding and on target tokens (System 1 never sees the
      answer), True elsewhere.
    logits: [B, L, V] float32, next-token logits at the TEXT positions (``logits[:, i]``
      predicts ``tokens[:, i + 1]``).
    cognition: [B, D] compute dtype, the final normed hidden state at the last latent-valid
      position (the last prompt token): the condition of the ``separate_head`` variant.
  """
  latent: jax.Array
  latent_mask: jax.Array
  logits: jax.Array
  cognition: jax.Array


@flax.struct.dataclass
class S1Prefix:
  """System 1's prefix ``[latent | image | points | state]`` run once through blocks L-k..L-1.

  Attributes:
    cache: :class:`fisjax.models.llama.KVCache` of the k blocks; slots ``[0, length)`` hold the
      prefix, the remaining ``cache.size - length`` slots are room for the suffix tokens.
    position: [B] int32, RoPE position of the first suffix (timestep) token.
    length: static int, the prefix length (slots filled).
  """
  cache: llama.KVCache
  position: jax.Array
  length: int = flax.struct.field(pytree_node=False)


def _zeros_bool(b, n):
  return jnp.zeros((b, n), bool)


def _ones_bool(b, n):
  return jnp.ones((b, n), bool)


class PointEncoder(nn.Module):
  """Point cloud -> tokens for the DINO and the SigLIP tower (see the module docstring).

  Params: ``tokenizer/...`` (fisjax/models/pointcloud.py), ``pos_embed/fc{1,2}``, ``siglip_in``.
  """
  model_config: Any
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, points: jax.Array, rng: jax.Array | None):
    c = self.model_config
    wd, ws = c.vision.dino.width, c.vision.siglip.width
    # .get: configs saved in checkpoints before the field existed have no pointcloud.fps.
    tokens, centres = PointTokenizer(
        num_groups=tuple(c.pointcloud.num_groups), group_size=tuple(c.pointcloud.group_size),
        width=wd, random_centres=c.pointcloud.random_centres, dtype=self.dtype,
        fps=c.pointcloud.get("fps", "xla"), name="tokenizer")(points, rng)
    x = tokens.astype(self.dtype) + layers.MLP((128, wd), act="gelu", dtype=self.dtype,
                                               name="pos_embed")(centres)
    return x, layers.dense(ws, self.dtype, "siglip_in")(x)


class DiffusionHead(nn.Module):
  """CogACT-style diffusion transformer head (the ``separate_head`` baseline).

  ``[cond_proj(cognition) + timestep_embed(t) | action_embed(x_t)] + pos_embed`` -> ``depth``
  bidirectional pre-LN blocks -> LayerNorm -> ``out`` (zero-initialised) at the action tokens.
  """
  config: Any  # config.model.separate_head
  action_dim: int
  action_chunk: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, cognition, timesteps, noisy_actions):
    c = self.config
    cond = (layers.dense(c.width, self.dtype, "cond_proj")(cognition)
            + layers.TimestepEmbed(c.width, self.dtype, name="timestep_embed")(timesteps))
    x = layers.dense(c.width, self.dtype, "action_embed")(noisy_actions)
    x = jnp.concatenate([cond[:, None].astype(self.dtype), x], axis=1)
    pos = self.param("pos_embed", nn.initializers.normal(0.02),
                     (1, self.action_chunk + 1, c.width), jnp.float32)
    x = x + pos.astype(self.dtype)
    for i in range(c.depth):
      x = vit.ViTBlock(c.width, c.heads, c.mlp_dim, "gelu", 1e-6, None, self.dtype,
                       name=f"block_{i}")(x)
    x = layers.layer_norm(1e-6, self.dtype, "norm")(x[:, 1:])
    return layers.dense(self.action_dim, self.dtype, "out", zero=True)(x).astype(jnp.float32)


class FiSVLA(nn.Module):
  """The FiS-VLA model; ``config`` is ``config.model``. See the module docstring.

  Methods (apply with ``method=FiSVLA.<name>``; pass ``rngs={"points": key}`` when
  ``pointcloud.random_centres``):
    system2(obs) -> S2Output
    system2_latent(obs) -> (latent, latent_mask): System 2 up to block L-k, for inference
    system1(latent, latent_mask, obs, timesteps, noisy_actions) -> eps [B, H, A] (one pass)
    system1_prefix(latent, latent_mask, obs, suffix_len) -> S1Prefix
    system1_denoise(prefix, timesteps, noisy_actions) -> eps (suffix only, on the cache)
    refresh(obs, suffix_len) -> (latent, latent_mask, S1Prefix): both systems on one obs
    separate_head(cognition, timesteps, noisy_actions) -> eps ("separate_head" variant)
    s2_prefill(obs, decode_len) / s2_decode_step(cache, tokens, positions) ("autoregressive")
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
    self.state_encoder = layers.MLP((d, d), act="gelu", dtype=self.dtype)
    self.timestep_embed = layers.TimestepEmbed(d, self.dtype)
    self.action_embed = layers.MLP((d, d), act="gelu", dtype=self.dtype)
    self.action_head = layers.MLP((d, c.action_dim), act="gelu", dtype=self.dtype,
                                  zero_last=True)
    if c.variant == "separate_head":
      self.diffusion_head = DiffusionHead(c.separate_head, c.action_dim, c.action_chunk,
                                          self.dtype)

  # --- encoders -----------------------------------------------------------------------------

  def encode_images(self, images: jax.Array) -> jax.Array:
    """[B, V, S, S, 3] uint8 -> [B, V * patches, D] vision tokens."""
    return self.projector(self.vision(images))

  def encode_points(self, points: jax.Array) -> jax.Array:
    """[B, N, 3] float32 (metres, world frame) -> [B, G, D] point tokens."""
    rng = self.make_rng("points") if self.config.pointcloud.random_centres else None
    dino_in, siglip_in = self.point_tokenizer(points, rng)
    return self.projector(self.vision.encode_tokens(dino_in, siglip_in))

  def encode_images_and_points(self, images: jax.Array, points: jax.Array):
    """:meth:`encode_images` and :meth:`encode_points` with the point tokens packed beside the
    image patches in one pass of each tower and of the projector (``vit.ViT.encode_packed``;
    equal up to float rounding): -> ([B, V * patches, D], [B, G, D])."""
    rng = self.make_rng("points") if self.config.pointcloud.random_centres else None
    dino_in, siglip_in = self.point_tokenizer(points, rng)
    feats, point_feats = self.vision.encode_packed(images, dino_in, siglip_in)
    n = feats.shape[1]
    out = self.projector(jnp.concatenate([feats, point_feats.astype(feats.dtype)], axis=1))
    return out[:, :n], out[:, n:]

  def encode_state(self, state: jax.Array) -> jax.Array:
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
    """(x [B, T2, D], valid [B, T2], positions [B, T2], number of non-text tokens)."""
    pre = self._observation_tokens(obs, self.config.system2_inputs, encoded)
    text = self.llm.embed_tokens(obs["tokens"]).astype(self.dtype)
    b, n_pre = pre.shape[:2]
    x = jnp.concatenate([pre, text], axis=1)
    valid = jnp.concatenate([_ones_bool(b, n_pre), obs["token_mask"]], axis=1)
    positions = jnp.broadcast_to(jnp.arange(x.shape[1], dtype=jnp.int32), valid.shape)
    return x, valid, positions, n_pre

  def system2(self, obs) -> S2Output:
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

  def system2_latent(self, obs) -> tuple[jax.Array, jax.Array]:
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
    target = obs.get("target_mask")
    if target is None:
      target = jnp.zeros_like(obs["token_mask"])
    latent_mask = valid & ~jnp.concatenate([_zeros_bool(x.shape[0], n_pre), target], axis=1)
    return latent, latent_mask, (positions, mask, n_pre)

  # --- System 1 -----------------------------------------------------------------------------

  def _s1_prefix(self, latent, latent_mask, obs, encoded=None):
    """(x, valid, positions, position of the first suffix token) of the S1 prefix."""
    pre = self._observation_tokens(obs, self.config.system1_inputs, encoded)
    b, t2 = latent_mask.shape
    n_pre = pre.shape[1]
    x = jnp.concatenate([latent.astype(self.dtype), pre], axis=1)
    valid = jnp.concatenate([latent_mask, _ones_bool(b, n_pre)], axis=1)
    start = jnp.sum(latent_mask, axis=1).astype(jnp.int32)  # the prompt's end
    positions = jnp.concatenate([
        jnp.broadcast_to(jnp.arange(t2, dtype=jnp.int32), (b, t2)),
        start[:, None] + jnp.arange(n_pre, dtype=jnp.int32)], axis=1)
    return x, valid, positions, start + n_pre

  def _s1_suffix(self, timesteps, noisy_actions):
    """[..., ] timesteps, [..., H, A] actions -> [..., 1 + H, D] (timestep token first)."""
    lead = noisy_actions.shape[:-2]
    t_tok = self.timestep_embed(timesteps.reshape(-1)).reshape(lead + (1, -1))
    a_tok = self.action_embed(noisy_actions.astype(jnp.float32))
    return jnp.concatenate([t_tok.astype(self.dtype), a_tok.astype(self.dtype)], axis=-2)

  def _action_out(self, h):
    return self.action_head(self.llm.normed(h)).astype(jnp.float32)

  def system1(self, latent, latent_mask, obs, timesteps, noisy_actions) -> jax.Array:
    """System 1 in one pass over its whole sequence (the reference; training uses the cache).

    Args:
      latent: [B, T2, D] from :meth:`system2` (possibly several steps old).
      latent_mask: [B, T2] bool.
      obs: the System 1 observation (``images``, ``point_cloud``, ``state`` as
        ``system1_inputs`` lists).
      timesteps: [B] int32, ORIGINAL diffusion timesteps (0 .. T-1).
      noisy_actions: [B, H, A] float32, x_t.

    Returns:
      [B, H, A] float32 predicted noise.
    """
    c = self.config
    x, valid, positions, start = self._s1_prefix(latent, latent_mask, obs)
    suffix = self._s1_suffix(timesteps, noisy_actions)
    b, n_suf = suffix.shape[:2]
    x = jnp.concatenate([x, suffix], axis=1)
    valid = jnp.concatenate([valid, _ones_bool(b, n_suf)], axis=1)
    positions = jnp.concatenate([positions, start[:, None] + jnp.arange(n_suf)], axis=1)
    h, _ = self.llm.run_blocks(x, positions, layers.causal_mask(valid),
                               c.llm.depth - c.s1_blocks, c.llm.depth)
    return self._action_out(h[:, -c.action_chunk:])

  def system1_prefix(self, latent, latent_mask, obs, suffix_len: int,
                     encoded: dict | None = None) -> S1Prefix:
    """Runs System 1's prefix once, leaving ``suffix_len`` free cache slots.

    Args:
      latent, latent_mask, obs: as :meth:`system1`.
      suffix_len: static; ``R * (1 + H)`` for ``R`` suffixes per example (R = 1 in sampling,
        ``repeated_diffusion_steps`` in training).
      encoded: observation tokens already computed (see :meth:`refresh`), or None.

    Returns:
      :class:`S1Prefix`.
    """
    c = self.config
    k = c.s1_blocks
    x, valid, positions, start = self._s1_prefix(latent, latent_mask, obs, encoded)
    b, p = valid.shape
    cache = llama.init_cache(c.llm, b, p + suffix_len, k, self.dtype)
    cache = llama.write_valid(cache, valid)
    mask = llama.cache_mask(cache.valid, 0, p)
    _, cache = self.llm.run_blocks(x, positions, mask, c.llm.depth - k, c.llm.depth, cache)
    return S1Prefix(cache=cache, position=start, length=p)

  def refresh(self, obs, suffix_len: int):
    """System 2's latent and System 1's prefix on the SAME observation, each encoder run once.

    At a control step where System 2 refreshes, both systems read the newest image: the vision
    towers (and the point tokens, packed beside it) run once for both, not once each.

    Returns:
      ``(latent [B, T2, D], latent_mask [B, T2], S1Prefix)``, equal to :meth:`system2_latent`
      then :meth:`system1_prefix` on ``obs``.
    """
    c = self.config
    encoded = self._encode(obs, tuple(c.system1_inputs) + tuple(c.system2_inputs))
    latent, latent_mask, _ = self._s2_latent(obs, encoded)
    return latent, latent_mask, self.system1_prefix(latent, latent_mask, obs, suffix_len,
                                                    encoded)

  def system1_denoise(self, prefix: S1Prefix, timesteps, noisy_actions) -> jax.Array:
    """System 1's noise prediction for one or several suffixes on a cached prefix.

    Only the timestep and action tokens run (k blocks on ``R * (1 + H)`` tokens); suffix ``r``
    attends to the prefix and causally to itself, never to another suffix, and its RoPE
    positions are those it would have in a one-pass :meth:`system1` call.

    Args:
      prefix: from :meth:`system1_prefix` with ``suffix_len >= R * (1 + H)``.
      timesteps: [B] or [B, R] int32 ORIGINAL timesteps.
      noisy_actions: [B, H, A] or [B, R, H, A] float32.

    Returns:
      [B, H, A] or [B, R, H, A] float32 predicted noise (matching the input).
    """
    c = self.config
    single = noisy_actions.ndim == 3
    if single:
      timesteps, noisy_actions = timesteps[:, None], noisy_actions[:, None]
    b, r, h, _ = noisy_actions.shape
    n = 1 + h
    p, cache = prefix.length, prefix.cache
    if p + r * n > cache.size:
      raise ValueError(f"system1_denoise: {r} suffixes of {n} tokens need {r * n} free cache "
                       f"slots, the prefix was built with {cache.size - p}")
    x = self._s1_suffix(timesteps, noisy_actions).reshape(b, r * n, -1)
    cache = llama.write_valid(cache, _ones_bool(b, r * n))
    slots = jnp.arange(cache.size)
    query_slots = p + jnp.arange(r * n)
    group_k = jnp.where(slots < p, -1, (slots - p) // n)  # -1: the shared prefix
    group_q = jnp.arange(r * n) // n
    mask = ((slots[None, :] <= query_slots[:, None])
            & ((group_k[None, :] < 0) | (group_k[None, :] == group_q[:, None])))
    mask = mask[None] & cache.valid[:, None, :]
    positions = prefix.position[:, None] + jnp.tile(jnp.arange(n, dtype=jnp.int32), r)[None]
    out, _ = self.llm.run_blocks(x, positions, mask, c.llm.depth - c.s1_blocks, c.llm.depth,
                                 cache)
    eps = self._action_out(out.reshape(b, r, n, -1)[:, :, 1:])
    return eps[:, 0] if single else eps

  # --- baselines ----------------------------------------------------------------------------

  def separate_head(self, cognition, timesteps, noisy_actions) -> jax.Array:
    """CogACT-like head: [B, D], [B] (or [B, R]), [B, (R,) H, A] -> eps of the same shape."""
    single = noisy_actions.ndim == 3
    if single:
      timesteps, noisy_actions = timesteps[:, None], noisy_actions[:, None]
    b, r = noisy_actions.shape[:2]
    cog = jnp.repeat(cognition, r, axis=0)
    eps = self.diffusion_head(cog, timesteps.reshape(-1),
                              noisy_actions.reshape((b * r,) + noisy_actions.shape[2:]))
    eps = eps.reshape(noisy_actions.shape)
    return eps[:, 0] if single else eps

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
    h, cache = self.llm.run_blocks(x, positions, llama.cache_mask(cache.valid, 0, t2), 0,
                                   c.llm.depth, cache)
    n_valid = jnp.sum(valid, axis=1).astype(jnp.int32)
    last = jnp.take_along_axis(h, (n_valid - 1)[:, None, None], axis=1)
    return cache, self.llm.logits(last)[:, 0], n_valid

  def s2_decode_step(self, cache, tokens, positions):
    """One greedy-decoding step: tokens [B] int32 at positions [B] -> (logits [B, V], cache)."""
    c = self.config
    b = tokens.shape[0]
    x = self.llm.embed_tokens(tokens[:, None]).astype(self.dtype)
    cache = llama.write_valid(cache, _ones_bool(b, 1))
    h, cache = self.llm.run_blocks(x, positions[:, None], llama.cache_mask(cache.valid,
                                                                           cache.index, 1),
                                   0, c.llm.depth, cache)
    return self.llm.logits(h)[:, 0], cache

  def init_all(self, obs, timesteps, noisy_actions):
    """Runs every part the variant uses, so ``init`` creates all parameters."""
    s2 = self.system2(obs)
    if self.config.variant == "fis":
      return self.system1(s2.latent, s2.latent_mask, obs, timesteps, noisy_actions)
    if self.config.variant == "separate_head":
      return self.separate_head(s2.cognition, timesteps, noisy_actions)
    return s2.logits


# --- configuration, validation, init ---------------------------------------------------------


def check_config(c) -> None:
  """Checks ``config.model`` for combinations the model cannot run; ValueError naming the field."""
  if c.variant not in VARIANTS:
    raise ValueError(f"config.model.variant: expected one of {VARIANTS}, got {c.variant!r}")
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


def _check(obs, key: str, expected_shape, dtype_ok, dtype_name: str, batch):
  """Raises ValueError unless obs[key] has ``expected_shape`` (None = any) and an ok dtype."""
  expected = "[" + ", ".join("B" if i == 0 else str(s) if s is not None else "L"
                             for i, s in enumerate(expected_shape)) + f"] {dtype_name}"
  if key not in obs:
    raise ValueError(f"obs[{key!r}]: missing; expected shape {expected}, got keys "
                     f"{sorted(obs)}")
  x = obs[key]
  shape = tuple(np.shape(x))
  dtype = getattr(x, "dtype", None)
  ok = (len(shape) == len(expected_shape) and dtype is not None and dtype_ok(dtype)
        and all(s is None or s == d for s, d in zip(expected_shape[1:], shape[1:]))
        and (batch is None or shape[0] == batch))
  if not ok:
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
      (System 1's ``system1_inputs``; for ``variant="autoregressive"`` nothing).
    require_targets: also require ``target_mask`` (training batches for ``L_slow``).

  Raises:
    ValueError: naming the key, the expected and the received shape and dtype.
  """
  c = model_config
  if system not in ("s1", "s2"):
    raise ValueError(f"validate_obs: system must be 's1' or 's2', got {system!r}")
  if not hasattr(obs, "keys"):
    raise ValueError(f"obs: expected a dict of arrays, got {type(obs).__name__}")
  if system == "s1" and c.variant != "fis":
    return
  inputs = c.system2_inputs if system == "s2" else c.system1_inputs
  is_uint8 = lambda d: d == jnp.uint8
  is_f32 = lambda d: d == jnp.float32
  is_int32 = lambda d: d == jnp.int32
  is_bool = lambda d: d == jnp.bool_
  batch = None
  if "image" in inputs:
    s = c.image_size
    _check(obs, "images", (None, len(c.cameras), s, s, 3), is_uint8, "uint8", batch)
    batch = np.shape(obs["images"])[0]
  if "point_cloud" in inputs:
    _check(obs, "point_cloud", (None, c.pointcloud.num_points, 3), is_f32, "float32", batch)
    batch = np.shape(obs["point_cloud"])[0]
    validate_point_cloud(obs["point_cloud"], c.pointcloud.num_points, name="obs['point_cloud']")
  if "state" in inputs:
    _check(obs, "state", (None, c.state_dim), is_f32, "float32", batch)
    batch = np.shape(obs["state"])[0]
  if system == "s2":
    _check(obs, "tokens", (None, None), is_int32, "int32", batch)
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
    _check(obs, "token_mask", (None, length), is_bool, "bool", batch)
    if require_targets or "target_mask" in obs:
      _check(obs, "target_mask", (None, length), is_bool, "bool", batch)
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


def init_params(config, rng: jax.Array) -> dict:
  """Random parameters of ``config.model`` (a plain dict; float32). Works under ``eval_shape``.

  Args:
    config: the full config (``config.model`` is used) or ``config.model`` itself.
    rng: PRNG key.
  """
  mc = config.model if "model" in config else config
  model = FiSVLA(mc)
  obs = dummy_obs(mc)
  t = jnp.zeros((1,), jnp.int32)
  x = jnp.zeros((1, mc.action_chunk, mc.action_dim), jnp.float32)

  @jax.jit
  def init(key):
    # Draws through the cheap init PRNG: threefry initialisers compile for minutes on the CPU
    # (fisjax/models/init_rng.py).
    k_params, k_points = jax.random.split(init_rng.init_key(key))
    return model.init({"params": k_params, "points": k_points}, obs, t, x,
                      method=FiSVLA.init_all)["params"]

  return init(rng)
