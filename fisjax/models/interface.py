"""The one interface every model variant implements, and the registry that finds it.

::

    model = fisjax.models.get(config.model)          # "fis", "autoregressive", "separate_head"
    params = model.init_params(rng)
    loss, metrics = model.loss(params, batch, rng)   # L_fast + slow_weight * L_slow
    aux = model.system2(params, obs, rng)            # the slow pass: what System 1 caches
    chunk = model.system1(params, obs, aux, rng)     # the fast pass: [B, H, A] normalised
    chunk, aux = model.refresh(params, obs, rng)     # both on one observation
    model.action_spec                                # what it reads and returns
    sub = select_params(params, model.params_read("system1"))   # only what System 1 reads

``losses``, ``sampling``, ``PolicyFn``, the runner and the offline tools call only these, so
adding a variant is one module that subclasses :class:`Variant` and is decorated with
:func:`register` (and imported by ``fisjax/models/__init__.py``).

Every variant shares the backbone of :mod:`fisjax.models.vlm` (vision towers, projector, point
tokens, LLaMA, System 2) and its parameter paths; a variant adds its own System 1 on top.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import ClassVar

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from fisjax import tokenizers
from fisjax.models import decoding, init_rng, objectives, vlm

Aux = dict[str, jax.Array]
Chunk = Float[Array, "b h a"]

#: The passes :meth:`Variant.params_read` names the parameters of.
SYSTEMS = ("system1", "system2", "refresh")


def select_params(params, paths: tuple[str, ...] | None):
  """The subtree of ``params`` at ``paths`` (``/``-joined, e.g. ``"llm/block_30"``), same nesting.

  Called once (the runner's), so that a jitted pass is handed only the leaves it reads: every
  leaf passed to a call costs host time before any kernel runs (docs/benchmarks.md, "Dispatch").
  ``paths=None`` (a variant that does not say) returns ``params`` as they are.

  Raises:
    ValueError: a path that is not in ``params``.
  """
  if paths is None:
    return params
  out: dict = {}
  for path in paths:
    keys = path.split("/")
    src, dst = params, out
    for i, key in enumerate(keys):
      if not isinstance(src, Mapping) or key not in src:
        have = sorted(src) if isinstance(src, Mapping) else type(src).__name__
        raise ValueError(f"params: no {path!r} (at {key!r}: got {have}); the variant's "
                         "params_read names a subtree the params do not have")
      src = src[key]
      if i < len(keys) - 1:
        dst = dst.setdefault(key, {})
    dst[keys[-1]] = src
  return out


@dataclasses.dataclass(frozen=True)
class ActionSpec:
  """What a variant's policy reads and returns.

  Attributes:
    chunk: actions per call (``action_chunk``, H).
    dim: action dimensions (A).
    has_system1: a System 1 of its own that samples actions by diffusion (and so an
      ``L_fast``); False for the autoregressive baseline, whose actions are System 2's tokens.
    aux_keys: what System 2 hands System 1 (cached by the runner); () when nothing is cached.
    system1_inputs: the fresh observations System 1 reads (``config.model.system1_inputs``
      for FiS; () for a head that reads only System 2's output).
    inputs: every observation the policy reads (System 1's and ``system2_inputs``).
  """
  chunk: int
  dim: int
  has_system1: bool
  aux_keys: tuple[str, ...]
  system1_inputs: tuple[str, ...]
  inputs: tuple[str, ...]


_REGISTRY: dict[str, type[Variant]] = {}


def register(cls: type[Variant]) -> type[Variant]:
  """Class decorator: makes ``cls`` the variant named ``cls.name``."""
  if cls.name in _REGISTRY:
    raise ValueError(f"model variant {cls.name!r} is registered twice")
  _REGISTRY[cls.name] = cls
  return cls


def names() -> tuple[str, ...]:
  """The registered variant names (``config.model.variant``)."""
  return tuple(_REGISTRY)


def get(model_config) -> Variant:
  """The variant of ``config.model`` (``config.model.variant``), bound to that config."""
  c = model_config.model if "model" in model_config else model_config
  name = c.get("variant", "fis")
  if name not in _REGISTRY:
    raise ValueError(f"config.model.variant: expected one of {names()}, got {name!r}")
  return _REGISTRY[name](c)


class Variant:
  """A model variant: its Flax module and the pure functions the rest of fisjax calls.

  Subclasses set ``name`` and ``module_cls`` (a :class:`fisjax.models.vlm.VLM`), and implement
  :meth:`system2`, :meth:`system1` and, if they sample by diffusion, :meth:`fast_loss`. All
  methods are pure functions of their arguments (jit them with the variant closed over).
  """
  name: ClassVar[str]
  module_cls: ClassVar[type[vlm.VLM]]
  has_system1: ClassVar[bool] = True
  system1_reads_obs: ClassVar[bool] = True  # System 1 reads config.model.system1_inputs

  def __init__(self, model_config):
    self.config = model_config
    self.module = self.module_cls(model_config)

  # --- what every variant shares -----------------------------------------------------------------

  @property
  def action_spec(self) -> ActionSpec:
    c = self.config
    s1 = tuple(c.system1_inputs) if self.system1_reads_obs else ()
    return ActionSpec(chunk=int(c.action_chunk), dim=int(c.action_dim),
                      has_system1=self.has_system1, aux_keys=self.aux_keys(),
                      system1_inputs=s1, inputs=tuple(dict.fromkeys((*s1, *c.system2_inputs))))

  def aux_keys(self) -> tuple[str, ...]:
    return ("latent", "latent_mask")

  def params_read(self, system: str) -> tuple[str, ...] | None:
    """The param subtrees (``/``-joined paths) that :meth:`system1`, :meth:`system2` or
    :meth:`refresh` (``system``) reads, for :func:`select_params`; None: the whole tree (the
    default, for a variant that does not say). The pass given only them gives the same output.
    """
    if system not in SYSTEMS:
      raise ValueError(f"params_read: expected one of {SYSTEMS}, got {system!r}")
    return None

  def encoder_params(self, inputs) -> tuple[str, ...]:
    """The backbone's param subtrees that encode the non-text ``inputs`` (``system1_inputs``
    or ``system2_inputs`` names): the towers and projector for images and for points (the
    point tokens run through both towers), the point tokenizer, the state encoder."""
    inputs = tuple(inputs)
    out = []
    if "image" in inputs or "point_cloud" in inputs:
      out += ["vision", "projector"]
    if "point_cloud" in inputs:
      out.append("point_tokenizer")
    if "state" in inputs:
      out.append("state_encoder")
    return tuple(out)

  def apply(self, params, *args, method, rng: jax.Array | None = None):
    """``module.apply``; ``rng`` is the point-centre key (``pointcloud.random_centres``)."""
    rngs = {"points": rng} if rng is not None else {}
    return self.module.apply({"params": params}, *args, method=method, rngs=rngs)

  def init_params(self, rng: jax.Array) -> dict:
    """Random parameters (a plain dict; float32). Works under ``jax.eval_shape``."""
    c = self.config
    obs = vlm.dummy_obs(c)
    t = jnp.zeros((1,), jnp.int32)
    x = jnp.zeros((1, c.action_chunk, c.action_dim), jnp.float32)
    module = self.module

    @jax.jit
    def init(key):
      # The cheap init PRNG: threefry initialisers compile for minutes on the CPU
      # (fisjax/models/init_rng.py).
      k_params, k_points = jax.random.split(init_rng.init_key(key))
      return module.init({"params": k_params, "points": k_points}, obs, t, x,
                         method=type(module).init_all)["params"]

    return init(rng)

  def teacher_forced(self, params, s2_obs, rng: jax.Array | None = None) -> vlm.S2Output:
    """System 2's whole pass on a training observation (latent, logits, cognition)."""
    return self.apply(params, s2_obs, method=vlm.VLM.system2, rng=rng)

  def decode_actions(self, params, obs, rng: jax.Array | None = None) -> Chunk:
    """System 2's action tokens decoded greedily from the prompt, with the KV cache.

    What the autoregressive baseline executes; for a variant with a System 1, what its System 2
    would answer (its LM head is trained by ``L_slow`` all the same). A model trained with the
    language plan among its targets (``loss.plan_tokens``) writes the plan first, as it was
    trained to, then the action tokens (:func:`fisjax.models.decoding.greedy_action_tokens`,
    at most ``text.max_len`` plan tokens); otherwise every step is restricted to the action ids.

    Args:
      obs: System 2's keys with the PROMPT as ``tokens`` / ``token_mask`` (no targets).

    Returns:
      [B, H, A] float32 normalised actions (bin centres).
    """
    c = self.config
    n = c.action_chunk * c.action_dim
    vocab, bins = c.llm.vocab_size, c.action_tokens.n_bins
    text_steps = int(c.text.max_len) if c.loss.get("plan_tokens", False) else 0
    cache, logits, position = self.apply(params, obs, text_steps + n,
                                         method=vlm.VLM.s2_prefill, rng=rng)

    def decode(cache, tokens, positions):
      return self.apply(params, cache, tokens, positions, method=vlm.VLM.s2_decode_step)

    tokens = decoding.greedy_action_tokens(logits, decode, cache, position, n, vocab - bins,
                                           text_steps)
    tokenizer = tokenizers.ActionTokenizer(vocab, bins, c.action_tokens.low, c.action_tokens.high)
    actions = jnp.asarray(tokenizer.decode(tokens), jnp.float32)
    return actions.reshape(tokens.shape[0], c.action_chunk, c.action_dim)

  def aux_of(self, s2: vlm.S2Output) -> Aux:
    """The ``aux`` System 1 reads, from a full System 2 pass."""
    out = {"latent": s2.latent, "latent_mask": s2.latent_mask, "cognition": s2.cognition}
    return {k: out[k] for k in self.aux_keys()}

  def loss(self, params, batch, rng) -> tuple[jax.Array, dict]:
    """``L = L_fast + slow_weight * L_slow`` on one training batch (docs/design.md).

    Returns:
      (loss, metrics) with ``loss``, ``l_fast``, ``l_slow``, ``action_token_accuracy``
      (float32 scalars).
    """
    c = self.config
    k_t, k_noise, k_pts2, k_pts1 = jax.random.split(rng, 4)
    s2_obs = batch["s2_obs"]
    s2 = self.teacher_forced(params, s2_obs, k_pts2)
    target_mask = s2_obs.get("target_mask", jnp.zeros_like(s2_obs["token_mask"]))
    l_slow, accuracy = objectives.slow_loss(s2.logits, s2_obs["tokens"], s2_obs["token_mask"],
                                            target_mask, c.action_tokens.n_bins)
    l_fast = jnp.zeros((), jnp.float32)
    if self.has_system1:
      actions = batch["actions"]
      b, h, a = actions.shape
      r = int(c.diffusion.repeated_diffusion_steps)
      t = jax.random.randint(k_t, (b, r), 0, c.diffusion.num_timesteps)
      noise = jax.random.normal(k_noise, (b, r, h, a), jnp.float32)
      l_fast = self.fast_loss(params, s2, batch["s1_obs"], actions, batch["action_mask"], t,
                              noise, k_pts1)
    loss = l_fast
    if c.loss.use_slow:
      loss = loss + c.loss.slow_weight * l_slow
    return loss, {"loss": loss, "l_fast": l_fast, "l_slow": l_slow,
                  "action_token_accuracy": accuracy}

  # --- what each variant defines -----------------------------------------------------------------

  def fast_loss(self, params, s2: vlm.S2Output, s1_obs, actions: Float[Array, "b h a"],
                action_mask: Bool[Array, "b h"], t, noise, rng_points=None) -> jax.Array:
    """``L_fast`` for given diffusion draws ``t`` [B, R] and ``noise`` [B, R, H, A]."""
    raise ValueError(f"model variant {self.name!r} has no System 1 and no L_fast")

  def system2(self, params, obs, rng: jax.Array | None = None) -> Aux:
    """The slow pass on ``obs`` (System 2's keys): the ``aux`` System 1 reads."""
    raise NotImplementedError

  def system1(self, params, obs, aux: Aux, rng: jax.Array) -> Chunk:
    """The fast pass on a (possibly stale) ``aux``: [B, H, A] NORMALISED actions."""
    raise NotImplementedError

  def refresh(self, params, obs, rng: jax.Array) -> tuple[Chunk, Aux]:
    """Both systems on the same observation: ``(chunk [B, H, A] normalised, aux)``."""
    k2, k1 = jax.random.split(rng)
    aux = self.system2(params, obs, k2)
    return self.system1(params, obs, aux, k1), aux

  def __repr__(self) -> str:
    return f"{type(self).__name__}(variant={self.name!r})"

