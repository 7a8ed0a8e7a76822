"""Tests for fisjax/sim/media.py (PNG/GIF writing), read back with Pillow."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from fisjax.sim import media


def test_save_png_round_trip_and_scale(tmp_path):
  rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
  media.save_png(rgb, tmp_path / "a" / "x.png", scale=3)
  back = np.asarray(Image.open(tmp_path / "a" / "x.png").convert("RGB"))
  assert back.shape == (15, 21, 3)
  np.testing.assert_array_equal(back[::3, ::3], rgb)
  np.testing.assert_array_equal(back[2::3, 2::3], rgb)


def test_depth_colour_map():
  depth = np.array([[0.0, 1.0, 2.0, 3.0]], np.float32)
  colour = media.depth_to_rgb(depth)
  assert colour.shape == (1, 4, 3) and colour.dtype == np.uint8
  np.testing.assert_array_equal(colour[0, 0], 0)  # no surface: black
  brightness = colour[0, 1:].astype(int).sum(-1)
  assert brightness[0] < brightness[1] < brightness[2]  # viridis: near dark, far bright
  fixed = media.depth_to_rgb(depth, vmin=0.0, vmax=6.0)
  assert fixed[0, 3].astype(int).sum() < colour[0, 3].astype(int).sum()
  np.testing.assert_array_equal(media.depth_to_rgb(np.zeros((2, 2))), 0)


def test_save_depth_png_and_strip(tmp_path):
  rgb = np.full((4, 4, 3), 200, np.uint8)
  depth = np.linspace(0.5, 1.5, 16, dtype=np.float32).reshape(4, 4)
  media.save_depth_png(depth, tmp_path / "d.png")
  assert Image.open(tmp_path / "d.png").size == (4, 4)
  strip = media.rgbd_strip(rgb, depth)
  assert strip.shape == (4, 8, 3)
  np.testing.assert_array_equal(strip[:, :4], rgb)


def test_save_gif(tmp_path):
  frames = np.zeros((3, 6, 6, 3), np.uint8)
  for i in range(3):
    frames[i, :, :, i] = 255
  media.save_gif(frames, tmp_path / "e.gif", fps=5, scale=2)
  gif = Image.open(tmp_path / "e.gif")
  assert gif.n_frames == 3 and gif.size == (12, 12)
  assert gif.info["duration"] == 200
  gif.seek(1)
  assert np.asarray(gif.convert("RGB"))[0, 0, 1] == 255


def test_bad_inputs(tmp_path):
  with pytest.raises(ValueError, match="uint8"):
    media.save_png(np.zeros((2, 2, 3), np.float32), tmp_path / "x.png")
  with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
    media.save_png(np.zeros((2, 2), np.uint8), tmp_path / "x.png")
  with pytest.raises(ValueError, match="frames"):
    media.save_gif([], tmp_path / "x.gif")
  with pytest.raises(ValueError, match="depth"):
    media.depth_to_rgb(np.zeros((2, 2, 1)))


@pytest.mark.slow
def test_gif_snapshots_follow_the_motion_of_env_step():
  """The snapshots a GIF shows are of env.step's own motion: the last is the step's end state
  (env.step compiled by tests/sim_cache.py, shared with the env tests), and the gripper closes
  in on the keyframe along the way."""
  import jax
  import jax.numpy as jnp
  import sim_cache

  env = sim_cache.env("close_box")
  reset, step, expert = sim_cache.batched("close_box")
  state = reset(jax.random.split(jax.random.key(0), 4))  # tests/test_sim_env.py's batch
  action, _ = expert(state)
  after = step(state, action)
  frames = jax.jit(jax.vmap(lambda s, a: media.keyframe_snapshots(env, s, a, 3)))(state, action)
  assert frames.qpos.shape == (4, 3, after.data.qpos.shape[-1])
  np.testing.assert_allclose(frames.qpos[:, -1], after.data.qpos, atol=1e-5)
  tcp = np.stack([np.asarray(jax.vmap(lambda d: env.controller.ee_pose(d)[0])(
      jax.tree.map(lambda x, i=i: x[:, i], frames))) for i in range(3)], axis=1)
  target = np.asarray(jax.vmap(env.controller.ee_pose)(state.data)[0]) + np.asarray(action[:, :3])
  dist = np.linalg.norm(tcp - target[:, None], axis=-1)  # [4 episodes, 3 frames]
  assert (dist[:, 0] > dist[:, 1]).all() and (dist[:, 1] > dist[:, 2]).all()
  with pytest.raises(ValueError, match="num_frames must be an integer in 1..35, got 0"):
    env.controller.move_to_pose_frames(env.model_for(state.info), state.data, target[0],
                                       jnp.eye(3), 1.0, 0)
