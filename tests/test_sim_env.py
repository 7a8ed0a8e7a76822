"""The environment API (shapes, jit + vmap, horizon, bad input) and the two template tasks
(success predicates against the scripted experts)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sim_cache

from fisjax import sim

BATCH = 4


@pytest.fixture(scope="module")
def close_box():
  env = sim_cache.env("close_box")
  reset, step, expert = sim_cache.batched("close_box")
  return env, reset, step, expert, reset(jax.random.split(jax.random.key(0), BATCH))


def test_task_names():
  assert sim.TASKS == ("close_box", "close_laptop_lid", "toilet_seat_down", "sweep_to_dustpan",
                       "close_fridge", "phone_on_base", "take_umbrella_out", "frame_off_hanger",
                       "wine_at_rack", "water_plants")
  with pytest.raises(ValueError, match=r"close_boxx.*valid tasks: close_box, close_laptop_lid"):
    sim.make("close_boxx")
  missing = [t for t in sim.TASKS if t not in sim.tasks.implemented()]
  if missing:  # (once every task is written there is nothing left to refuse)
    with pytest.raises(NotImplementedError, match=missing[-1]):
      sim.make(missing[-1])


def test_bad_options_are_named():
  with pytest.raises(ValueError, match="mode"):
    sim.make("close_box", mode="fast")
  with pytest.raises(ValueError, match="cameras"):
    sim.make("close_box", cameras=("top",))
  with pytest.raises(ValueError, match="control"):
    sim.make("close_box", control="torque")


def test_reset_and_step_shapes_dtypes_under_jit_and_vmap(close_box):
  env, _, step, _, state = close_box
  assert state.obs["state"].shape == (BATCH, 7) and state.obs["state"].dtype == jnp.float32
  assert state.obs["joint_pos"].shape == (BATCH, 9) and state.obs["joint_pos"].dtype == jnp.float32
  for value in (state.reward, state.done, state.metrics["success"]):
    assert value.shape == (BATCH,) and value.dtype == jnp.float32
  assert state.info["step"].shape == (BATCH,) and state.info["step"].dtype == jnp.int32
  # Home pose: TCP 0.45 m in front of the base, 0.35 m up, top-down (rpy 0), gripper open.
  np.testing.assert_allclose(state.obs["state"][0], [0.45, 0, 0.35, 0, 0, 0, 1], atol=2e-3)
  # Each env got its own random box pose (a fixture placed through the layout).
  box = env.task.body("box")
  assert len({tuple(np.round(p, 4)) for p in np.asarray(state.data.xpos[:, box])}) == BATCH
  np.testing.assert_allclose(state.data.xpos[:, box], state.info["body_pos"][:, box], atol=1e-6)
  assert not state.metrics["success"].any() and not state.done.any()

  action = jnp.tile(jnp.array([0.05, 0.0, -0.05, 0.0, 0.0, 0.1, 1.0]), (BATCH, 1))
  after = step(state, action)
  assert jax.tree.map(lambda x: (x.shape, x.dtype), after) == jax.tree.map(
      lambda x: (x.shape, x.dtype), state)
  np.testing.assert_array_equal(after.info["step"], 1)
  np.testing.assert_allclose(after.obs["state"][:, :3] - state.obs["state"][:, :3],
                             np.tile([0.05, 0.0, -0.05], (BATCH, 1)), atol=5e-3)
  np.testing.assert_allclose(after.obs["state"][:, 5], 0.1, atol=0.02)


def test_reset_poses_equal_host_mujoco_forward(close_box):
  """reset computes positions only (not a full ``mjx.forward``): bodies, geoms, sites and
  cameras must still be where MuJoCo's C ``mj_forward`` puts them for the episode's layout."""
  import copy

  import mujoco

  env, *_, state = close_box
  model = copy.deepcopy(env.mj_model)  # the env's own model stays as it is
  data = mujoco.MjData(model)
  for i in range(BATCH):
    model.body_pos[:] = np.asarray(state.info["body_pos"][i])
    model.body_quat[:] = np.asarray(state.info["body_quat"][i])
    data.qpos[:] = np.asarray(state.data.qpos[i])
    mujoco.mj_forward(model, data)
    for field in ("xpos", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "cam_xpos", "cam_xmat"):
      np.testing.assert_allclose(np.asarray(getattr(state.data, field)[i]).reshape(
          getattr(data, field).shape), getattr(data, field), atol=1e-5, err_msg=field)


def test_done_at_horizon_then_frozen(close_box):
  env, _, step, _, state = close_box
  hold = jnp.tile(jnp.array([0, 0, 0, 0, 0, 0, 1.0]), (BATCH, 1))
  for _ in range(env.horizon - 1):
    state = step(state, hold)
  assert not state.done.any()
  state = step(state, hold)
  np.testing.assert_array_equal(state.done, 1.0)
  np.testing.assert_array_equal(state.info["truncated"], True)
  np.testing.assert_array_equal(state.info["step"], env.horizon)
  # A finished episode no longer moves, whatever the action.
  after = step(state, jnp.tile(jnp.array([0.1, 0, 0, 0, 0, 0, 0.0]), (BATCH, 1)))
  np.testing.assert_array_equal(after.data.qpos, state.data.qpos)
  np.testing.assert_array_equal(after.info["step"], env.horizon)


def test_wrong_action_shape_is_a_value_error(close_box):
  env, _, step, _, state = close_box
  with pytest.raises(ValueError, match=r"action must have shape \(7,\).*got \(6,\)"):
    step(state, jnp.zeros((BATCH, 6)))
  one = jax.tree.map(lambda x: x[0], state)
  with pytest.raises(ValueError, match=r"shape \(7,\).*got \(4, 7\)"):
    env.step(one, jnp.zeros((4, 7)))


def test_nan_and_out_of_range_actions_are_flagged_not_propagated(close_box):
  _, _, step, _, state = close_box
  action = np.zeros((BATCH, 7), np.float32)
  action[:, 6] = 1.0
  action[0, 0] = np.nan
  action[1, 5] = np.inf
  action[2, 2] = 5.0  # 5 m: out of range, clipped
  after = step(state, jnp.asarray(action))
  np.testing.assert_array_equal(after.info["invalid_action"], [True, True, False, False])
  np.testing.assert_array_equal(after.info["clipped_action"], [False, False, True, False])
  for leaf in jax.tree.leaves(after.data) + jax.tree.leaves(after.obs):
    if jnp.issubdtype(leaf.dtype, jnp.floating):
      assert np.isfinite(np.asarray(leaf)).all()
  # The invalid ones held still.
  np.testing.assert_allclose(after.obs["state"][:2, :6], state.obs["state"][:2, :6], atol=2e-3)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["close_box", "phone_on_base"])
def test_success_predicate_false_at_reset_true_after_expert(task):
  first, last = sim_cache.expert_rollout(task, jax.random.key(7), BATCH)
  sim_cache.assert_solved(first, last)
  env = sim_cache.env(task)
  assert int(last.info["phase"].max()) == len(env.task.plan) - 1


def test_sim_cache_keys_on_the_arguments_not_on_their_spelling():
  """``f(a)`` and ``f(a, default)`` must share one env and one set of compiled programs (an
  ``lru_cache`` keys them apart; the duplicate compiles cost the suite ~40-100 s per task)."""
  assert sim_cache.env("close_box") is sim_cache.env("close_box", "keyframe", "ee")
  assert sim_cache.env("close_box", control="joint") is sim_cache.env("close_box", "keyframe",
                                                                      "joint")
  assert sim_cache.batched("close_box") is sim_cache.batched("close_box", "keyframe")
  assert sim_cache.batched("close_box", mode="dense") is not sim_cache.batched("close_box")
