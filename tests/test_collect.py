"""fisjax/datagen/collect.py (the episodes of fisjax/sim/episodes.py): the collected RLDS
dataset read back with fisjax's reader, checked against an independent replay of the episodes
(tests/sim_cache.py's camera-less env, its own jitted reset/step/expert), and interrupted runs
that resume.

One collector compile (close_box, 16 px images, batch 4) serves every test here.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import threading
import warnings

import jax
import numpy as np
import pytest
import sim_cache

import fisjax
from fisjax import sim
from fisjax.data import rlds
from fisjax.datagen import collect as collect_lib
from fisjax.datagen import sim_dataset
from fisjax.eval import rollout as rollout_lib
from fisjax.sim import episodes as episodes_lib
from fisjax.sim import tasks as tasks_lib

TASK = "close_box"
BATCH = 4  # = tests/test_sim_env.py's BATCH: the replay reuses sim_cache's compiled functions
SETTINGS = episodes_lib.Settings(batch=BATCH, image_size=16, num_points=32)
EPISODES = 3
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PATHS = ("steps/observation/image", "steps/observation/depth", "steps/observation/point_cloud",
         "steps/observation/state", "steps/observation/joint_pos", "steps/action", "steps/plan",
         "steps/language_instruction", "steps/reward", "steps/discount", "steps/is_first",
         "steps/is_last", "steps/is_terminal", "episode_metadata/task",
         "episode_metadata/intrinsics", "episode_metadata/extrinsics")


def _read(path, name=collect_lib.DATASET):
  source = rlds.RldsSource(name, path)
  return source, list(source.read(0, source.num_episodes, PATHS))


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
  out = tmp_path_factory.mktemp("collect")
  result = collect_lib.collect(TASK, EPISODES, str(out), settings=SETTINGS, progress=False,
                               log=lambda *_: None)
  return out, result


def _replay(keys, max_steps):
  """Independent rollout of the expert from the same reset keys: per step (state obs, expert
  action, phase), and the final success."""
  reset, step, expert = sim_cache.batched(TASK)
  state = reset(keys)
  states, actions, phases, done_before = [], [], [], []
  for _ in range(max_steps):
    action, phase = expert(state)
    states.append(np.asarray(state.obs["state"]))
    actions.append(np.asarray(action))
    phases.append(np.asarray(phase))
    done_before.append(np.asarray(state.done) > 0)
    state = step(state, action)
  stack = lambda xs: np.stack(xs, axis=1)
  return (stack(states), stack(actions), stack(phases), stack(done_before),
          np.asarray(state.metrics["success"]) > 0)


@pytest.mark.slow
def test_dataset_matches_an_independent_expert_replay(collected):
  out, result = collected
  source, episodes = _read(out)
  env = episodes_lib.make_env(TASK, SETTINGS)
  assert source.num_episodes == EPISODES
  assert result["stats"][TASK]["kept"] == EPISODES
  assert source.builder.info.metadata["tasks"] == [TASK]

  states, actions, phases, done_before, success = _replay(
      episodes_lib.episode_keys(TASK, 0, SETTINGS), env.horizon)
  kept = np.flatnonzero(success)[:EPISODES]  # only successful episodes, in batch order
  assert len(kept) == EPISODES, "close_box's expert should succeed in 3 of these 4 episodes"
  assert result["stats"][TASK]["attempts"] == BATCH
  assert result["stats"][TASK]["successes"] == int(success.sum())

  # tfds stores examples in an order of its own (hashed keys): pair them up by their actions.
  matched = [int(kept[np.argmin([np.abs(actions[b, 0] - ep["steps/action"][0]).max()
                                  for b in kept])]) for ep in episodes]
  assert sorted(matched) == sorted(kept.tolist())
  for ep, b in zip(episodes, matched):
    length = int((~done_before[b]).sum())
    n = len(ep["steps/action"])
    assert n == length > 1
    obs_shapes = {"image": (n, 16, 16, 3), "depth": (n, 16, 16), "point_cloud": (n, 32, 3),
                  "state": (n, 7), "joint_pos": (n, 9)}
    for key, shape in obs_shapes.items():
      assert ep[f"steps/observation/{key}"].shape == shape, key
    assert ep["steps/observation/image"].dtype == np.uint8
    assert ep["steps/observation/image"].max() > ep["steps/observation/image"].min()
    np.testing.assert_allclose(ep["steps/action"], actions[b, :n], atol=1e-4)
    np.testing.assert_allclose(ep["steps/observation/state"], states[b, :n], atol=1e-4)
    assert ep["steps/plan"] == [env.task.plan[p] for p in phases[b, :n]]
    assert len(set(ep["steps/language_instruction"])) == 1
    assert ep["steps/language_instruction"][0] in env.task.instructions
    np.testing.assert_array_equal(ep["steps/is_first"], np.arange(n) == 0)
    np.testing.assert_array_equal(ep["steps/is_last"], np.arange(n) == n - 1)
    np.testing.assert_array_equal(ep["steps/is_terminal"], np.arange(n) == n - 1)
    np.testing.assert_array_equal(ep["steps/reward"], (np.arange(n) == n - 1).astype(np.float32))
    np.testing.assert_array_equal(ep["steps/discount"], 1.0)
    assert ep["episode_metadata/task"] == TASK
    np.testing.assert_allclose(ep["episode_metadata/intrinsics"], env.cameras[0].intrinsics)
    ext = ep["episode_metadata/extrinsics"]
    np.testing.assert_allclose(ext[:3, :3] @ ext[:3, :3].T, np.eye(3), atol=1e-5)  # a rotation
    # The point cloud is in the world frame: points on or above the table (z = 0), near the robot.
    cloud = ep["steps/observation/point_cloud"]
    assert cloud[..., 2].min() > -0.02 and np.abs(cloud[..., :2]).max() < 2.0
  assert not os.path.exists(collect_lib.staging_dir(str(out)))  # shards removed once written


@pytest.mark.slow
def test_interrupted_run_is_incomplete_then_resumes_to_the_same_data(collected, tmp_path,
                                                                    monkeypatch):
  reference = _read(collected[0])[1]
  episodes = BATCH + 2  # needs a second batch
  real_write = collect_lib.write_shard
  calls = []

  def write_then_stop(path, shard):
    calls.append(path)
    if len(calls) == 2:
      raise KeyboardInterrupt("stopped mid-run")
    real_write(path, shard)

  monkeypatch.setattr(collect_lib, "write_shard", write_then_stop)
  with pytest.raises(KeyboardInterrupt):
    collect_lib.collect(TASK, episodes, str(tmp_path), settings=SETTINGS, progress=False,
                        log=lambda *_: None)
  assert rlds.find_version_dir(tmp_path, collect_lib.DATASET) is None  # does not read as done
  with pytest.raises(FileNotFoundError):
    rlds.RldsSource(collect_lib.DATASET, tmp_path)
  stage = collect_lib.staging_dir(str(tmp_path))
  assert sorted(os.listdir(os.path.join(stage, TASK))) == ["00000.npz"]  # no half shard

  calls.clear()
  result = collect_lib.collect(TASK, episodes, str(tmp_path), settings=SETTINGS, progress=False,
                               log=lambda *_: None)
  assert [os.path.basename(p) for p in calls] == ["00001.npz"]  # batch 0 was not run again
  source, resumed = _read(tmp_path)
  assert source.num_episodes == episodes and result["stats"][TASK]["attempts"] == 2 * BATCH
  # Batch k always uses the same keys: the uninterrupted run's episodes (batch 0's first three)
  # are among these, bit for bit (in tfds's order of its own, so found by their actions).
  for b in reference:
    same = [a for a in resumed if a["steps/action"].shape == b["steps/action"].shape
            and np.array_equal(a["steps/action"], b["steps/action"])]
    assert len(same) == 1
    np.testing.assert_array_equal(same[0]["steps/observation/image"],
                                  b["steps/observation/image"])
    np.testing.assert_array_equal(same[0]["steps/observation/point_cloud"],
                                  b["steps/observation/point_cloud"])

  # A finished dataset is left alone.
  assert collect_lib.collect(TASK, episodes, str(tmp_path), settings=SETTINGS, progress=False,
                             log=lambda *_: None)["stats"] == {}


@pytest.mark.slow
def test_two_workers_write_the_one_worker_dataset(collected, tmp_path, monkeypatch):
  """collect(workers=2) collects two tasks in two threads at once (their first batches meet at a
  barrier that one thread alone never passes) and writes the one-worker run's dataset: the same
  episodes in the same order, array for array."""
  tasks = (TASK, "close_laptop_lid")  # close_box compiled by the fixture: one more env here
  barrier, first, threads = None, set(), set()
  rollout = episodes_lib.rollout

  def paired_rollout(task, *args):
    threads.add(threading.current_thread().name)
    if barrier is not None and task not in first:
      first.add(task)
      barrier.wait(timeout=600)  # both tasks are being collected (the second compiles first)
    return rollout(task, *args)

  monkeypatch.setattr(episodes_lib, "rollout", paired_rollout)
  datasets = {}
  for workers in (1, 2):
    barrier = threading.Barrier(2) if workers == 2 else None
    threads.clear()
    collect_lib.collect(tasks, EPISODES, str(tmp_path / str(workers)), settings=SETTINGS,
                        workers=workers, progress=workers == 2, log=lambda *_: None)
    datasets[workers] = _read(tmp_path / str(workers))[1]
    assert len(threads) == workers
  assert len(datasets[2]) == len(datasets[1]) == len(tasks) * EPISODES
  assert [e["episode_metadata/task"] for e in datasets[2]] == [
      e["episode_metadata/task"] for e in datasets[1]]
  for a, b in zip(datasets[1], datasets[2], strict=True):
    for path in PATHS:
      np.testing.assert_array_equal(np.asarray(a[path]), np.asarray(b[path]), err_msg=path)
  # Traced only in the workers' turns (sim.trace_warm_up): the rollouts' calls traced nothing.
  for task in tasks:
    fns = episodes_lib._batched_env(task, SETTINGS)
    assert (fns.reset.traces, fns.expert.traces) == (1, 1) and fns.step.traces in (1, 2)


def _first_difference(a: str, b: str) -> str:
  for i, (x, y) in enumerate(zip(a.splitlines(), b.splitlines())):
    if x != y:
      return f"line {i}: {x[:300]!r} != {y[:300]!r}"
  return f"lengths {len(a)} != {len(b)}"


@pytest.mark.slow
def test_eval_builds_the_collections_env_programs(collected):
  """eval's env, built from the config as evaluate() builds it, lowers to the collection's step
  program, text for text: JAX's persistent compilation cache, keyed on the program, then hands
  eval.py the env programs that train.py's collection compiled (docs/benchmarks.md,
  "Evaluation", has the cross-process measurement). Both are traced here, one after the other:
  a program's private-function names follow its process's trace history (fisjax.sim.warm_up)."""
  config = fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py"), {
      "sim.image_size": 16, "model.image_size": 16, "sim.num_points": 32,
      "model.pointcloud.num_points": 32, "eval.episodes": BATCH})
  settings = episodes_lib.settings_from_config(config)
  assert settings == SETTINGS  # the collection's batch is eval.episodes
  collected_step = sim.batched(episodes_lib.make_env(TASK, settings)).step
  eval_step = sim.batched(rollout_lib.make_env(TASK, config)).step
  state = episodes_lib._batched(TASK, SETTINGS).reset(episodes_lib.episode_keys(TASK, 0, SETTINGS))
  args = (state, rollout_lib.hold_action(BATCH))
  a = collected_step._fn.lower(*args).as_text()
  b = eval_step._fn.lower(*args).as_text()
  assert "tensor<4x16x16x3xui8>" in a  # the whole program, camera included
  assert a == b, _first_difference(a, b)


@pytest.mark.slow
def test_dart_noise_moves_the_executed_translation_and_keeps_the_expert_labels(collected):
  """With ``action_noise`` and ``action_noise_relative`` each stored action is the clean expert
  action of the state reached, and the executed one is that plus (sigma + r |clean dxyz|) times
  batch k's standard normals (a generator seeded by its reset keys): an independent replay that
  steps exactly that from the same keys meets every stored state. The noise leaves the expert's
  own path, and the collection's compiled programs serve the noisy rollout (no compile)."""
  sigma, relative = 0.01, 0.1
  noisy = dataclasses.replace(SETTINGS, action_noise=sigma, action_noise_relative=relative)
  keys = episodes_lib.episode_keys(TASK, 0, noisy)
  episodes_lib._batched(TASK, SETTINGS)  # compiled by the fixture's collection
  compiles = []

  def on_event(name, secs, **kw):
    if name.endswith("backend_compile_duration"):
      compiles.append(name)
  jax.monitoring.register_event_duration_secs_listener(on_event)
  try:
    out = episodes_lib.rollout(TASK, noisy, keys)
  finally:
    jax.monitoring.unregister_event_duration_listener(on_event)
  assert not compiles, compiles
  steps = out["steps"]
  t_max = steps["action"].shape[1]

  reset, step, expert = sim_cache.batched(TASK)
  noise = np.random.default_rng(np.asarray(keys).ravel().tolist())
  state = reset(keys)
  for t in range(t_max):
    action, _ = expert(state)
    valid = steps["valid"][:, t]
    np.testing.assert_allclose(steps["obs"]["state"][valid, t],
                               np.asarray(state.obs["state"])[valid], atol=1e-4)
    np.testing.assert_allclose(steps["action"][valid, t], np.asarray(action)[valid], atol=1e-4)
    executed = np.array(action, np.float64)
    std = [sigma + relative * float(np.sqrt(np.sum(executed[b, :3] ** 2))) for b in range(BATCH)]
    executed[:, :3] += np.asarray(std)[:, None] * noise.standard_normal((BATCH, 3))
    state = step(state, executed.astype(np.float32))

  clean_states = _replay(keys, t_max)[0]
  moved = np.abs(steps["obs"]["state"][:, 1, :3] - clean_states[:, 1, :3]).max()
  assert moved > 0.005, moved  # >= 1 cm of noise per axis moved the first keyframe reached
  with pytest.raises(ValueError, match="action_noise"):
    episodes_lib.Settings(action_noise=-0.01)
  with pytest.raises(ValueError, match="action_noise_relative"):
    episodes_lib.Settings(action_noise_relative=float("nan"))


