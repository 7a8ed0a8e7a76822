"""A stand-in model and data loader for the training tests, and a script that trains with them.

The model is a 2-layer MLP regression with the train step's interface
(``init_fn(config, rng)``, ``loss_fn(params, model_config, batch, rng) -> (loss, metrics)``);
the loader is a deterministic stream with the data pipeline's interface (``norm_stats``,
``state()``, ``restore(state)``). They exercise the real trainer, checkpoints and sharding
cheaply: the tests that need the real FiS model use it directly.

As a script (the subprocess tests)::

    python tests/training_toy.py --workdir W [--steps 6] [--mesh_data 4 --mesh_fsdp 2]
        [--kill_in_save STEP] [--coordinator localhost:PORT --num_processes 2 --process_id 0]
        [--save_params FILE.npz]
"""

from __future__ import annotations

import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)

import fisjax  # isort: skip  (sets XLA flags before jax starts)  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

IN, HIDDEN, OUT = 8, 64, 4
#: One persistent compilation cache for every toy run of the test session and its subprocesses,
#: so that each distinct train step compiles once (the toy's steps take 2-5 s to compile here):
#: the run's cache (tests/conftest.py), so that switching to it changes nothing.
XLA_CACHE = os.environ.get("FISJAX_TEST_XLA_CACHE") or os.path.join(
    tempfile.gettempdir(), f"fisjax_test_xla_cache_{os.getuid()}")


def toy_config(**train_overrides):
  """configs/tiny.py with a short, checkpoint-heavy train section for the toy model."""
  config = fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py"))
  config.data.batch_size = 16
  train = {"steps": 4, "warmup_steps": 1, "learning_rate": 1e-2, "weight_decay": 0.01,
           "log_every": 1, "checkpoint_every": 2, "keep_checkpoints": 3, "tensorboard": False,
           "fsdp_min_size": 64, "ema_decay": 0.9, "compilation_cache_dir": XLA_CACHE}
  train.update(train_overrides)
  for k, v in train.items():
    config.train[k] = v
  return config


def init_fn(config, rng):
  del config
  k0, k1 = jax.random.split(rng)
  return {
      "dense_0": {"kernel": jax.random.normal(k0, (IN, HIDDEN)) / np.sqrt(IN),
                  "bias": jnp.zeros((HIDDEN,))},
      "dense_1": {"kernel": jax.random.normal(k1, (HIDDEN, OUT)) / np.sqrt(HIDDEN),
                  "bias": jnp.zeros((OUT,))},
      "norm": {"scale": jnp.ones((HIDDEN,))},
  }


def loss_fn(params, model_config, batch, rng):
  """MSE (``l_fast``) of a noisy-input MLP plus a small output penalty (``l_slow``): uses the rng,
  so that a wrong per-step key breaks exact resume (``rng=None``: no noise)."""
  dtype = jnp.dtype(model_config.dtype)
  x = batch["x"]
  if rng is not None:
    x = x + 0.05 * jax.random.normal(rng, x.shape)
  p = jax.tree.map(lambda w: w.astype(dtype), params)
  h = jnp.tanh(x.astype(dtype) @ p["dense_0"]["kernel"] + p["dense_0"]["bias"]) * p["norm"]["scale"]
  pred = (h @ p["dense_1"]["kernel"] + p["dense_1"]["bias"]).astype(jnp.float32)
  l_fast = jnp.mean((pred - batch["y"]) ** 2)
  l_slow = 0.1 * jnp.mean(jnp.abs(pred))
  return l_fast + l_slow, {"l_fast": l_fast, "l_slow": l_slow}


