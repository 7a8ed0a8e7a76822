"""Tests for fisjax/sim/media.py (PNG/GIF writing), read back with Pillow."""

from __future__ import annotations

import numpy as np
from PIL import Image
import pytest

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
def test_move_to_pose_frames_ends_where_move_to_pose_does():
  """The snapshots a GIF shows are of the same motion: the last one is move_to_pose's result,
  and the gripper moves monotonically towards the target along the way."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel

  import sim_cache  # pylint: disable=import-outside-toplevel

  env = sim_cache.env("close_box")
  ctl = env.controller
  state = jax.jit(env.reset)(jax.random.key(0))
  model = env.model_for(state.info)
  pos, rot = ctl.ee_pose(state.data)
  target = pos + jnp.array([0.05, -0.04, -0.06])

  @jax.jit
  def both(data):
    whole = ctl.move_to_pose(model, data, target, rot, jnp.float32(1.0))
    last, frames = ctl.move_to_pose_frames(model, data, target, rot, jnp.float32(1.0), 3)
    return whole, last, frames

  whole, last, frames = both(state.data)
  np.testing.assert_allclose(last.qpos, whole.qpos, atol=1e-6)
  np.testing.assert_allclose(frames.qpos[-1], whole.qpos, atol=1e-6)
  assert frames.qpos.shape == (3, *whole.qpos.shape)
  dist = [float(jnp.linalg.norm(ctl.ee_pose(jax.tree.map(lambda x, i=i: x[i], frames))[0] - target))
          for i in range(3)]
  assert dist[0] > dist[1] > dist[2] and dist[2] < 0.01
  with pytest.raises(ValueError, match="num_frames must be an integer in 1..35, got 0"):
    ctl.move_to_pose_frames(model, state.data, target, rot, 1.0, 0)