def test_dagger_driver_acts_first_and_the_expert_labels_every_state(collected):
  """With a driver (DAgger), the driver's action is executed for each episode's first
  ``lead_decisions`` decisions and the expert's afterwards, and every stored action is the
  expert's for the state reached: an independent replay that executes exactly that from the same
  keys meets every stored state. The episodes start from states of their own, and the
  collection's compiled programs serve the rollout."""
  push = np.array([0.03, -0.02, 0.01, 0.0, 0.0, 0.1, 1.0], np.float32)  # a "policy" that misses
  driven = dataclasses.replace(SETTINGS, driver="a constant push")
  keys = episodes_lib.episode_keys(TASK, 0, driven)
  assert not np.array_equal(np.asarray(keys), np.asarray(episodes_lib.episode_keys(TASK, 0,
                                                                                  SETTINGS)))
  env = episodes_lib.make_env(TASK, SETTINGS)
  lead = episodes_lib.lead_decisions(env, keys)
  assert lead.shape == (BATCH,) and lead.min() >= 1 and lead.max() <= env.task.num_waypoints
  np.testing.assert_array_equal(lead, episodes_lib.lead_decisions(env, keys))  # keys fix it
  episodes_lib._batched(TASK, SETTINGS)  # compiled by the fixture's collection
  compiles, calls = [], []

  def on_event(name, secs, **kw):
    if name.endswith("backend_compile_duration"):
      compiles.append(name)

  def act(state):
    calls.append(int(np.asarray(state.info["step"]).max()))
    return np.tile(push, (BATCH, 1))

  jax.monitoring.register_event_duration_secs_listener(on_event)
  try:
    out = episodes_lib.rollout(TASK, driven, keys, act)
  finally:
    jax.monitoring.unregister_event_duration_listener(on_event)
  assert not compiles, compiles
  assert len(calls) == lead.max()  # asked only while some episode is led by it
  steps = out["steps"]
  reset, step, expert = sim_cache.batched(TASK)
  state = reset(keys)
  for t in range(steps["action"].shape[1]):
    action, _ = expert(state)
    valid = steps["valid"][:, t]
    np.testing.assert_allclose(steps["obs"]["state"][valid, t],
                               np.asarray(state.obs["state"])[valid], atol=1e-4)
    np.testing.assert_allclose(steps["action"][valid, t], np.asarray(action)[valid], atol=1e-4)
    executed = np.where((t < lead)[:, None], push, np.asarray(action))
    state = step(state, executed.astype(np.float32))
  np.testing.assert_array_equal(out["success"], np.asarray(state.metrics["success"]) > 0)