class ToyLoader:
  """Host-local batches ``{"x": float32 [b, 8], "y": float32 [b, 4]}``, b = batch / processes.

  Batch number ``i`` of process ``p`` depends only on ``(seed, p, i)``, so ``restore`` is exact.
  ``nan_at`` makes batch number ``nan_at`` (0-based) hold NaN inputs.
  """

  def __init__(self, batch_size, seed=0, process_index=0, process_count=1, nan_at=None):
    self.local_batch = batch_size // process_count
    self.seed, self.process_index, self.nan_at = seed, process_index, nan_at
    self.position = 0
    self.norm_stats = {"toy": {"action": {"q01": np.full(OUT, -1.0, np.float32),
                                          "q99": np.ones(OUT, np.float32)}, "num": 3}}

  def make(self, position):
    rng = np.random.default_rng([self.seed, self.process_index, position])
    x = rng.normal(size=(self.local_batch, IN)).astype(np.float32)
    y = np.sin(x[:, :OUT]) + 0.5 * x[:, OUT:]
    if position == self.nan_at:
      x[0, 0] = np.nan
    return {"x": x, "y": y.astype(np.float32)}

  def __iter__(self):
    return self

  def __next__(self):
    batch = self.make(self.position)
    self.position += 1
    return batch

  def state(self):
    return {"position": self.position, "process_index": self.process_index}

  def restore(self, state):
    assert state["process_index"] == self.process_index, state
    self.position = int(state["position"])


class ConcatLoader(ToyLoader):
  """The global batch of ``process_count`` ToyLoaders in one process (rows in process order)."""

  def __init__(self, batch_size, process_count, seed=0):
    super().__init__(batch_size, seed)
    self.parts = [ToyLoader(batch_size, seed, p, process_count) for p in range(process_count)]

  def make(self, position):
    parts = [p.make(position) for p in self.parts]
    return {k: np.concatenate([b[k] for b in parts]) for k in parts[0]}


def params_of(workdir, step=None):
  from fisjax.training import checkpoint
  return checkpoint.load_for_inference(workdir, step)["params"]


def _kill_during_save(step):
  """SIGKILLs this process while orbax writes checkpoint ``step``: right after the JSON item
  ``data`` is written into the step's temporary directory, before the rename that commits it."""
  import inspect
  import signal

  from orbax.checkpoint import handlers
  original = handlers.JsonCheckpointHandler._save_fn
  assert callable(original), "orbax changed: JsonCheckpointHandler._save_fn is gone"

  # orbax 0.12's _save_fn is a coroutine function: calling it only makes the coroutine, and the
  # step's directory may not exist yet. Kill after the JSON file is really on disk (killing at
  # the call made the "partial save is left behind" check flaky under load).
  async def save_fn(self, item, directory):
    result = original(self, item, directory)
    if inspect.isawaitable(result):
      result = await result
    path = str(directory)
    # e.g. W/checkpoints/4.orbax-checkpoint-tmp/data.orbax-checkpoint-tmp
    if f"/{step}.orbax-checkpoint-tmp" in path and os.path.basename(path).startswith("data"):
      print(f"KILLING during save of step {step} ({path})", flush=True)
      os.kill(os.getpid(), signal.SIGKILL)
    return result

  handlers.JsonCheckpointHandler._save_fn = save_fn


def main(argv=None):
  import argparse
  parser = argparse.ArgumentParser()
  parser.add_argument("--workdir", required=True)
  parser.add_argument("--steps", type=int, default=4)
  parser.add_argument("--until_step", type=int, default=None)
  parser.add_argument("--mesh_data", type=int, default=-1)
  parser.add_argument("--mesh_fsdp", type=int, default=1)
  parser.add_argument("--kill_in_save", type=int, default=None)
  parser.add_argument("--coordinator", default=None)
  parser.add_argument("--num_processes", type=int, default=None)
  parser.add_argument("--process_id", type=int, default=None)
  parser.add_argument("--save_params", default=None)
  args = parser.parse_args(argv)

  from fisjax.training import distributed, trainer
  distributed.maybe_initialize(args.coordinator, args.num_processes, args.process_id)
  if args.kill_in_save is not None:
    _kill_during_save(args.kill_in_save)
  config = toy_config(steps=args.steps)
  config.train.mesh.data, config.train.mesh.fsdp = args.mesh_data, args.mesh_fsdp
  loader = ToyLoader(config.data.batch_size, 0, jax.process_index(), jax.process_count())
  out = trainer.train(config, args.workdir, init_fn=init_fn, loss_fn=loss_fn, loader=loader,
                      until_step=args.until_step, progress=False)
  if args.save_params:
    from jax.experimental import multihost_utils
    flat = {jax.tree_util.keystr(k): np.asarray(multihost_utils.process_allgather(v, tiled=True))
            for k, v in jax.tree_util.tree_flatten_with_path(out["state"]["params"])[0]}
    np.savez(args.save_params, **flat)


if __name__ == "__main__":
  main()
