"""Mesh resolution, sharding rules, the optimizer against a float64 NumPy AdamW, JSON encoding."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import training_toy
from jax.sharding import PartitionSpec as P

import fisjax
from fisjax.training import checkpoint, optimizer, sharding, trainer


def test_mesh_shape_resolves_minus_one_and_rejects_bad_sizes():
  assert sharding.mesh_shape({"data": -1, "fsdp": 2}, 8) == {"data": 4, "fsdp": 2}
  assert sharding.mesh_shape({"data": 2, "fsdp": -1}, 8) == {"data": 2, "fsdp": 4}
  with pytest.raises(ValueError, match="needs 6 devices"):
    sharding.mesh_shape({"data": 3, "fsdp": 2}, 8)
  with pytest.raises(ValueError, match="at most one axis"):
    sharding.mesh_shape({"data": -1, "fsdp": -1}, 8)
  with pytest.raises(ValueError, match="unknown axes.*tensor"):
    sharding.mesh_shape({"data": -1, "tensor": 2}, 8)
  with pytest.raises(ValueError, match="do not divide"):
    sharding.mesh_shape({"data": -1, "fsdp": 3}, 8)


def test_make_mesh_on_this_host():
  mesh = sharding.make_mesh({"data": -1, "fsdp": 1})
  assert mesh.axis_names == ("data", "fsdp")
  assert mesh.devices.size == jax.device_count()


@pytest.mark.parametrize("shape, fsdp, min_size, expected", [
    ((4096, 11008), 8, 1024, P(None, "fsdp")),   # largest divisible dim
    ((11008, 4096), 8, 1024, P("fsdp", None)),
    ((32000, 4096), 3, 1024, P()),               # 3 divides neither dimension
    ((30, 4096), 3, 1024, P("fsdp", None)),      # only the divisible one, even if smaller
    ((4096,), 8, 1 << 14, P()),                  # below the size threshold: replicated
    ((), 8, 0, P()),                             # scalars (Adam's count) replicated
    ((64, 64), 1, 0, P()),                       # no fsdp axis
    ((8, 8), 2, 0, P("fsdp", None)),             # tie: the first dimension
])
def test_param_partition_spec(shape, fsdp, min_size, expected):
  assert sharding.param_partition_spec(shape, fsdp, min_size) == expected


def test_optimizer_state_follows_params():
  mesh = sharding.make_mesh({"data": 1, "fsdp": 1}, devices=jax.devices()[:1])
  params = training_toy.init_fn(None, jax.random.PRNGKey(0))
  opt = optimizer.make_optimizer(training_toy.toy_config().train)
  state = {"params": params, "opt_state": opt.init(params)}
  shardings = sharding.state_shardings(state, mesh, 64)
  adam = [s for s in jax.tree.leaves(state["opt_state"], is_leaf=lambda x: hasattr(x, "mu"))
          if hasattr(s, "mu")][0]
  adam_sh = [s for s in jax.tree.leaves(shardings["opt_state"],
                                        is_leaf=lambda x: hasattr(x, "mu")) if hasattr(s, "mu")][0]
  assert jax.tree.structure(adam.mu) == jax.tree.structure(params)
  assert jax.tree.leaves(adam_sh.mu) == jax.tree.leaves(shardings["params"])


def test_weight_decay_mask():
  params = {
      "llm": {"embed": {"embedding": jnp.zeros((10, 4))}, "final_norm": {"scale": jnp.zeros(4)},
              "block_0": {"attn": {"q": {"kernel": jnp.zeros((4, 4))}},
                          "mlp": {"bias": jnp.zeros(4)}},
              "lm_head": {"kernel": jnp.zeros((4, 10))}},
      "vision": {"pos_embedding": jnp.zeros((1, 16, 4)), "registers": jnp.zeros((1, 4, 4)),
                 "cls_token": jnp.zeros((1, 1, 4)), "ls1": {"scale": jnp.zeros(4)}},
      "action_embed": {"Dense_0": {"kernel": jnp.zeros((7, 4))}},
  }
  mask = optimizer.weight_decay_mask(params)
  decayed = sorted(jax.tree_util.keystr(k) for k, v in
                   jax.tree_util.tree_flatten_with_path(mask)[0] if v)
  assert decayed == ["['action_embed']['Dense_0']['kernel']",
                     "['llm']['block_0']['attn']['q']['kernel']", "['llm']['lm_head']['kernel']"]


def test_schedule_matches_closed_form():
  train = training_toy.toy_config(steps=50, warmup_steps=10, learning_rate=1e-3,
                                  end_learning_rate=1e-5).train
  schedule = optimizer.learning_rate_schedule(train)
  for s in [0, 3, 10, 11, 30, 49, 50]:
    if s < 10:
      expected = 1e-3 * s / 10
    else:
      expected = 1e-5 + (1e-3 - 1e-5) * 0.5 * (1 + math.cos(math.pi * (s - 10) / 40))
    np.testing.assert_allclose(float(schedule(s)), expected, rtol=1e-5, atol=1e-9)
  with pytest.raises(ValueError, match="warmup_steps"):
    optimizer.learning_rate_schedule(training_toy.toy_config(steps=5, warmup_steps=5).train)


def test_optimizer_matches_numpy_adamw_with_clipping_and_mask():
  train = training_toy.toy_config(steps=10, warmup_steps=2, learning_rate=1e-2,
                                  weight_decay=0.1, grad_clip=0.5).train
  opt = optimizer.make_optimizer(train)
  rng = np.random.default_rng(0)
  params = {"w": {"kernel": rng.normal(size=(3, 4))}, "b": {"bias": rng.normal(size=(4,))}}
  params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
  ref = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
  m = jax.tree.map(np.zeros_like, ref)
  v = jax.tree.map(np.zeros_like, ref)
  state = opt.init(params)
  decay = {"w": {"kernel": True}, "b": {"bias": False}}
  for t in range(1, 5):
    grads = {"w": {"kernel": rng.normal(size=(3, 4))}, "b": {"bias": rng.normal(size=(4,))}}
    # float64 reference: clip by global norm, Adam moments with bias correction, decoupled decay.
    gnorm = math.sqrt(sum(float(np.sum(g ** 2)) for g in jax.tree.leaves(grads)))
    g64 = jax.tree.map(lambda g, gnorm=gnorm: g * min(1.0, 0.5 / gnorm), grads)
    lr = 1e-2 * (t - 1) / 2 if t - 1 < 2 else \
        0.5 * 1e-2 * (1 + math.cos(math.pi * (t - 1 - 2) / 8))
    m = jax.tree.map(lambda a, g: 0.9 * a + 0.1 * g, m, g64)
    v = jax.tree.map(lambda a, g: 0.999 * a + 0.001 * g * g, v, g64)
    ref = jax.tree.map(
        lambda p, a, b, d, lr=lr, t=t: p - lr * (a / (1 - 0.9 ** t)
                                                 / (np.sqrt(b / (1 - 0.999 ** t)) + 1e-8)
                                                 + (0.1 * p if d else 0.0)),
        ref, m, v, decay)
    updates, state = opt.update(jax.tree.map(lambda g: jnp.asarray(g, jnp.float32), grads),
                                state, params)
    params = jax.tree.map(lambda p, u: p + u, params, updates)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(ref)):
      np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-6)


def test_json_encoding_round_trips_arrays():
  stats = {"fisjax_sim": {"action": {"q01": np.arange(7, dtype=np.float32) / 3,
                                     "mask": np.array([True] * 6 + [False])},
                          "num_transitions": np.int64(12), "name": "x"}}
  back = checkpoint.from_jsonable(checkpoint.to_jsonable(stats))
  np.testing.assert_array_equal(back["fisjax_sim"]["action"]["q01"],
                                stats["fisjax_sim"]["action"]["q01"])
  assert back["fisjax_sim"]["action"]["q01"].dtype == np.float32
  assert back["fisjax_sim"]["action"]["mask"].dtype == np.bool_
  assert back["fisjax_sim"]["num_transitions"] == 12 and back["fisjax_sim"]["name"] == "x"


def test_global_batch_error_names_the_key():
  mesh = sharding.make_mesh({"data": -1, "fsdp": 1})
  out = sharding.make_global_batch({"a": np.zeros((4, 2), np.float32)}, mesh)
  assert out["a"].shape == (4, 2) and isinstance(out["a"], jax.Array)
  with pytest.raises(ValueError, match=r"batch\['s1_obs'\]\['state'\].*shape \(\)"):
    sharding.make_global_batch({"s1_obs": {"state": np.float32(1.0)}}, mesh)


def test_missing_sim_dataset_is_reported_or_collected(tmp_path, monkeypatch):
  from fisjax.datagen import collect as collect_lib
  from fisjax.datagen import sim_dataset
  from fisjax.sim import episodes as episodes_lib
  from fisjax.training import trainer
  config = training_toy.toy_config()
  config.data.datasets[0].data_dir = str(tmp_path / "nowhere")
  config.data.build_if_missing = False
  for check in (sim_dataset.ensure_sim_dataset, lambda c, **_: trainer.check_datasets(c)):
    with pytest.raises(trainer.UnavailableError,
                       match=r"'fisjax_sim' not found.*fisjax\.datagen\.collect"):
      check(config, log=lambda *_: None)
  assert not (tmp_path / "nowhere").exists()  # nothing was made up

  # build_if_missing: the collector runs with the config's sim settings (tests/test_collect.py
  # tests the collector itself; here only what the trainer hands it).
  calls, lines = [], []
  monkeypatch.setattr(collect_lib, "collect", lambda *a, **k: calls.append((a, k)) or {"path": "p"})
  config.data.build_if_missing = True
  config.data.episodes_per_task = 7
  config.sim.image_size, config.sim.num_points, config.seed = 32, 64, 5
  config.eval.episodes = 12  # also the collection's batch: eval.py reuses its env programs
  with pytest.raises(trainer.UnavailableError, match=r"train\.py collects it first"):
    trainer.check_datasets(config)  # the trainer alone never collects
  assert not calls
  sim_dataset.ensure_sim_dataset(config, log=lines.append)
  (args, kwargs), = calls
  assert args == ("all", 7, str(tmp_path / "nowhere"))
  assert kwargs["settings"] == episodes_lib.Settings(batch=12, seed=5, mode="keyframe",
                                                     image_size=32, num_points=64)
  assert kwargs["name"] == "fisjax_sim"
  assert "7 successful episodes per task" in lines[0]
  assert "config.data.episodes_per_task" in lines[0]
  config.data.datasets[0].version = "2.0.0"
  with pytest.raises(trainer.UnavailableError, match=r"version '2.0.0'.*writes version 1.0.0"):
    sim_dataset.ensure_sim_dataset(config, log=lambda *_: None)


def test_distributed_needs_all_three_settings(monkeypatch):
  from fisjax.training import distributed
  for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "SLURM_NTASKS",
              "OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "FISJAX_DISTRIBUTED"):
    monkeypatch.delenv(var, raising=False)
  assert distributed.maybe_initialize() is False  # a plain single-process run
  monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1234")
  with pytest.raises(ValueError, match=r"num_processes=None, process_id=None"):
    distributed.maybe_initialize()


def test_compilation_cache_hits_from_another_directory(tmp_path):
  """A program cached in one directory loads from a copy of it elsewhere: the key does not
  depend on the cache's path (it did with JAX's default XLA-side autotune cache, whose path
  enters the compile options; every eval in a workdir other than the collection's then
  compiled all its env programs again)."""
  import shutil

  from fisjax import compile_cache, utils

  old_dir = jax.config.jax_compilation_cache_dir
  old_min = jax.config.jax_persistent_cache_min_compile_time_secs
  fn = lambda x: jnp.tanh(x) @ x.T + 3.0
  x = np.ones((8, 8), np.float32)  # a host array: nothing but fn is compiled
  try:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    compile_cache.use_compilation_cache(str(tmp_path / "a"))
    utils.compilation_cache_counts()  # starts the counting
    jax.clear_caches()  # earlier tests' in-memory programs would not reach the new directory
    jax.jit(fn)(x).block_until_ready()
    written = sorted(os.listdir(tmp_path / "a"))
    assert any(name.startswith("jit_") for name in written), written
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    compile_cache.use_compilation_cache(str(tmp_path / "b"))
    jax.clear_caches()
    before = utils.compilation_cache_counts()
    jax.jit(fn)(x).block_until_ready()
    after = utils.compilation_cache_counts()
    assert after["hits"] - before["hits"] >= 1 and after["misses"] == before["misses"]
    assert sorted(os.listdir(tmp_path / "b")) == written  # nothing new was compiled
  finally:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old_min)
    if old_dir:
      compile_cache.use_compilation_cache(old_dir)
    else:
      jax.config.update("jax_compilation_cache_dir", None)


def test_train_reports_a_bad_config_before_it_collects_the_dataset(tmp_path):
  """A config error (the schedule's warmup, the model's System 1 share) is a ConfigError from
  ``trainer.train`` before the loader runs: the missing sim dataset is not collected first (by
  the prepare_data that train.py passes)."""
  from fisjax.datagen import sim_dataset
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  data_dir = tmp_path / "data"
  for override, match in (({"train.steps": 4}, r"warmup_steps must be in \[0, train.steps=4\)"),
                          ({"model.s1_blocks": 9}, r"s1_blocks: expected 1 <= k < llm.depth")):
    config = fisjax.load_config(os.path.join(root, "configs", "tiny.py"), override)
    config.data.datasets[0].data_dir = str(data_dir)
    assert config.data.build_if_missing
    with pytest.raises(trainer.ConfigError, match=match):
      trainer.train(config, str(tmp_path / "run"), progress=False,
                    prepare_data=sim_dataset.ensure_sim_dataset)
    assert not data_dir.exists()  # nothing collected