def test_dagger_collection_counts_rollouts_and_records_its_driver(collected, tmp_path):
  """``collect(driver=...)``: ``episodes`` rollouts per task, the successful ones written (with
  the expert as the driver every one succeeds that the expert's would), the driver recorded in
  the metadata; a resume with another driver is refused."""
  fns = episodes_lib._batched(TASK, SETTINGS)
  driver = episodes_lib.Driver("the expert", lambda task, env: lambda s: fns.expert(s)[0])
  result = collect_lib.collect(TASK, BATCH, str(tmp_path), settings=SETTINGS, driver=driver,
                               name="fisjax_sim_dagger", progress=False, log=lambda *_: None)
  stats = result["stats"][TASK]
  assert stats["attempts"] == BATCH and stats["kept"] == stats["successes"] >= 1
  source, episodes = _read(tmp_path, "fisjax_sim_dagger")
  assert source.num_episodes == stats["kept"]
  meta = source.builder.info.metadata
  assert meta["settings"]["driver"] == "the expert" and meta["rollouts_per_task"] == BATCH
  assert meta["episodes"] == {TASK: stats["kept"]} and "episodes_per_task" not in meta
  clean = _read(collected[0])[1]  # the clean collection's first actions: other initial states
  assert not any(np.array_equal(a["steps/action"][0], b["steps/action"][0])
                 for a in episodes for b in clean)

  # train.py (configs/tiny.py:dagger) checks the round's settings as the demonstrations'; a
  # missing round is an error that names the command making it (never collected silently).
  from fisjax.training import trainer
  config = fisjax.load_config("tiny:dagger", {
      "sim.image_size": 16, "model.image_size": 16, "sim.num_points": 32,
      "model.pointcloud.num_points": 32, "eval.episodes": BATCH, "sim.tasks": TASK,
      "data.episodes_per_task": EPISODES})
  config.data.datasets[0].data_dir = str(collected[0])
  config.data.datasets[1].data_dir = str(tmp_path)
  sim_dataset.ensure_sim_dataset(config, log=lambda *_: None)
  config.sim.image_size = 32
  with pytest.raises(trainer.UnavailableError, match="'fisjax_sim'.*sim.image_size: dataset 16"):
    sim_dataset.ensure_sim_dataset(config, log=lambda *_: None)
  config.data.datasets = config.data.datasets[1:]  # the round alone: its own check
  with pytest.raises(trainer.UnavailableError, match="'fisjax_sim_dagger'.*sim.image_size"):
    sim_dataset.ensure_sim_dataset(config, log=lambda *_: None)
  config.data.datasets[0].data_dir = str(tmp_path / "elsewhere")
  with pytest.raises(trainer.UnavailableError, match="python -m fisjax.datagen.dagger"):
    sim_dataset.ensure_sim_dataset(config, log=lambda *_: None)

  other = episodes_lib.Driver("another policy", driver.act_for)
  stage = collect_lib.staging_dir(str(tmp_path / "resume"))
  os.makedirs(stage)
  with open(os.path.join(stage, "settings.json"), "w") as f:
    json.dump(dataclasses.asdict(dataclasses.replace(SETTINGS, driver="the expert")), f)
  with pytest.raises(ValueError, match=r"'driver': \('the expert', 'another policy'\)"):
    collect_lib.collect(TASK, BATCH, str(tmp_path / "resume"), settings=SETTINGS,
                        driver=other, progress=False, log=lambda *_: None)


