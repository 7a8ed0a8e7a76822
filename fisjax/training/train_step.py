"""The train state and the one jitted train step, ``L = L_fast + L_slow``.

The same function runs on one CPU device, on 8 GPUs and on several hosts: only the mesh and the
shardings passed to ``jax.jit`` change (``sharding.py``). The train state is a plain dict so that
orbax saves and restores it as an ordinary pytree::

    state = {
      "step": int32 [],              # optimizer updates done so far
      "params": ...,                 # float32 master weights (compute dtype: config.model.dtype)
      "opt_state": ...,              # optax state of make_optimizer(config.train)
      "rng": uint32 [2],             # base key; step k uses fold_in(rng, k)
      "ema_params": ...,             # only when config.train.ema_decay > 0
    }
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from fisjax.training import sharding as sharding_lib
from fisjax.training.optimizer import learning_rate_schedule, make_optimizer

#: ``loss_fn(params, model_config, batch, rng) -> (loss, metrics)``; fisjax.losses.fis_loss.
LossFn = Callable[[Any, ml_collections.ConfigDict, Any, jax.Array], tuple[jax.Array, dict]]
#: ``init_fn(config, rng) -> params``; fisjax.init_params.
InitFn = Callable[[ml_collections.ConfigDict, jax.Array], Any]


def init_train_state(config: ml_collections.ConfigDict, init_fn: InitFn,
                     optimizer: optax.GradientTransformation, rng: jax.Array) -> dict:
  """A fresh train state; pure, so it runs under ``jax.eval_shape`` and a sharded ``jax.jit``."""
  init_rng, train_rng = jax.random.split(rng)
  params = init_fn(config, init_rng)
  state = {
      "step": jnp.zeros((), jnp.int32),
      "params": params,
      "opt_state": optimizer.init(params),
      "rng": train_rng,
  }
  if float(config.train.ema_decay) > 0:
    state["ema_params"] = jax.tree.map(jnp.copy, params)
  return state


def _microbatches(batch: Any, accum: int, mesh: Mesh) -> Any:
  """``[B, ...] -> [accum, B / accum, ...]``, micro-batch k = rows k, k + accum, k + 2 accum, ...

  The strided split keeps every micro-batch spread over all batch devices (each device's
  contiguous block of rows holds rows of every micro-batch), so no data moves between devices.
  """
  def split(path, x):
    if x.shape[0] % accum:
      raise ValueError(f"batch{jax.tree_util.keystr(path)}: batch size {x.shape[0]} is not a "
                       f"multiple of config.train.grad_accum_steps={accum}")
    x = x.reshape(x.shape[0] // accum, accum, *x.shape[1:]).swapaxes(0, 1)
    return jax.lax.with_sharding_constraint(
        x, NamedSharding(mesh, P(None, sharding_lib.BATCH_AXES)))

  return jax.tree_util.tree_map_with_path(split, batch)


def make_train_step(config: ml_collections.ConfigDict, loss_fn: LossFn,
                    optimizer: optax.GradientTransformation, mesh: Mesh) -> Callable:
  """The pure train step ``(state, batch) -> (state, metrics)`` (not jitted; see :func:`jit_train_step`).

  ``metrics`` holds float32 scalars: ``loss`` and every metric of ``loss_fn`` (``l_fast``,
  ``l_slow``, ...), averaged over micro-batches; ``grad_norm`` (global norm before clipping);
  ``lr`` (the learning rate this update used) and ``finite`` (1.0 when the loss and every
  gradient are finite).
  """
  accum = int(config.train.grad_accum_steps)
  if accum < 1:
    raise ValueError(f"config.train.grad_accum_steps must be >= 1, got {accum}")
  ema_decay = float(config.train.ema_decay)
  schedule = learning_rate_schedule(config.train)
  grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

  def loss_and_grads(params, batch, rng):
    (loss, metrics), grads = grad_fn(params, config.model, batch, rng)
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
    return jnp.asarray(loss, jnp.float32), metrics, grads

  def step(state: dict, batch: Any) -> tuple[dict, dict]:
    params = state["params"]
    rng = jax.random.fold_in(state["rng"], state["step"])
    if accum == 1:
      loss, metrics, grads = loss_and_grads(params, batch, rng)
    else:
      micro = _microbatches(batch, accum, mesh)

      def body(carry, xs):
        k, mb = xs
        loss, metrics, grads = loss_and_grads(params, mb, jax.random.fold_in(rng, k))
        return jax.tree.map(jnp.add, carry, (loss, metrics, grads)), None

      zeros = jax.eval_shape(loss_and_grads, params, jax.tree.map(lambda x: x[0], micro), rng)
      zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zeros)
      total, _ = jax.lax.scan(body, zeros, (jnp.arange(accum), micro))
      loss, metrics, grads = jax.tree.map(lambda x: x / accum, total)

    grad_norm = optax.tree.norm(grads)
    updates, opt_state = optimizer.update(grads, state["opt_state"], params)
    new_params = optax.apply_updates(params, updates)
    new_state = dict(state, step=state["step"] + 1, params=new_params, opt_state=opt_state)
    if ema_decay > 0:
      new_state["ema_params"] = jax.tree.map(
          lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, state["ema_params"], new_params)
    metrics = {
        "loss": loss,
        **metrics,
        "grad_norm": grad_norm,
        "lr": jnp.asarray(schedule(state["step"]), jnp.float32),
        "finite": (jnp.isfinite(loss) & jnp.isfinite(grad_norm)).astype(jnp.float32),
    }
    return new_state, metrics

  return step


def jit_train_step(step: Callable, state_shardings: Any, mesh: Mesh) -> Callable:
  """``jax.jit`` of :func:`make_train_step` over ``mesh``; the input state's buffers are donated."""
  return jax.jit(
      step,
      in_shardings=(state_shardings, sharding_lib.batch_sharding(mesh)),
      out_shardings=(state_shardings, sharding_lib.replicated(mesh)),
      donate_argnums=(0,))


@dataclasses.dataclass(frozen=True)
class Training:
  """Everything :func:`make_training` derives from a config, a model and a mesh."""
  mesh: Mesh
  optimizer: optax.GradientTransformation
  abstract_state: Any  # jax.ShapeDtypeStruct leaves carrying their target sharding
  shardings: Any  # NamedSharding per state leaf (fisjax/training/sharding.py rules)
  init: Callable[[jax.Array], dict]  # jitted: rng -> state, created directly sharded
  step: Callable[[dict, Any], tuple[dict, dict]]  # jitted train step, state donated


def make_training(config: ml_collections.ConfigDict, init_fn: InitFn, loss_fn: LossFn,
                  mesh: Mesh) -> Training:
  """The optimizer, the state's shardings, and the jitted init and train step over ``mesh``."""
  optimizer = make_optimizer(config.train)
  init = functools.partial(init_train_state, config, init_fn, optimizer)
  abstract = jax.eval_shape(init, jax.random.PRNGKey(0))
  shardings = sharding_lib.state_shardings(abstract, mesh, int(config.train.fsdp_min_size))
  abstract = jax.tree.map(
      lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)
  step = jit_train_step(make_train_step(config, loss_fn, optimizer, mesh), shardings, mesh)
  return Training(mesh=mesh, optimizer=optimizer, abstract_state=abstract, shardings=shardings,
                  init=jax.jit(init, out_shardings=shardings), step=step)
