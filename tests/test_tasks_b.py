"""The tasks wine_at_rack, take_umbrella_out, frame_off_hanger and water_plants: the scripted
expert solves them from random initial states, reset follows the documented ranges, and each
success predicate rejects a near miss that the expert's final state is turned into.

Each task compiles its environment once (tests/sim_cache.py) and rolls out one batch of 16.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sim_cache
from mujoco import mjx

from fisjax import sim
from fisjax.sim.tasks import base, get_task, implemented, water_plants

TASKS = ("wine_at_rack", "take_umbrella_out", "frame_off_hanger", "water_plants")
BATCH = 16


@functools.cache
def rollout(task: str):
  """(env, first states, last states) of one expert batch, shared by the tests of a task."""
  first, last = sim_cache.expert_rollout(task, jax.random.key(11), BATCH)
  return sim_cache.env(task), first, last


def one(state, i):
  return jax.tree.map(lambda x: x[i], state)


@functools.cache
def _success_after(task: str):
  """jit (info, data, qpos) -> success of the scene with ``qpos`` (one environment)."""
  env = sim_cache.env(task)

  def fn(info, data, qpos):
    data = mjx.kinematics(env.model_for(info), data.replace(qpos=qpos))
    return env.task.success(data)

  return jax.jit(fn)


def success_with(task, state, qpos) -> bool:
  return bool(_success_after(task)(state.info, state.data, jnp.asarray(qpos)))


def quat_mul(a, b):
  w1, x1, y1, z1 = a
  w2, x2, y2, z2 = b
  return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                   w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def axis_quat(axis, angle):
  axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
  return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def test_tasks_are_registered_with_text():
  for task in TASKS:
    cls = get_task(task)
    assert cls.name == task and task in implemented()
    assert len(cls.instructions) >= 3 and len(set(cls.instructions)) == len(cls.instructions)
    assert len(cls.waypoint_phases) <= cls.max_keyframes
    assert sorted(set(cls.waypoint_phases)) == list(range(len(cls.plan)))
    assert cls.recolourable and cls.distractor_regions


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_solves_from_random_states(task):
  env, first, last = rollout(task)
  sim_cache.assert_solved(first, last)
  # It went through every phase of the plan, and no state became NaN.
  assert int(last.info["phase"].min()) == len(env.task.plan) - 1
  assert np.isfinite(np.asarray(last.data.qpos)).all()
  # The recolourable geoms exist (a typo would only fail when colours are switched on).
  for name in env.task.recolourable:
    env.task.geom(name)


def _yaw(xmat):
  return np.arctan2(xmat[..., 1, 0], xmat[..., 0, 0])


@pytest.mark.slow
def test_wine_at_rack_ranges_and_near_misses():
  env, first, last = rollout("wine_at_rack")
  task, data = env.task, first.data
  bottle, rack = np.asarray(data.xpos[:, task.body("bottle")]), np.asarray(
      data.xpos[:, task.body("rack")])
  assert (0.42 <= bottle[:, 0]).all() and (bottle[:, 0] <= 0.58).all()
  assert (0.1 <= np.abs(bottle[:, 1])).all() and (np.abs(bottle[:, 1]) <= 0.18).all()
  assert (0.46 <= rack[:, 0]).all() and (rack[:, 0] <= 0.58).all()
  assert (np.sign(bottle[:, 1]) == -np.sign(rack[:, 1])).all()  # on opposite sides
  neck = _yaw(np.asarray(data.xmat[:, task.body("bottle")]))
  assert (np.abs(base.wrap_half_pi(neck)) <= 0.6 + 1e-5).all() and (np.cos(neck) < 0).all()
  # Near misses of a solved episode: the bottle turned neck-in, or slid out of the slot.
  state = one(last, 0)
  q = np.asarray(state.data.qpos).copy()
  a = task.qadr("bottle")
  assert success_with("wine_at_rack", state, q)
  flipped = q.copy()
  flipped[a + 3:a + 7] = quat_mul(axis_quat((0, 0, 1), np.pi), q[a + 3:a + 7])
  assert not success_with("wine_at_rack", state, flipped)
  rack_rot = np.asarray(state.data.xmat[task.body("rack")])
  slid = q.copy()
  slid[a:a + 3] += rack_rot[:, 1] * 0.03  # across the slot, onto a ridge
  assert not success_with("wine_at_rack", state, slid)


@pytest.mark.slow
def test_take_umbrella_out_ranges_and_near_misses():
  env, first, last = rollout("take_umbrella_out")
  task, data = env.task, first.data
  stand = np.asarray(data.xpos[:, task.body("stand")])
  tip = np.asarray(data.xpos[:, task.body("umbrella")])
  assert (0.46 <= stand[:, 0]).all() and (stand[:, 0] <= 0.58).all()
  assert (np.abs(stand[:, 1]) <= 0.16).all()
  # Upright in the stand, within 8 mm of its centre (in the stand's frame).
  assert np.abs(tip[:, :2] - stand[:, :2]).max() <= 0.008 * np.sqrt(2) + 1e-6
  np.testing.assert_allclose(np.asarray(data.xmat[:, task.body("umbrella")])[:, 2, 2], 1.0,
                             atol=1e-5)
  # Near misses: lifted high but straight above the stand; moved away but not lifted clear.
  state = one(last, 0)
  q = np.asarray(state.data.qpos).copy()
  a = task.qadr("umbrella")
  stand0 = np.asarray(state.data.xpos[task.body("stand")])
  above = q.copy()
  above[a:a + 2] = stand0[:2]
  above[a + 2] = 0.25
  assert not success_with("take_umbrella_out", state, above)
  low = q.copy()
  low[a + 2] = 0.12  # tip 1 cm above the walls only
  assert not success_with("take_umbrella_out", state, low)
  assert success_with("take_umbrella_out", state, q)


@pytest.mark.slow
def test_frame_off_hanger_ranges_and_near_misses():
  env, first, last = rollout("frame_off_hanger")
  task, data = env.task, first.data
  hanger = np.asarray(data.xpos[:, task.body("hanger")])
  assert (0.48 <= hanger[:, 0]).all() and (hanger[:, 0] <= 0.58).all()
  assert (-0.24 <= hanger[:, 1]).all() and (hanger[:, 1] <= -0.18).all()
  assert (np.abs(_yaw(np.asarray(data.xmat[:, task.body("hanger")]))) <= 0.3 + 1e-5).all()
  # Near misses: the frame on the table but still gripped; the frame back up at the peg.
  state = one(last, 0)
  q = np.asarray(state.data.qpos).copy()
  assert success_with("frame_off_hanger", state, q)
  held = q.copy()
  for joint in sim.panda.FINGER_JOINTS:
    held[task.qadr(joint)] = 0.006
  assert not success_with("frame_off_hanger", state, held)
  a = task.qadr("frame")
  hung = q.copy()
  hung[a:a + 7] = np.asarray(first.data.qpos[0, a:a + 7])
  assert not success_with("frame_off_hanger", state, hung)


@pytest.mark.slow
def test_water_plants_ranges_and_near_misses():
  env, first, last = rollout("water_plants")
  task, data = env.task, first.data
  can, pot = np.asarray(data.xpos[:, task.body("can")]), np.asarray(
      data.xpos[:, task.body("plant")])
  assert (0.44 <= can[:, 0]).all() and (can[:, 0] <= 0.58).all()
  assert (0.1 <= np.abs(can[:, 1])).all() and (np.abs(can[:, 1]) <= 0.2).all()
  assert (np.sign(can[:, 1]) == -np.sign(pot[:, 1])).all()
  # The spout points towards the plant's side, within 0.5 rad of straight across.
  spout = _yaw(np.asarray(data.xmat[:, task.body("can")]))
  towards = -np.sign(can[:, 1]) * np.pi / 2
  assert (np.abs(np.angle(np.exp(1j * (spout - towards)))) <= 0.5 + 1e-5).all()
  # Near misses: the same can upright (not pouring), or tilted with the spout beside the pot.
  state = one(last, 0)
  q = np.asarray(state.data.qpos).copy()
  a = task.qadr("can")
  assert success_with("water_plants", state, q)
  rot = np.asarray(state.data.xmat[task.body("can")])
  tip = np.asarray(task.spout_tip(state.data))
  heading = _yaw(rot)
  upright = q.copy()
  upright[a + 3:a + 7] = axis_quat((0, 0, 1), heading)
  # Keep the tip where it was: body = tip - R_upright @ tip_offset.
  c, s = np.cos(heading), np.sin(heading)
  r_up = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
  upright[a:a + 3] = tip - r_up @ np.asarray(water_plants.SPOUT_TIP)
  assert not success_with("water_plants", state, upright)
  beside = q.copy()
  pot_rot = np.asarray(state.data.xmat[task.body("plant")])
  beside[a:a + 3] += 0.1 * pot_rot[:, 1]  # 10 cm along the pot's side: past its 5 cm half width
  assert not success_with("water_plants", state, beside)