def test_successful_episodes_keeps_successes_and_their_valid_prefix():
  horizon = 5
  valid = np.arange(horizon) < np.array([3, 5, 2])[:, None]
  out = {"steps": {"obs": {"state": np.arange(3 * horizon * 2, dtype=np.float32).reshape(3, 5, 2)},
                   "action": np.arange(3 * horizon, dtype=np.float32).reshape(3, 5, 1),
                   "valid": valid},
         "success": np.array([True, False, True]), "instruction": np.array([2, 0, 1]),
         "extrinsics": np.stack([np.eye(4) * i for i in range(3)])}
  got = episodes_lib.successful_episodes(out)
  np.testing.assert_array_equal(got["lengths"], [3, 2])
  np.testing.assert_array_equal(got["steps/action"][:, 0], [0, 1, 2, 10, 11])
  state = out["steps"]["obs"]["state"]
  np.testing.assert_array_equal(got["steps/obs/state"], state[[0, 0, 0, 2, 2], [0, 1, 2, 0, 1]])
  np.testing.assert_array_equal(got["instruction"], [2, 1])
  np.testing.assert_array_equal(got["extrinsics"][1], np.eye(4) * 2)
  assert (int(got["attempts"]), int(got["successes"])) == (3, 2)
  out["steps"]["valid"] = valid[:, ::-1]  # not a prefix: the env did not freeze
  with pytest.raises(AssertionError, match="prefix"):
    episodes_lib.successful_episodes(out)


