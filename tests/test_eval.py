"""Evaluation: success counting against hand-made predicates and the sim's own, and the
summary's statistics.

eval.py end to end (train.py then eval.py on close_box) is not a test: its MJX env and policy
compiles take 5-10 minutes on the 2 shared cores; docs/benchmarks.md ("Evaluation smoke run")
has the commands and a run's output."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fisjax.eval import report, rollout


@flax.struct.dataclass
class _State:
  obs: dict
  reward: jax.Array
  done: jax.Array
  metrics: dict
  info: dict


class _ScriptedEnv:
  """An env whose success predicate is a hand-made table: episode ``b`` of reset number ``r``
  satisfies it after decision ``t`` iff ``table[r][b, t]``. It freezes done episodes as
  ``fisjax.sim.Env`` does (docs/design.md), so the predicate may turn false again after a
  success without the episode noticing."""

  class task:
    name = "scripted"
    instructions = ("do it",)

  cameras = ()
  camera_names = ()

  def __init__(self, tables, horizon):
    self.tables, self.horizon, self.resets = tables, horizon, 0

  def reset(self, keys):
    b = keys.shape[0]
    self.table = jnp.asarray(self.tables[self.resets])
    self.resets += 1
    zero = jnp.zeros((b,), jnp.float32)
    return _State(obs={"state": jnp.zeros((b, 7))}, reward=zero, done=zero,
                  metrics={"success": zero},
                  info={"step": jnp.zeros((b,), jnp.int32),
                        "instruction": jnp.zeros((b,), jnp.int32)})

  def step(self, state, action):
    assert action.shape == (state.done.shape[0], 7)
    step = state.info["step"] + 1
    success = self.table[jnp.arange(step.shape[0]), step - 1]
    done = success | (step >= self.horizon)
    new = _State(obs=state.obs, reward=success.astype(jnp.float32),
                 done=done.astype(jnp.float32), metrics={"success": success.astype(jnp.float32)},
                 info=dict(state.info, step=step))
    frozen = state.done > 0
    return jax.tree.map(
        lambda old, cur: jnp.where(frozen.reshape((-1,) + (1,) * (cur.ndim - 1)), old, cur),
        state, new)


def test_success_counting_on_hand_made_trajectories():
  horizon, episodes, seeds = 6, 5, 3
  rng = np.random.default_rng(0)
  tables = [rng.random((episodes, horizon)) < 0.15 for _ in range(seeds)]
  tables[0][0] = False  # never succeeds: done at the horizon, a failure
  tables[0][1] = [0, 0, 1, 0, 0, 0]  # succeeds at decision 3, then the predicate turns false
  tables[0][2] = [0, 0, 0, 0, 0, 1]  # succeeds at the very last decision
  env = _ScriptedEnv(tables, horizon)
  controller = rollout.ScriptedController(lambda env, state: jnp.zeros((episodes, 7)))
  result = rollout.rollout_task(env, controller, episodes=episodes, seeds=seeds,
                                reset=env.reset, step=env.step)
  # The reference: an episode succeeded iff the predicate held at some decision < horizon;
  # it lasted until the first such decision, else the horizon.
  hit = np.stack([t.any(axis=1) for t in tables])
  first = np.stack([np.where(t.any(axis=1), t.argmax(axis=1) + 1, horizon) for t in tables])
  np.testing.assert_array_equal(result.success, hit)
  np.testing.assert_array_equal(result.length, first)
  assert result.success[0, :3].tolist() == [False, True, True]
  # Each seed steps until its last episode is done; the task's first step counts as compiling.
  assert result.env_calls == first.max(axis=1).sum() - 1 == len(result.env_step_times)
  np.testing.assert_allclose(sum(result.env_step_times), result.env_time)

  # The summary's statistics, by hand, for this task and a second, all-failing one.
  none = rollout.TaskResult(task="other", success=np.zeros((seeds, episodes), bool),
                            length=np.full((seeds, episodes), horizon))
  summary = report.summarize([result, none], batch=episodes)
  per_seed = hit.mean(axis=1)
  task = summary["tasks"]["scripted"]
  assert task["successes"] == int(hit.sum()) and task["episodes"] == seeds * episodes
  assert task["env_steps"] == result.env_calls == len(task["env_step_s"])
  np.testing.assert_allclose(task["success_rate"], hit.mean())
  np.testing.assert_allclose(task["std_over_seeds"], per_seed.std())
  np.testing.assert_allclose(summary["per_seed_mean"], per_seed / 2)
  np.testing.assert_allclose(summary["mean_success"], hit.mean() / 2)
  np.testing.assert_allclose(summary["std_over_seeds"], (per_seed / 2).std())
  assert report.final_line(summary).startswith("mean success: ")


def test_two_workers_roll_out_two_tasks_at_once_with_the_serial_results(monkeypatch):
  """evaluate(workers=2) runs two tasks' rollouts in two threads at once (a barrier each seed
  that only two concurrent tasks pass) and gives every episode the success and length of the
  one-worker evaluation and of the hand-made tables, task by task in the requested order."""
  import os
  import threading

  import fisjax
  from fisjax.eval import evaluate_lib

  tasks, horizon, episodes, seeds = ("close_box", "close_laptop_lid"), 4, 3, 2
  rng = np.random.default_rng(1)
  tables = {t: [rng.random((episodes, horizon)) < 0.3 for _ in range(seeds)] for t in tasks}

  def prepare(task, config, batch):
    env = _ScriptedEnv(tables[task], horizon)
    env.task = type("task", (), {"name": task, "instructions": ("do it",)})
    return {"env": env, "reset": env.reset, "step": env.step, "compile_s": 0.0}

  class Paired(rollout.ScriptedController):
    def __init__(self, barrier):
      super().__init__(lambda env, state: jnp.zeros((episodes, 7)))
      self.barrier = barrier

    def init(self, env, state, prompt, rng):
      if self.barrier is not None:
        self.barrier.wait(timeout=60)  # both tasks' rollouts are running
      return super().init(env, state, prompt, rng)

  monkeypatch.setattr(evaluate_lib, "_prepare_env", prepare)
  results, rollout_task = [], rollout.rollout_task
  monkeypatch.setattr(rollout, "rollout_task",
                      lambda *a, **k: (results.append(r := rollout_task(*a, **k)), r)[1])
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  config = fisjax.load_config(os.path.join(root, "configs", "tiny.py"))
  summaries, per_episode = {}, {}
  for workers, barrier in ((1, None), (2, threading.Barrier(2))):
    results.clear()
    summaries[workers] = evaluate_lib.evaluate(
        None, config, episodes=episodes, seeds=seeds, tasks=",".join(tasks), workers=workers,
        progress=workers == 2, controller=Paired(barrier), log=lambda *_: None)
    per_episode[workers] = {r.task: r for r in results}
  assert summaries[2]["workers"] == 2 and summaries[1]["workers"] == 1
  for task in tasks:
    hit = np.stack([t.any(axis=1) for t in tables[task]])
    first = np.stack([np.where(t.any(axis=1), t.argmax(axis=1) + 1, horizon)
                      for t in tables[task]])
    for workers in (1, 2):
      np.testing.assert_array_equal(per_episode[workers][task].success, hit)
      np.testing.assert_array_equal(per_episode[workers][task].length, first)
      assert summaries[workers]["tasks"][task]["per_seed"] == hit.mean(axis=1).tolist()
  assert list(summaries[2]["tasks"]) == list(tasks)


def test_a_tasks_episodes_do_not_depend_on_the_tasks_beside_it():
  """The resets of a task come from its name: ``eval.py --tasks close_fridge`` gives close_fridge
  the episodes it gets in ``--tasks all``, where it is the fifth task (the key of seed ``s`` is
  ``fold_in(fold_in(PRNGKey(seed), s), 4)``, as eval runs have drawn them since the start)."""
  episodes, seeds = 3, 2
  env = _ScriptedEnv([np.ones((episodes, 2), bool)] * seeds, horizon=2)
  env.task = type("task", (), {"name": "close_fridge", "instructions": ("do it",)})
  seen = []
  reset = env.reset
  env.reset = lambda keys: (seen.append(np.asarray(keys)), reset(keys))[1]
  controller = rollout.ScriptedController(lambda env, state: jnp.zeros((episodes, 7)))
  rollout.rollout_task(env, controller, episodes=episodes, seeds=seeds, seed=7,
                       reset=env.reset, step=env.step)
  for s in range(seeds):
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(7), s), 4)
    np.testing.assert_array_equal(seen[s], jax.random.split(jax.random.split(key)[0], episodes))
  np.testing.assert_array_equal(seen[0], rollout.reset_keys(7, 0, "close_fridge", episodes))
  assert not np.array_equal(seen[0], rollout.reset_keys(7, 0, "close_box", episodes))


@pytest.mark.slow
def test_success_counting_matches_the_sim_predicate():
  """close_box with hand-made action sequences: the expert's (succeeds), "hold still" (fails)
  and the expert's first decisions then hold (fails). The rollout's count equals the task's
  own ``success(data)`` predicate evaluated on states we step ourselves."""
  import sim_cache

  env = sim_cache.env("close_box")
  reset, step, expert = sim_cache.batched("close_box")
  episodes = 4

  def hand_made(env, state):
    good, _ = expert(state)
    hold = rollout.hold_action(episodes)
    t = state.info["step"][:, None]
    return jnp.where(jnp.array([[1], [1], [0], [0]]) | (t < 2), good, hold)

  controller = rollout.ScriptedController(hand_made)
  result = rollout.rollout_task(env, controller, episodes=episodes, seeds=1, seed=3,
                                reset=reset, step=step)
  # The reference: the same resets and actions, the task's predicate on every new state.
  key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(3), 0), 0)
  state = reset(jax.random.split(jax.random.split(key)[0], episodes))
  succeeded = np.zeros(episodes, bool)
  for _ in range(env.horizon):
    alive = np.asarray(state.done) == 0
    state = step(state, hand_made(env, state))
    predicate = np.asarray(jax.vmap(env.task.success)(state.data))
    succeeded |= alive & predicate
  np.testing.assert_array_equal(result.success[0], succeeded)
  assert succeeded.tolist() == [True, True, False, False]


def test_action_gap_against_hand_computed_errors():
  """Two episodes, the second with one valid decision: errors over the three valid ones."""
  from fisjax.eval import imitation

  expert = np.zeros((2, 2, 7))
  expert[..., 0] = 0.1  # every expert decision moves 100 mm along x
  expert[..., 6] = 1.0
  policy = expert.copy()
  policy[0, 0, :3] += [0.003, 0.004, 0.0]  # 5 mm off: on target
  policy[0, 1, :3] += [0.0, 0.0, -0.02]  # 20 mm off
  policy[1, 0, 3:6] += [0.0, 0.0, np.pi / 6]  # 30 degrees off in yaw
  policy[1, 0, 6] = 0.2  # gripper closed where the expert keeps it open
  policy[1, 1] = 99.0  # invalid: must not count
  valid = np.array([[True, True], [True, False]])
  gap = imitation.action_gap("t", "train", policy, expert, valid)
  assert gap.decisions == 3
  np.testing.assert_allclose(gap.translation_mm, (5 + 20 + 0) / 3)
  np.testing.assert_allclose(gap.on_target, 2 / 3)
  np.testing.assert_allclose(gap.rotation_deg, 30 / 3)
  np.testing.assert_allclose(gap.gripper, 2 / 3)
  np.testing.assert_allclose(gap.expert_mm, 100.0)
  # Per decision: t=0 over both episodes (5 mm, 0 mm), t=1 over the first only (20 mm).
  np.testing.assert_allclose(gap.by_decision_mm, [2.5, 20.0])
  other = imitation.action_gap("t", "unseen", expert, expert, np.array([[True, False]] * 2))
  assert other.by_decision_mm == (0.0,)  # a decision no episode reached is left out
  text = imitation.decision_table([gap, other])
  assert "| t=0 | t=1 |" in text and "| t | 2.5 / 0.0 | 20.0 / - |" in text
  with pytest.raises(ValueError, match=r"\[B, T, 7\]"):
    imitation.action_gap("t", "train", policy[..., :6], expert[..., :6], valid)
  with pytest.raises(ValueError, match="no valid decision"):
    imitation.action_gap("t", "train", policy, expert, np.zeros_like(valid))


@pytest.mark.slow
def test_paired_rollout_follows_its_driver_and_compares_each_decision():
  """close_box's expert drives; a 'policy' answering the expert's action shifted by 5 mm and
  0.1 rad is 5 mm / 5.73 degrees off at every decision, over exactly the decisions a plain
  expert rollout takes before it is done. With the policy driving, the states are the shifted
  actions' and the expert is asked at each of them."""
  import types

  import sim_cache

  from fisjax.eval import imitation

  env = sim_cache.env("close_box")
  reset, step, expert = sim_cache.batched("close_box")
  fns = types.SimpleNamespace(env=env, reset=reset, step=step, expert=expert)
  offset = jnp.array([0.003, -0.004, 0.0, 0.0, 0.1, 0.0, 0.0])
  keys = jax.random.split(jax.random.key(0), 4)  # tests/test_sim_env.py's batch
  policy, experts, valid = imitation.paired_rollout(fns, lambda s: expert(s)[0] + offset, keys)
  # The reference: the expert alone, counting the decisions taken while not done.
  state, taken, moves = reset(keys), np.zeros(4, int), []
  for _ in range(env.horizon):
    action, _ = expert(state)
    alive = np.asarray(state.done) == 0
    taken += alive
    moves.extend(np.linalg.norm(np.asarray(action)[alive, :3], axis=-1))
    state = step(state, action)
  np.testing.assert_array_equal(valid.sum(axis=1), taken)
  assert np.all(np.asarray(state.metrics["success"]) == 1)
  gap = imitation.action_gap("close_box", "train", policy, experts, valid)
  assert gap.decisions == taken.sum()
  np.testing.assert_allclose(gap.translation_mm, 5.0, rtol=1e-4)
  np.testing.assert_allclose(gap.rotation_deg, np.degrees(0.1), rtol=1e-4)
  assert gap.on_target == 1.0 and gap.gripper == 1.0
  np.testing.assert_allclose(gap.expert_mm, 1e3 * np.mean(moves), rtol=1e-5)

  # The policy drives: the states are those of stepping expert + offset, and at each one the
  # expert is asked again (it re-plans from where the policy went).
  offset = jnp.array([0.02, -0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
  policy, experts, valid = imitation.paired_rollout(fns, lambda s: expert(s)[0] + offset, keys,
                                                    drive="policy")
  state, asked = reset(keys), []
  for _ in range(policy.shape[1]):
    action, _ = expert(state)
    asked.append(np.asarray(action))
    state = step(state, action + offset)
  np.testing.assert_allclose(experts, np.stack(asked, axis=1), atol=1e-5)
  np.testing.assert_allclose(policy - experts, np.broadcast_to(offset, policy.shape), atol=1e-5)
  with pytest.raises(ValueError, match="drive must be one of"):
    imitation.paired_rollout(fns, lambda s: expert(s)[0], keys, drive="both")


def test_imitation_cli_loads_the_run_and_rejects_an_unknown_task(trained_run):
  """The CLI's path up to the first env: the run's policy and config load, and a bad task name
  is an error naming the valid ones (the rollouts themselves: the teacher-forcing test above)."""
  from fisjax.eval import imitation

  with pytest.raises(ValueError, match=r"unknown \['closebox'\]; valid tasks: close_box"):
    imitation.main(["--workdir", trained_run["workdir"], "--tasks", "closebox"])


def test_imitation_train_split_uses_the_datasets_collection_seed(tmp_path):
  """A run trained with config.seed=2 on data collected with seed 0 and batch 20: the train
  split's reset keys are the collection's (from its metadata.json), not the run's seed; with no
  metadata found, the config's settings, and a line saying so."""
  import json
  import os

  import fisjax
  from fisjax.eval import imitation
  from fisjax.sim import episodes as episodes_lib

  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  config = fisjax.load_config(os.path.join(root, "configs", "tiny.py"), {"seed": 2})
  name = config.data.datasets[0].name
  version = tmp_path / name / "1.0.0"
  version.mkdir(parents=True)
  (version / "dataset_info.json").write_text("{}")
  (version / "metadata.json").write_text(json.dumps({"settings": {"seed": 0, "batch": 20}}))
  lines = []
  got = imitation.train_split_settings(config, str(tmp_path), log=lines.append)
  own = episodes_lib.settings_from_config(config)
  assert (got.seed, got.batch, own.seed) == (0, 20, 2) and not lines
  keys = episodes_lib.episode_keys("close_box", 0, got)
  assert keys.shape[0] == 20
  assert not np.array_equal(keys, episodes_lib.episode_keys("close_box", 0, own)[:20])
  assert imitation.train_split_settings(config, str(tmp_path / "none"), log=lines.append) == own
  assert len(lines) == 1 and "config.seed=2" in lines[0] and "--data-dir" in lines[0]
  # A train split larger than the collection's batch would come back short: refused.
  (version / "metadata.json").write_text(json.dumps({"settings": {"seed": 0, "batch": 8}}))
  with pytest.raises(ValueError, match=r"at most the training data's collection batch, 8 .*got 20"):
    imitation.imitation_gaps(None, config, ["close_box"], 20, log=lines.append,
                             data_dir=str(tmp_path))


@pytest.mark.parametrize("tool", ["fisjax.eval.imitation", "fisjax.eval.offline",
                                  "fisjax.datagen.dagger"])
def test_policy_tools_name_a_missing_run_without_a_traceback(tool, tmp_path):
  """A --workdir with no checkpoints: the tool exits with one line naming the folder (as
  eval.py does), not a traceback."""
  import importlib

  missing = tmp_path / "no_run"
  with pytest.raises(SystemExit) as exit_info:
    importlib.import_module(tool).main(["--workdir", str(missing)])
  message = str(exit_info.value.code)
  assert message.startswith(f"{tool.rsplit('.', 1)[1]}: cannot load a policy from {missing}")


def test_a_committed_policy_action_reuses_the_env_programs():
  """A restored policy's actions are committed to a device (orbax places its params); the env
  step must still run the programs compiled for the collection's uncommitted actions, not
  lower and compile new ones (two silent ~40 s compiles per task in eval.py before)."""
  horizon, episodes = 4, 3
  env = _ScriptedEnv([np.zeros((episodes, horizon), bool)] * 3, horizon)  # never succeeds

  def env_step(state, action):  # reads the action (jit drops unused arguments)
    return env.step(state, action).replace(obs={"state": action})

  lowerings = []  # a new program is lowered (then compiled or loaded); no re-trace needed
  jax.monitoring.register_event_duration_secs_listener(
      lambda event, duration, **kw: lowerings.append(event)
      if event == "/jax/core/compile/jaxpr_to_mlir_module_duration" else None)

  def warmed():
    """jit(env_step) after the collection's calls (sim.warm_up): uncommitted actions, then the
    step's output fed back; and a wrapper counting the programs each later call lowers."""
    step, hold = jax.jit(env_step), jnp.zeros((episodes, 7))
    assert not hold.committed
    first = env.reset(jnp.zeros((episodes, 2)))
    step(step(first, hold), hold)
    new = []

    def counted(state, action):
      before = len(lowerings)
      out = step(state, action)
      new.append(len(lowerings) - before)
      return out
    return counted, new, first

  committed = jax.device_put(jnp.ones((episodes, 7)), jax.devices()[0])
  assert committed.committed
  step, new, first = warmed()
  step(first, committed)  # the check can fail: a committed argument is another program
  assert new == [1]
  step, new, _ = warmed()
  controller = rollout.ScriptedController(lambda env, state: committed)
  rollout.rollout_task(env, controller, episodes=episodes, seeds=1, reset=env.reset, step=step)
  assert len(new) == horizon and sum(new) == 0


def test_tolerance_perturbation_statistics_and_errors():
  """The perturbed expert's noise has the requested std per axis (closed form), the withheld
  rotation components are 0, the gripper is untouched; the mean distance matches a float64
  Monte Carlo estimate; bad input is refused with the argument's name."""
  from fisjax.eval import tolerance

  rng = np.random.default_rng(0)
  sample = rng.normal(size=(400_000, 3))
  np.testing.assert_allclose(tolerance.mean_distance_mm(0.01),
                             1000 * 0.01 * np.linalg.norm(sample, axis=1).mean(), rtol=3e-3)

  action = jnp.asarray(rng.normal(size=(20_000, 7)), jnp.float32)
  keep = jnp.array([1, 1, 1, 1, 1, 0, 1], jnp.float32)  # "no_yaw"
  out = np.asarray(tolerance.perturb(action, jax.random.key(1), 0.02, keep))
  delta = out[:, :3] - np.asarray(action[:, :3])
  np.testing.assert_allclose(delta.std(axis=0), 0.02, rtol=0.03)
  np.testing.assert_allclose(delta.mean(axis=0), 0.0, atol=1e-3)
  np.testing.assert_array_equal(out[:, 5], 0.0)
  np.testing.assert_array_equal(out[:, [3, 4, 6]], np.asarray(action[:, [3, 4, 6]]))
  same = tolerance.perturb(action, jax.random.key(1), 0.0, jnp.ones(7))
  np.testing.assert_array_equal(np.asarray(same), np.asarray(action))
  # follow f: f * a + (1 - f) * (the mean over the alive episodes), by hand in float64.
  a64 = np.asarray(action[:6], np.float64)
  alive = np.array([1, 1, 0, 1, 0, 1], bool)
  pulled = np.asarray(tolerance.perturb(action[:6], jax.random.key(2), 0.0, jnp.ones(7), 0.6,
                                        jnp.asarray(alive)))
  np.testing.assert_allclose(pulled[:, :3], 0.6 * a64[:, :3] + 0.4 * a64[alive, :3].mean(axis=0),
                             rtol=0, atol=1e-6)
  np.testing.assert_array_equal(pulled[:, 3:], np.asarray(action[:6, 3:]))

  with pytest.raises(ValueError, match="sigma"):
    tolerance.Perturbation(sigma=-0.01)
  with pytest.raises(ValueError, match="rotation must be one of"):
    tolerance.Perturbation(rotation="no_roll")
  with pytest.raises(ValueError, match="follow must be in"):
    tolerance.Perturbation(follow=1.5)
  with pytest.raises(ValueError, match="--noise"):
    tolerance.parse_noise("0,1cm")
  assert tolerance.parse_noise("0, 0.01") == [0.0, 0.01]
  with pytest.raises(ValueError, match=r"--follow: expected finite values in \[0, 1.0\]"):
    tolerance.parse_floats("0.6,1.5", "--follow", high=1.0, allow_empty=True)
  assert tolerance.parse_floats("", "--follow", high=1.0, allow_empty=True) == []
  assert tolerance.parse_combined("0.02:no_yaw:0.6") == tolerance.Perturbation(0.02, "no_yaw", 0.6)
  with pytest.raises(ValueError, match="--combined.*rotation must be one of"):
    tolerance.parse_combined("0.02:yaw:0.6")
  with pytest.raises(ValueError, match="--combined"):
    tolerance.parse_combined("0.02:no_yaw")
  assert tolerance.Perturbation(0.01, "no_yaw").label == "sigma 1 cm (mean 16 mm), no yaw"


@pytest.mark.slow
def test_tolerance_expert_rates_on_close_box():
  """close_box's expert through the tolerance rollout: unperturbed it succeeds in every episode
  (its expert's rate, tests/test_tasks_*), and 30 cm of noise at every decision breaks it."""
  import sim_cache

  from fisjax.eval import tolerance

  env = sim_cache.env("close_box")
  reset, step, _ = sim_cache.batched("close_box")
  rates = tolerance.task_rates(env, reset, step, [tolerance.Perturbation(),
                                                  tolerance.Perturbation(sigma=0.3)],
                               episodes=4, seed=3)
  assert rates[0] == 1.0 and rates[1] < 1.0, rates


def test_evaluations_never_overwrite_each_other(tmp_path, monkeypatch):
  """eval.py's layout (fisjax/eval/report.py): a 2-episode check after a 600-episode evaluation
  of the same step gets a folder of its own; the index lists both, ``latest`` names the newer."""
  import json
  import os

  from fisjax.eval import evaluate_lib

  root = str(tmp_path / "eval")

  def evaluation(episodes, seeds, success):
    r = rollout.TaskResult(task="close_box", success=np.full((seeds, episodes), success),
                           length=np.full((seeds, episodes), 3))
    summary = report.summarize([r], batch=episodes, meta={
        "step": 800, "episodes_per_seed": episodes, "seeds": seeds, "seed": 0,
        "domain": "none", "date": "2026-12-21T10:00:00", "command": "eval.py"})
    name = report.evaluation_name(800, ["close_box"], episodes, seeds, 0)
    out = report.new_evaluation_dir(root, name)
    report.write_report(summary, [r], out)
    report.record_evaluation(root, out, summary)
    return out

  big = evaluation(200, 3, True)
  assert os.path.basename(big) == "step800_close_box_200x3_seed0"
  big_json = open(os.path.join(big, "results.json")).read()
  small = evaluation(2, 1, False)
  assert os.path.basename(small) == "step800_close_box_2x1_seed0"
  again = evaluation(2, 1, False)  # the same name again: a time-stamped folder beside it
  assert os.path.basename(again).startswith("step800_close_box_2x1_seed0_2")
  assert open(os.path.join(big, "results.json")).read() == big_json  # untouched
  assert json.loads(big_json)["mean_success"] == 1.0

  index = report.read_index(root)
  assert [e["dir"] for e in index] == [os.path.basename(p) for p in (big, small, again)]
  assert [e["mean_success"] for e in index] == [1.0, 0.0, 0.0]
  assert [e["episodes_per_seed"] for e in index] == [200, 2, 2]
  assert os.path.realpath(os.path.join(root, "latest")) == os.path.realpath(again)
  assert report.latest_evaluation(root) == again
  assert os.path.basename(again) in open(os.path.join(root, "index.md")).read()
  with pytest.raises(FileExistsError, match="holds an evaluation already"):
    report.write_report(json.loads(big_json), [], big)
  with pytest.raises(FileExistsError, match="holds an evaluation already"):  # before any rollout
    evaluate_lib.evaluate(None, None, out_dir=big)
  assert open(os.path.join(big, "results.json")).read() == big_json

  # Folder names: "all", long task lists (shortened with a hash), domain variations.
  assert report.evaluation_name(5, "all", 20, 3, 1, "colours") == "step5_all_20x3_seed1_colours"
  assert (report.evaluation_name(5, "all", 20, 3, 0, "none", temporal_ensemble=True)
          == "step5_all_20x3_seed0_ensemble")
  many = [f"task_number_{i}" for i in range(10)]
  name = report.evaluation_name(5, many, 20, 3)
  assert name.startswith("step5_task_number_0+task_number_1+8more-") and len(name) < 80
  assert name != report.evaluation_name(5, many[:9] + ["other"], 20, 3)


def test_train_and_eval_share_the_per_user_compilation_cache(tmp_path, monkeypatch):
  """eval.py's cache is per user unless the workdir's own is asked for explicitly, and
  configs/tiny.py's train.py cache is that same directory: the evaluation loads the env programs
  the dataset collection compiled (a 64 px MJX step compiles in 30-60 s on a CPU core)."""
  import os

  import ml_collections

  import fisjax
  from fisjax import compile_cache
  from fisjax.eval import cli

  config = ml_collections.ConfigDict({"train": {"compilation_cache_dir": "{workdir}/xla_cache"}})
  monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
  assert cli.compilation_cache_dir(config, "/runs/a") == str(tmp_path / "cache" / "fisjax" / "xla")
  assert cli.compilation_cache_dir(config, "/runs/a", use_workdir=True) == "/runs/a/xla_cache"
  assert cli.compilation_cache_dir(config, "/runs/a", cache="") is None
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  tiny = fisjax.load_config(os.path.join(root, "configs", "tiny.py"))
  assert (compile_cache.run_cache_dir(tiny, "/runs/a") == cli.compilation_cache_dir(tiny, "/runs/a")
          == str(tmp_path / "cache" / "fisjax" / "xla"))

