"""The privileged-state diagnostic: the task bodies' poses appended to the sim's state."""

import jax
import mujoco
import numpy as np
import pytest

import fisjax
from fisjax import sim
from fisjax.eval import rollout
from fisjax.sim import episodes


def test_privileged_state_is_the_task_bodies_poses_as_mujoco_computes_them():
  env = sim.make("close_box", cameras=(), privileged_state=True)
  state = jax.jit(env.reset)(jax.random.PRNGKey(3))
  got = np.asarray(state.obs["state"], np.float64)
  assert got.shape == (7 + sim.PRIVILEGED_DIM,)
  np.testing.assert_allclose(got[:7], np.asarray(env.controller.robot_state(state.data)),
                             atol=1e-6)

  # C MuJoCo in float64 on the episode's layout and joint positions.
  m = env.mj_model
  m.body_pos[:] = np.asarray(state.info["body_pos"])
  m.body_quat[:] = np.asarray(state.info["body_quat"])
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(state.data.qpos)
  mujoco.mj_kinematics(m, d)
  want = []
  for name in ("box", "lid"):
    b = m.body(name).id
    rot = d.xmat[b].reshape(3, 3)
    want += [d.xpos[b], rot[:, 0], rot[:, 1]]
  np.testing.assert_allclose(got[7:], np.concatenate(want), atol=1e-5)
  assert np.abs(got[7:10]).max() > 0.05  # the box is somewhere off the origin


def test_oracle_config_collects_and_evaluates_with_the_privileged_state():
  config = fisjax.load_config("configs/tiny.py:oracle")
  assert config.model.privileged_state and config.model.state_dim == 7 + sim.PRIVILEGED_DIM
  assert config.data.datasets[0].data_dir != fisjax.load_config("configs/tiny.py").data.datasets[
      0].data_dir
  assert episodes.settings_from_config(config).privileged_state
  assert not episodes.settings_from_config(fisjax.load_config("configs/tiny.py")).privileged_state
  config.model.state_dim = 7
  with pytest.raises(ValueError, match="model.state_dim = 7 \\+ 18"):
    rollout.make_env("close_box", config)