def test_resume_with_other_settings_is_an_error(tmp_path):
  stage = collect_lib.staging_dir(str(tmp_path))
  os.makedirs(stage)
  other = episodes_lib.Settings(batch=8, image_size=16, num_points=32)
  with open(os.path.join(stage, "settings.json"), "w") as f:
    json.dump(collect_lib.dataclasses.asdict(other), f)
  with pytest.raises(ValueError, match=r"other settings.*'batch': \(8, 4\)"):
    collect_lib.collect(TASK, 2, str(tmp_path), settings=SETTINGS, progress=False,
                        log=lambda *_: None)


def test_task_selection_and_bad_arguments(monkeypatch):
  monkeypatch.setattr(tasks_lib, "_IMPLEMENTED", {"close_box": tasks_lib._IMPLEMENTED["close_box"]})
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    assert episodes_lib.resolve_tasks("all") == ("close_box",)
  assert any("phone_on_base" in str(w.message) and "not implemented" in str(w.message)
             for w in caught)
  with pytest.raises(NotImplementedError, match="phone_on_base"):
    episodes_lib.resolve_tasks("close_box,phone_on_base")
  with pytest.raises(ValueError, match="unknown task 'open_box'"):
    episodes_lib.resolve_tasks(["open_box"])
  with pytest.raises(ValueError, match="batch must be an integer >= 1, got 0"):
    episodes_lib.Settings(batch=0)
  with pytest.raises(ValueError, match="mode must be one of"):
    episodes_lib.Settings(mode="fast")
  for bad in (("wrist",), ("front", "top"), ("front", "wrist", "wrist"), ()):
    with pytest.raises(ValueError, match=r"cameras \(config.model.cameras\) must start with "
                                         r"'front'"):
      episodes_lib.Settings(cameras=bad)
  two = episodes_lib.Settings(cameras=["front", "wrist"])  # a JSON list: stored as a tuple
  assert two.cameras == ("front", "wrist") and hash(two)
  assert episodes_lib.obs_keys(two.cameras) == ("image", "image_wrist", "depth", "point_cloud",
                                                "state", "joint_pos")
  config = fisjax.load_config("tiny", {"model.cameras": ("front", "wrist")})
  assert episodes_lib.settings_from_config(config).cameras == ("front", "wrist")
  with pytest.raises(ValueError, match="episodes must be an integer >= 1, got 0"):
    collect_lib.collect(TASK, 0, "unused", progress=False)


