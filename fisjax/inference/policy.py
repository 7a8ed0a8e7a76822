"""The deployable policy: robot-unit observations in, robot-unit action chunks out.

::

    policy = fisjax.load_policy("runs/tiny")                   # params, config, norm_stats
    policy_fn = fisjax.make_policy_fn(policy.config, policy.norm_stats)
    obs = {"images": {"front": rgb}, "point_cloud": points, "state": state,
           **policy_fn.tokenize("close the box")}
    actions, aux = jax.jit(policy_fn)(policy.params, obs)      # [H, A] robot units
    actions, _ = jax.jit(policy_fn)(policy.params, obs, rng, latent=aux)   # skip System 2

The observation (robot units; a leading batch axis ``B`` on every array, or none at all):

============================  ============================  ===============================
key                           shape, dtype                  meaning
============================  ============================  ===============================
``images``                    ``{camera: [(B,) S, S, 3]}``   RGB per camera of
                              uint8                         ``config.model.cameras``,
                                                            ``S = config.model.image_size``
``point_cloud``               ``[(B,) N, 3]`` float32        world frame, metres,
                                                            ``N = pointcloud.num_points``
``depth`` (instead of         ``{camera: [(B,) h, w]}``      z-depth in metres (0 = no
``point_cloud``)              float32                       surface), any cameras
``intrinsics``                ``{camera: [(B,) 3, 3]}``      with ``depth``: pinhole K
``extrinsics``                ``{camera: [(B,) 4, 4]}``      with ``depth``: camera-to-world
``state``                     ``[(B,) S]`` float32           raw robot state (m, rad, gripper
                                                            0..1); normalised here
``tokens``, ``token_mask``    ``[(B,) L]`` int32, bool       the prompt, from
                                                            :meth:`PolicyFn.tokenize`
``previous_action``           ``[(B,) A]`` float32           optional, with
(optional)                                                  ``model.state_source=
                                                            "previous_action"``: the state
                                                            the model reads, from
                                                            :meth:`PolicyFn.executed_action`
                                                            (absent: zeros, an episode start)
============================  ============================  ===============================

Only the keys the config's systems read are needed (``system1_inputs``, ``system2_inputs``;
the prompt always). ``depth`` is turned into a cloud of ``N`` points inside ``jit``
(``fisjax.geometry``, the same sampling as the data pipeline). With
``config.model.pointcloud.bounds`` (a workspace box), only points inside it are kept, from
``depth`` or from a ``point_cloud`` that reaches outside it (resampled to ``N``). The
instruction is text, which ``jit`` cannot carry: :meth:`PolicyFn.tokenize` makes the tokens
outside ``jit`` (or pass ``"instruction": str`` to an un-jitted call, which tokenizes it
first). :func:`from_sim_obs` turns the simulator's ``State.obs`` into this format.

The output: ``actions [(B,) H, A]`` float32 in the robot's units (un-normalised, clipped to
the data's bounds on the normalised dimensions: ``[q01, q99]``, or ``[min, max]`` with
``config.data.normalization="min_max"``; fisjax/data/normalization.py), gripper binarised at
0.5: 1 open, 0 closed; with ``config.model.action_translation="absolute"`` the model's target
positions are turned into offsets from ``obs["state"]``, which is then always required:
:mod:`fisjax.actions`) and ``aux``, System 2's output (``latent``, ``latent_mask``, and
``cognition`` for ``separate_head``; batch axis as the obs), which ``latent=aux`` feeds back to
skip System 2.

Validation: :meth:`PolicyFn.check_obs` raises a ``ValueError`` naming the key, the expected and
the received shape and dtype (missing camera, wrong image size or dtype, ...) and, on concrete
arrays, for non-finite state, points or depth and for token ids outside the vocabulary. Every
un-jitted call runs it, so no action comes out of a bad observation; under ``jit`` the shapes and
dtypes are still checked (at trace time) but values cannot be, so check the observation first
(the :class:`~fisjax.inference.runner.Runner` does). As a last guard, under ``jit`` too, an
action that comes out NaN/inf is replaced by the safe action, *hold position* (zero deltas, the
gripper as the state reads it: :meth:`PolicyFn.hold_if_not_finite`), and
``aux["unsafe_action"]`` (bool, ``[B]`` or a scalar) says which decisions were held: no NaN
reaches a robot.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fisjax import actions as actions_lib
from fisjax import geometry, models, spec
from fisjax.data import normalization, transforms

STAT_KEYS = ("mask",)  # and the two of the bounds (normalization.bounds_keys)


# ------------------------------------------------------------------------------------------------
# Normalisation statistics.


def resolve_norm_stats(norm_stats: Mapping[str, Any], dataset: str | None = None) -> dict:
  """``{"action": stats, "state": stats}`` from a checkpoint's ``{dataset: {...}}`` or itself.

  Args:
    norm_stats: ``loader.norm_stats`` / the checkpoint's (one entry per dataset), or one
      dataset's ``{"action", "state"}``.
    dataset: which dataset's statistics to use; needed only when there are several.

  Raises:
    ValueError: no statistics, an unknown ``dataset``, or several datasets and no choice.
  """
  if not isinstance(norm_stats, Mapping) or not norm_stats:
    raise ValueError(f"norm_stats: expected {{dataset: {{'action': ..., 'state': ...}}}} or "
                     f"{{'action': ..., 'state': ...}}, got {norm_stats!r:.200}")
  if "action" in norm_stats:
    chosen = norm_stats
  else:
    names = sorted(norm_stats)
    if dataset is None:
      if len(names) > 1:
        raise ValueError(f"norm_stats hold the statistics of several datasets {names}; pass "
                         "dataset=<name> (the robot's dataset) to choose one")
      dataset = names[0]
    if dataset not in norm_stats:
      raise ValueError(f"norm_stats: no dataset {dataset!r}; it has {names}")
    chosen = norm_stats[dataset]
  out = {}
  for part in ("action", "state"):
    if part not in chosen:
      raise ValueError(f"norm_stats: missing {part!r} statistics, got keys {sorted(chosen)}")
    keys = (*normalization.bounds_keys(chosen[part], f"norm_stats[{part!r}]"), *STAT_KEYS)
    missing = [k for k in keys if k not in chosen[part]]
    if missing:
      raise ValueError(f"norm_stats[{part!r}]: missing {missing}")
    out[part] = {k: np.asarray(chosen[part][k], bool if k == "mask" else np.float32)
                 for k in keys}
    out[part]["bounds"] = chosen[part].get("bounds", "q01_q99")
  return out


# ------------------------------------------------------------------------------------------------
# Observation checks.


def _shape(x) -> tuple[int, ...]:
  return tuple(np.shape(x))


def _dtype(x):
  return getattr(x, "dtype", None)


def _describe(x) -> str:
  if isinstance(x, str):
    return f"a string {x!r:.40}"
  if isinstance(x, Mapping):
    return f"a dict with keys {sorted(x)}"
  return f"{list(_shape(x))} {_dtype(x) if _dtype(x) is not None else type(x).__name__}"


def _is_concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def _check_finite(name: str, x) -> None:
  if _is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
    bad = int(np.sum(~np.isfinite(np.asarray(x))))
    raise ValueError(f"{name}: {bad} non-finite values (NaN/inf) in {_describe(x)}; no "
                     "action is computed from it")


def _signature(obs):
  """The keys, shapes and dtypes of ``obs`` (hashable), or None where the observation is not a
  dict of concrete arrays (tracers, strings, lists, a depth observation: always checked in full).
  """
  if not isinstance(obs, Mapping) or "depth" in obs:
    return None
  out = []
  for key in sorted(obs):
    x = obs[key]
    if isinstance(x, Mapping):
      sub = _signature(x)
      if sub is None:
        return None
      out.append((key, sub))
    elif isinstance(x, (np.ndarray, np.generic)) or (isinstance(x, jax.Array)
                                                     and _is_concrete(x)):
      out.append((key, x.shape, x.dtype.str))
    else:
      return None
  return tuple(out)


class PolicyFn:
  """``actions, aux = policy_fn(params, obs, rng=None, latent=None)``: see the module docstring.

  Pure (a function of its arguments and of the config and statistics it was made with) and
  ``jax.jit``-able; the pieces the runner schedules separately are its methods
  (:meth:`model_obs`, :meth:`system2`, :meth:`system1`, :meth:`postprocess`).

  Args:
    config: the full config (``config.model`` is read) of the trained model.
    norm_stats: the run's statistics (see :func:`resolve_norm_stats`).
    dataset: which dataset's statistics, when the run trained on several.
    gripper_dim: the action dimension binarised at 0.5 (None: none).
  """

  def __init__(self, config, norm_stats: Mapping[str, Any], *, dataset: str | None = None,
               gripper_dim: int | None = -1):
    self.config = config
    mc = self.model_config = config.model if "model" in config else config
    self.stats = resolve_norm_stats(norm_stats, dataset)
    for part, dim in (("action", mc.action_dim), ("state", mc.state_dim)):
      got = self.stats[part]["mask"].shape
      if got != (dim,):
        raise ValueError(f"norm_stats[{part!r}] have {got[0] if got else 0} dimensions, the "
                         f"config's model.{part}_dim is {dim}")
    self.gripper_dim = None if gripper_dim is None else int(gripper_dim) % mc.action_dim
    # The loader's transforms (fisjax/data/transforms.py): no train/serve skew.
    self.transforms = transforms.observation_chain(mc)
    self.text_tokenizer = self.transforms.text_tokenizer
    self.action_tokenizer = self.transforms.action_tokenizer
    self.model = models.get(mc)
    self.inputs = set(self.model.action_spec.inputs)
    # Absolute targets are turned into offsets from the observed state, so it is always read.
    self.absolute = actions_lib.translation(mc) == "absolute"
    # "previous_action": the state token reads obs["previous_action"] (the control loop's).
    self.state_source = spec.state_source(mc)
    # The clouds' workspace box (config.model.pointcloud.bounds), as in training: [2, 3] or None.
    self.cloud_bounds = self.transforms.bounds
    self._passed: dict = {}  # observation signature -> batched, of those check_obs passed
    self.__name__ = "policy_fn"  # for jax.jit's and profilers' names

  # --- text -------------------------------------------------------------------------------------

  def tokenize(self, instruction: str | list[str]) -> dict[str, np.ndarray]:
    """The prompt of ``instruction``: ``tokens`` int32 [L] and ``token_mask`` bool [L]
    (``[B, L]`` for a list of instructions), as the training data builds it."""
    if isinstance(instruction, (list, tuple)):
      rows = [self.tokenize(i) for i in instruction]
      return {k: np.stack([r[k] for r in rows]) for k in ("tokens", "token_mask")}
    if not isinstance(instruction, str):
      raise ValueError(f"instruction: expected a string, got {type(instruction).__name__}")
    p = self.transforms.prompt(instruction)
    return {"tokens": p["tokens"], "token_mask": p["token_mask"]}

  # --- validation -------------------------------------------------------------------------------

  def check_obs(self, obs: Mapping[str, Any]) -> bool:
    """Checks ``obs`` against the format in the module docstring; returns whether it is batched.

    Shapes and dtypes always; values (NaN/inf in state, points, depth; token ids) where the
    arrays are concrete. Raises ``ValueError`` naming the key, the expected and the received
    shape/dtype. An observation of the keys, shapes and dtypes of one that passed before (a
    robot's every control step) has only its values checked: the shape checks cost ~0.5 ms of
    host time a step (docs/benchmarks.md, "Dispatch").
    """
    sig = _signature(obs)
    batched = None if sig is None else self._passed.get(sig)
    if batched is not None:
      self._check_values(obs)
      return batched
    batched = self._check_obs(obs)
    if sig is not None and len(self._passed) < 64:  # a few shapes per robot, bounded anyway
      self._passed[sig] = batched
    return batched

  def _check_values(self, obs: Mapping[str, Any]) -> None:
    """The value checks of :meth:`_check_obs` on an observation whose shapes passed it."""
    self._check_token_ids(obs["tokens"])
    if "state" in self.inputs or self.absolute:
      _check_finite("obs['state']", obs["state"])
    if "point_cloud" in self.inputs:
      _check_finite("obs['point_cloud']", obs["point_cloud"])

  def _check_obs(self, obs: Mapping[str, Any]) -> bool:
    """:meth:`check_obs` in full (shapes, dtypes and values)."""
    mc = self.model_config
    if not isinstance(obs, Mapping):
      raise ValueError(f"obs: expected a dict, got {type(obs).__name__}")
    if "tokens" not in obs:
      hint = (" (pass it through policy_fn.tokenize before jit)" if "instruction" in obs
              else "; make them with policy_fn.tokenize(instruction)")
      raise ValueError(f"obs['tokens']: missing, expected [(B,) {mc.text.max_len}] int32 prompt "
                       f"tokens{hint}; got keys {sorted(obs)}")
    tokens = obs["tokens"]
    if len(_shape(tokens)) not in (1, 2):
      raise ValueError(f"obs['tokens']: expected [L] or [B, L] int32, got {_describe(tokens)}")
    batched = len(_shape(tokens)) == 2
    lead = _shape(tokens)[:1] if batched else ()
    lead_txt = "B, " if batched else ""

    def check(key, x, shape, dtype, where=None):
      name = where or f"obs[{key!r}]"
      want = "[" + lead_txt + ", ".join(str(s) for s in shape) + f"] {np.dtype(dtype)}"
      if isinstance(x, (str, Mapping)) or _dtype(x) is None:
        raise ValueError(f"{name}: expected {want}, got {_describe(x)}")
      if _shape(x) != lead + tuple(shape) or np.dtype(_dtype(x)) != np.dtype(dtype):
        extra = f" (batch {lead[0]} from obs['tokens'])" if batched else ""
        raise ValueError(f"{name}: expected {want}{extra}, got {_describe(x)}")

    finite = _check_finite
    def get(key, what):
      if key not in obs:
        raise ValueError(f"obs[{key!r}]: missing, expected {what}; got keys {sorted(obs)}")
      return obs[key]

    want = spec.robot_obs(mc, tuple(self.inputs))
    length = _shape(tokens)[-1]
    check("tokens", tokens, (length,), want["tokens"].dtype)
    if (length,) != want["tokens"].shape:
      raise ValueError(f"obs['tokens']: expected [{lead_txt}{mc.text.max_len}] int32 "
                       f"(model.text.max_len), got {_describe(tokens)}")
    check("token_mask", get("token_mask", f"[{lead_txt}{length}] bool"), (length,),
          want["token_mask"].dtype)
    self._check_token_ids(tokens)
    if "image" in self.inputs:
      s = mc.image_size
      images = get("images", f"{{camera: [{lead_txt}{s}, {s}, 3] uint8}} for cameras "
                   f"{tuple(mc.cameras)}")
      if not isinstance(images, Mapping):
        raise ValueError(f"obs['images']: expected a dict {{camera: [{lead_txt}{s}, {s}, 3] "
                         f"uint8}} for cameras {tuple(mc.cameras)}, got {_describe(images)}")
      for cam in mc.cameras:
        if cam not in images:
          raise ValueError(f"obs['images'][{cam!r}]: missing camera, expected "
                           f"[{lead_txt}{s}, {s}, 3] uint8; got cameras {sorted(images)}")
        check("images", images[cam], want["images"][cam].shape, want["images"][cam].dtype,
              f"obs['images'][{cam!r}]")
    if "state" in self.inputs or self.absolute:
      state_spec = spec.model_obs(mc, ("state",))["state"]  # also read for absolute targets
      state = get("state", state_spec.describe("B" if batched else ""))
      check("state", state, state_spec.shape, state_spec.dtype)
      finite("obs['state']", state)
    if "point_cloud" in self.inputs:
      n = mc.pointcloud.num_points
      if "point_cloud" in obs:
        check("point_cloud", obs["point_cloud"], want["point_cloud"].shape,
              want["point_cloud"].dtype)
        finite("obs['point_cloud']", obs["point_cloud"])
      elif "depth" in obs:
        self._check_depth(obs, check, finite, lead_txt)
      else:
        raise ValueError(f"obs['point_cloud']: missing, expected [{lead_txt}{n}, 3] float32 "
                         f"(world frame, m) or 'depth' + 'intrinsics' + 'extrinsics' per "
                         f"camera; got keys {sorted(obs)}")
    return batched

  def _check_token_ids(self, tokens) -> None:
    """Concrete token ids must index the vocabulary: an id outside it embeds as NaN (JAX's
    out-of-bounds gather) and no action would be computed from it."""
    vocab = int(self.model_config.llm.vocab_size)
    if _is_concrete(tokens):
      t = np.asarray(tokens)
      bad = (t < 0) | (t >= vocab)
      if bad.any():
        raise ValueError(f"obs['tokens']: {int(bad.sum())} ids outside the vocabulary [0, {vocab}) "
                         f"(model.llm.vocab_size), e.g. {int(t[bad].flat[0])}; make the prompt "
                         "with policy_fn.tokenize(instruction)")

  def _check_depth(self, obs, check, finite, lead_txt):
    depth = obs["depth"]
    if not isinstance(depth, Mapping) or not depth:
      raise ValueError(f"obs['depth']: expected {{camera: [{lead_txt}h, w] float32}}, got "
                       f"{_describe(depth)}")
    for part, shape in (("intrinsics", (3, 3)), ("extrinsics", (4, 4))):
      if not isinstance(obs.get(part), Mapping):
        raise ValueError(f"obs[{part!r}]: expected {{camera: [{lead_txt}{shape[0]}, "
                         f"{shape[1]}] float32}} with obs['depth'], got "
                         f"{_describe(obs.get(part)) if part in obs else 'nothing'}")
    for cam, d in depth.items():
      if isinstance(d, (str, Mapping)) or len(_shape(d)) < 2:
        raise ValueError(f"obs['depth'][{cam!r}]: expected [{lead_txt}h, w] float32, got "
                         f"{_describe(d)}")
      check("depth", d, _shape(d)[-2:], np.float32, f"obs['depth'][{cam!r}]")
      for part, shape in (("intrinsics", (3, 3)), ("extrinsics", (4, 4))):
        if cam not in obs[part]:
          raise ValueError(f"obs[{part!r}][{cam!r}]: missing for the depth camera {cam!r}, "
                           f"expected [{lead_txt}{shape[0]}, {shape[1]}] float32")
        check(part, obs[part][cam], shape, np.float32, f"obs[{part!r}][{cam!r}]")
        finite(f"obs[{part!r}][{cam!r}]", obs[part][cam])
      # Depth may hold inf for "no surface" (0 is the convention); NaN never.
      if _is_concrete(d) and bool(np.any(np.isnan(np.asarray(d)))):
        raise ValueError(f"obs['depth'][{cam!r}]: NaN values in {_describe(d)}")

  # --- the pieces -------------------------------------------------------------------------------

  def model_obs(self, obs: Mapping[str, Any], rng: jax.Array | None = None) -> dict:
    """Robot obs -> the model's batched obs (docs/design.md) through the loader's transforms
    (fisjax/data/transforms.py): images stacked on the view axis, state normalised, the cloud
    cropped or made from depth. ``rng`` samples the cloud's points (None: key 0)."""
    batched = len(_shape(obs["tokens"])) == 2
    add = (lambda x: jnp.asarray(x)) if batched else (lambda x: jnp.asarray(x)[None])
    keys = ("tokens", "token_mask", "images", "state", "point_cloud", "depth", "intrinsics",
            "extrinsics")
    obs_in = {k: jax.tree.map(add, obs[k]) for k in keys if k in obs}
    if self.state_source != "previous_action" or "state" not in self.inputs:
      return self.transforms(obs_in, rng, self.stats["state"], self.inputs)
    # The state token reads the action sent before (already normalised; zeros at the start).
    out = self.transforms(obs_in, rng, self.stats["state"], self.inputs - {"state"})
    prev = obs.get("previous_action")
    out["state"] = (jnp.zeros((out["tokens"].shape[0], self.model_config.action_dim), jnp.float32)
                    if prev is None else add(prev).astype(jnp.float32))
    return out

  def system2(self, params, model_obs: dict, rng: jax.Array) -> dict:
    """The slow pass: ``aux`` (the keys of ``model.action_spec.aux_keys``: ``latent`` [B, T2,
    D], ``latent_mask`` for FiS; ``{}`` for a variant that caches nothing)."""
    return self.model.system2(params, model_obs, rng)

  def system1(self, params, model_obs: dict, aux: dict, rng: jax.Array) -> jax.Array:
    """The fast pass on a (possibly stale) ``aux``: [B, H, A] NORMALISED actions."""
    return self.model.system1(params, model_obs, aux, rng)

  def refresh(self, params, model_obs: dict, rng: jax.Array):
    """Both systems on the same observation, the encoders run once for both where the variant
    can: ``(chunk [B, H, A] NORMALISED, aux)``."""
    return self.model.refresh(params, model_obs, rng)

  def params_read(self, system: str) -> tuple[str, ...] | None:
    """The param subtrees ``system`` ("system1", "system2", "refresh") reads (the variant's
    :meth:`~fisjax.models.Variant.params_read`; None: all)."""
    return self.model.params_read(system)

  def select_params(self, params, system: str):
    """The subtree of ``params`` that ``system`` reads (select it once, outside the loop):
    ``system1(policy_fn.select_params(params, "system1"), ...)`` gives what ``system1(params,
    ...)`` gives, and its call passes fewer leaves."""
    return models.select_params(params, self.params_read(system))

  def postprocess(self, actions: jax.Array, state: jax.Array | None = None, *,
                  return_unsafe: bool = False) -> jax.Array:
    """Normalised [..., A] (or chunks [..., H, A]) -> robot units: clip to [-1, 1] where
    normalised, un-normalise, binarise the gripper at 0.5; with
    ``config.model.action_translation="absolute"`` the target positions become offsets from the
    robot-unit ``state [..., S]`` (:func:`fisjax.actions.to_relative`; required then, else
    only the safe action's gripper reads it). An action that is not finite becomes the safe
    action (:meth:`hold_if_not_finite`); ``return_unsafe``: ``(actions, unsafe [...])``."""
    raw = actions
    stats = self.stats["action"]
    mask = jnp.asarray(stats["mask"])
    actions = jnp.where(mask, jnp.clip(actions, -1.0, 1.0), actions)
    actions = normalization.unnormalize(actions, stats)
    if self.gripper_dim is not None:
      g = self.gripper_dim
      actions = actions.at[..., g].set(jnp.where(actions[..., g] > 0.5, 1.0, 0.0))
    if self.absolute:
      if state is None:
        raise ValueError("postprocess: the robot state is needed to turn the absolute targets "
                         "(config.model.action_translation='absolute') into offsets")
      actions = actions_lib.to_relative(actions, jnp.asarray(state, jnp.float32))
    actions, unsafe = self.hold_if_not_finite(raw, actions, state)
    return (actions, unsafe) if return_unsafe else actions

  def executed_action(self, actions: jax.Array) -> jax.Array:
    """Normalised ``[..., A]`` (the model's output for the action sent) -> that action as the
    training data holds it, normalised: clipped to [-1, 1] where normalised and the gripper
    binarised at 0.5 in robot units, as :meth:`postprocess` sends it (translation in the
    model's own frame: no offset conversion). The next step's ``obs["previous_action"]``."""
    stats = self.stats["action"]
    actions = jnp.where(jnp.asarray(stats["mask"]), jnp.clip(actions, -1.0, 1.0), actions)
    if self.gripper_dim is None:
      return actions
    raw = normalization.unnormalize(actions, stats)
    g = self.gripper_dim
    raw = raw.at[..., g].set(jnp.where(raw[..., g] > 0.5, 1.0, 0.0))
    return actions.at[..., g].set(normalization.normalize(raw, stats)[..., g])

  def _robot_state(self, obs: Mapping[str, Any], batched: bool) -> jax.Array | None:
    """``obs["state"]`` as [B, S] float32 when it is there and of the config's size (read for
    absolute targets and the safe action's gripper), else None."""
    mc = self.model_config
    if "state" not in obs or _shape(obs["state"])[-1:] != (mc.state_dim,) or \
        len(_shape(obs["state"])) != 1 + batched:
      return None
    state = jnp.asarray(obs["state"], jnp.float32)
    return state if batched else state[None]

  def hold_if_not_finite(self, raw: jax.Array, actions: jax.Array,
                         state: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """The safe action in place of every action that is not finite: ``(actions, unsafe)``.

    An action (the last axis) is unsafe when the model's normalised output ``raw [..., A]`` or
    the robot-unit ``actions [..., A]`` made from it holds NaN/inf (a NaN observation under
    ``jit``, where :meth:`check_obs` cannot look at values), or, with absolute targets, when the
    state position they are offsets from is not finite (every action of the chunk then, also
    the later ones that are offsets between finite targets). It is replaced by *hold
    position*: zero translation and rotation deltas (the output is an offset in both
    ``action_translation`` modes, so zeros mean "stay" in both), and the gripper unchanged:
    the robot-unit ``state [..., S]``'s last dimension (the gripper opening 0..1 of the built-in
    suite) binarised at 0.5 like the policy's own gripper, where that is finite; else the
    model's own binarised gripper where its output was finite; else 1 (open, the sim's "do
    nothing"). Without a gripper dimension all of the action is zeros. ``unsafe`` is bool
    ``actions.shape[:-1]``; :meth:`__call__` reports it (any over the chunk) as
    ``aux["unsafe_action"]``.
    """
    unsafe = ~jnp.all(jnp.isfinite(raw), axis=-1) | ~jnp.all(jnp.isfinite(actions), axis=-1)
    state = None if state is None else jnp.asarray(state, jnp.float32)

    def per_action(x):  # [...] of the state's lead -> actions.shape[:-1] (over a chunk's H)
      return jnp.broadcast_to(x.reshape(x.shape + (1,) * (unsafe.ndim - x.ndim)), unsafe.shape)

    if self.absolute and state is not None:  # every offset of the chunk comes from that state
      unsafe = unsafe | per_action(~jnp.all(jnp.isfinite(state[..., actions_lib.POSITION]), -1))
    hold = jnp.zeros_like(actions)
    if self.gripper_dim is not None:
      g = self.gripper_dim
      grip = jnp.where(jnp.isfinite(raw[..., g]), actions[..., g], 1.0)
      if state is not None:
        held = per_action(state[..., -1])
        grip = jnp.where(jnp.isfinite(held), jnp.where(held > 0.5, 1.0, 0.0), grip)
      hold = hold.at[..., g].set(grip)
    return jnp.where(unsafe[..., None], hold, actions), unsafe

  # --- the whole policy -------------------------------------------------------------------------

  def __call__(self, params, obs: Mapping[str, Any], rng: jax.Array | None = None,
               latent: Mapping[str, Any] | None = None):
    """One decision: ``(actions [(B,) H, A] robot units, aux)``.

    Args:
      params: the model's params.
      obs: the observation (module docstring).
      rng: PRNG key of the diffusion noise (and depth-point sampling); None: a fixed key, so
        the call is deterministic.
      latent: an earlier call's ``aux`` to reuse its System 2 latent; None runs System 2.
    """
    if "instruction" in obs and "tokens" not in obs:
      obs = {**{k: v for k, v in obs.items() if k != "instruction"},
             **self.tokenize(obs["instruction"])}
    batched = self.check_obs(obs)
    rng = jax.random.PRNGKey(0) if rng is None else rng
    k_obs, k_act = jax.random.split(rng)
    model_obs = self.model_obs(obs, k_obs)
    if latent is None:
      chunk, aux = self.refresh(params, model_obs, k_act)
    else:
      aux = dict(latent) if batched else jax.tree.map(lambda x: jnp.asarray(x)[None], dict(latent))
      missing = [k for k in self.model.action_spec.aux_keys if k not in aux]
      if missing:
        raise ValueError(f"latent: missing {missing}; pass the aux that policy_fn returned")
      # System 1's key inside refresh_fn: the same rng with a reused latent gives the same chunk.
      chunk = self.system1(params, model_obs, aux, jax.random.split(k_act)[1])
    state = self._robot_state(obs, batched)
    actions, unsafe = self.postprocess(chunk, state, return_unsafe=True)
    aux = {**aux, "unsafe_action": jnp.any(unsafe, axis=-1)}  # [B]: the chunk was held
    if not batched:
      actions = actions[0]
      aux = jax.tree.map(lambda x: x[0], aux)
    return actions, aux


def make_policy_fn(config, norm_stats: Mapping[str, Any], *, dataset: str | None = None,
                   gripper_dim: int | None = -1) -> PolicyFn:
  """``policy_fn(params, obs, rng=None, latent=None) -> (actions, aux)``: see :class:`PolicyFn`."""
  return PolicyFn(config, norm_stats, dataset=dataset, gripper_dim=gripper_dim)


# ------------------------------------------------------------------------------------------------
# Simulator observations.


def from_sim_obs(sim_obs: Mapping[str, Any], prompt: Mapping[str, Any],
                 camera_names=("front",)) -> dict:
  """``fisjax.sim`` ``State.obs`` (batched or not) + prompt tokens -> the policy's obs.

  The sim names its first camera's image ``image`` and the others ``image_<name>``; the cloud is
  the first camera's, already in the world frame. Pure (works under ``jit``).

  Args:
    sim_obs: ``state.obs``.
    prompt: ``{"tokens", "token_mask"}`` (from :meth:`PolicyFn.tokenize`), batched like
      ``sim_obs``.
    camera_names: the env's ``camera_names``, in its order.
  """
  images = {}
  for i, name in enumerate(camera_names):
    key = geometry.sim_obs_key("image", i, name)
    if key not in sim_obs:
      raise ValueError(f"sim obs: no {key!r} for camera {name!r}; got keys {sorted(sim_obs)} "
                       "(make the env with the policy's cameras)")
    images[name] = sim_obs[key]
  obs = {"images": images, "state": sim_obs["state"], "tokens": prompt["tokens"],
         "token_mask": prompt["token_mask"]}
  if "point_cloud" in sim_obs:
    obs["point_cloud"] = sim_obs["point_cloud"]
  return obs


# ------------------------------------------------------------------------------------------------
# Restoring a trained policy.


def _config_from_json(tree: Any) -> Any:
  """The checkpoint's config JSON -> ConfigDict, with JSON lists back to tuples (as the config
  files write them)."""
  if isinstance(tree, Mapping):
    return ml_collections.ConfigDict({k: _config_from_json(v) for k, v in tree.items()})
  if isinstance(tree, list):
    return tuple(_config_from_json(v) for v in tree)
  return tree


@dataclasses.dataclass
class Policy:
  """A trained policy: ``params, config, norm_stats = fisjax.load_policy(workdir)`` unpacks it.

  Attributes:
    params: the model params (on the first local device).
    config: the run's full config (``ml_collections.ConfigDict``).
    norm_stats: the run's normalisation statistics ``{dataset: {"action", "state"}}``.
    step: the training step of the checkpoint.
    path: the checkpoint directory it came from.
  """
  params: Any
  config: ml_collections.ConfigDict
  norm_stats: dict
  step: int
  path: str

  def __iter__(self):
    return iter((self.params, self.config, self.norm_stats))

  def policy_fn(self, **kwargs) -> PolicyFn:
    """:func:`make_policy_fn` of this policy's config and statistics."""
    return make_policy_fn(self.config, self.norm_stats, **kwargs)


def load_policy(workdir_or_checkpoint: str | os.PathLike, step: int | None = None,
                ema: bool = False) -> Policy:
  """Restores a training run's params, config and statistics in one call.

  Args:
    workdir_or_checkpoint: the run's workdir (holding ``checkpoints/``; the latest complete step
      is used unless ``step`` is given) or one step's directory ``<workdir>/checkpoints/<step>``.
    step: the training step to restore.
    ema: the EMA params (the run needs ``train.ema_decay > 0``).

  Returns:
    A :class:`Policy`.
  """
  from fisjax.training import checkpoint  # noqa: PLC0415  (orbax only when restoring)

  path = os.path.abspath(os.fspath(workdir_or_checkpoint))
  if not os.path.exists(path):
    raise FileNotFoundError(f"load_policy: {path} does not exist (expected a training workdir "
                            "or a checkpoint step directory)")
  workdir = path
  name = os.path.basename(path)
  if name.isdigit() and os.path.basename(os.path.dirname(path)) == "checkpoints":
    if step is not None and int(step) != int(name):
      raise ValueError(f"load_policy: step={step} contradicts the checkpoint directory {path}")
    workdir, step = os.path.dirname(os.path.dirname(path)), int(name)
  elif name == "checkpoints":
    workdir = os.path.dirname(path)
  restored = checkpoint.load_for_inference(workdir, step=step, ema=ema)
  config = _config_from_json(restored["config"])
  return Policy(params=restored["params"], config=config, norm_stats=restored["norm_stats"],
                step=int(restored["step"]),
                path=os.path.join(workdir, "checkpoints", str(restored["step"])))


def __getattr__(name: str):
  # The checkpoint's errors without importing orbax until a policy is restored.
  if name == "UnreadableCheckpointError":
    from fisjax.training.checkpoint import UnreadableCheckpointError  # noqa: PLC0415
    return UnreadableCheckpointError
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