def _collection_config():
  """configs/tiny.py matching the ``collected`` fixture's collection settings."""
  return fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py"), {
      "sim.image_size": 16, "model.image_size": 16, "sim.num_points": 32,
      "model.pointcloud.num_points": 32, "eval.episodes": BATCH, "sim.tasks": TASK,
      "data.episodes_per_task": EPISODES})


def test_train_refuses_a_dataset_collected_with_other_settings(collected):
  """train.py's ensure_sim_dataset reads the collector's metadata.json: a config that matches the
  collection passes; each changed collection setting (which would not rebuild the dataset) is
  an error naming the config key, both values and the train.py flag that matches the dataset."""
  from fisjax.training import trainer
  config = _collection_config()
  ds = config.data.datasets[0]
  ds.data_dir = str(collected[0])
  assert sim_dataset.sim_dataset_mismatches(config, ds) == {}
  sim_dataset.ensure_sim_dataset(config, log=lambda *_: None)  # present and matching: nothing to do
  config.seed = 7  # chooses other episodes, not another kind: not compared
  assert sim_dataset.sim_dataset_mismatches(config, ds) == {}

  changed = {"data.collect_action_noise": 0.01, "data.collect_action_noise_relative": 0.2,
             "sim.image_size": 32, "sim.domain.colours": True,
             "data.episodes_per_task": 50, "sim.tasks": "close_box,phone_on_base",
             "model.cameras": ("front", "wrist")}
  fisjax.config.apply_overrides(config, changed)
  diff = sim_dataset.sim_dataset_mismatches(config, ds)
  assert diff == {"data.collect_action_noise": (0.0, 0.01),
                  "data.collect_action_noise_relative": (0.0, 0.2), "sim.image_size": (16, 32),
                  "sim.domain.colours": (False, True), "data.episodes_per_task": (EPISODES, 50),
                  "sim.tasks": ([TASK], ["close_box", "phone_on_base"]),
                  "model.cameras": (["front"], ["front", "wrist"])}
  with pytest.raises(trainer.UnavailableError) as e:
    sim_dataset.ensure_sim_dataset(config, log=lambda *_: None)
  msg = str(e.value)
  assert "sim.image_size: dataset 16, config 32" in msg
  for flag in ("data.collect_action_noise=0.0", "data.collect_action_noise_relative=0.0",
               "sim.image_size=16", "sim.domain.colours=False",
               f"data.episodes_per_task={EPISODES}", f"sim.tasks={TASK}",
               "model.cameras=\"['front']\""):  # quoted: bash would glob or reject brackets
    assert f"--config.{flag}" in msg
  # The flags, split as a shell splits them and parsed by train.py's own parser (ml_collections'
  # config_flags), give the dataset's values.
  from absl import flags as absl_flags
  from ml_collections import config_flags
  given = shlex.split(msg.split("matching the config (train.py ")[1].removesuffix(")."))
  config_path = os.path.join(ROOT, "configs", "tiny.py")
  argv = ["train.py", f"--config={config_path}", *given]
  values = absl_flags.FlagValues()  # the override flags are defined from the argv they parse
  config_flags.DEFINE_config_file("config", config_path, flag_values=values, sys_argv=argv)
  values(argv)
  for key, (have, _) in diff.items():
    node = values.config
    for part in key.split("."):
      node = node[part]
    assert (node.split(",") if key == "sim.tasks" else list(node) if key == "model.cameras"
            else node) == have, key


def test_a_dataset_with_more_cameras_serves_a_model_reading_fewer(collected, tmp_path):
  """A dataset collected with the front and wrist cameras trains a front-only model (the same
  episodes, one view fewer); a model reading a camera the dataset lacks is refused. (A model's
  cameras start with the front one, whose cloud the dataset holds: Settings checks that.)"""
  import shutil
  src = rlds.find_version_dir(str(collected[0]), "fisjax_sim", None)
  dst = tmp_path / "fisjax_sim" / os.path.basename(src)
  shutil.copytree(src, dst)
  meta_path = dst / "metadata.json"
  meta = json.loads(meta_path.read_text())
  meta["settings"]["cameras"] = ["front", "wrist"]
  meta_path.write_text(json.dumps(meta))
  config = _collection_config()
  ds = config.data.datasets[0]
  ds.data_dir = str(tmp_path)
  for cameras in (("front",), ("front", "wrist")):
    config.model.cameras = cameras
    assert sim_dataset.sim_dataset_mismatches(config, ds) == {}, cameras
  ds.data_dir = str(collected[0])  # front only: a model that also reads the wrist is refused
  assert sim_dataset.sim_dataset_mismatches(config, ds) == {
      "model.cameras": (["front"], ["front", "wrist"])}


def test_dagger_cli_loads_the_run_and_rejects_bad_arguments(trained_run, tmp_path, capsys):
  """``python -m fisjax.datagen.dagger``'s path up to the first env: the run's policy loads and
  becomes a driver named by its checkpoint; a bad task is an error naming the valid ones, and a
  rollout count below 1 is refused by the parser (the rollouts: the driver tests above)."""
  from fisjax.datagen import dagger

  with pytest.raises(ValueError, match=r"unknown task 'closebox'"):
    dagger.main(["--workdir", trained_run["workdir"], "--tasks", "closebox",
                 "--data-dir", str(tmp_path)])
  with pytest.raises(SystemExit):
    dagger.main(["--workdir", trained_run["workdir"], "--rollouts", "0"])
  assert "--rollouts must be >= 1, got 0" in capsys.readouterr().err
  policy = fisjax.load_policy(trained_run["workdir"])
  driver = dagger.policy_driver(policy)
  assert driver.name == f"policy step {policy.step} of {policy.path}"
