"""Absolute translation targets (``config.model.action_translation``): the conversions against
loops written out by hand, and the training loader's targets against the stored episodes."""

import _data_fixtures as fx
import jax.numpy as jnp
import numpy as np
import pytest

from fisjax import actions
from fisjax.data.pipeline import make_train_loader


def _ref_relative(targets, state):
  """Offsets of a chunk executed open loop, one step at a time, float64."""
  out = np.array(targets, np.float64)
  here = np.array(state[:3], np.float64)
  for h in range(len(targets)):
    out[h, :3] = targets[h, :3] - here
    here = np.array(targets[h, :3], np.float64)
  return out


def test_conversions_by_hand():
  rng = np.random.default_rng(0)
  offsets = rng.normal(0, 0.05, (5, 7))
  state = rng.normal(0, 0.3, (5, 7))
  targets = actions.to_absolute(offsets, state)
  np.testing.assert_allclose(targets[:, :3], state[:, :3] + offsets[:, :3], rtol=0, atol=1e-15)
  np.testing.assert_array_equal(targets[:, 3:], offsets[:, 3:])  # rotation, gripper untouched
  # One action: the offset from the observed state, the inverse of to_absolute.
  np.testing.assert_allclose(actions.to_relative(targets, state), offsets, atol=1e-15)
  # Chunks [B, H, A]: each target from the one before it (numpy and jnp agree with the loop).
  chunks = rng.normal(0, 0.3, (2, 4, 7))
  want = np.stack([_ref_relative(chunks[b], state[b]) for b in range(2)])
  np.testing.assert_allclose(actions.to_relative(chunks, state[:2]), want, atol=1e-12)
  got = actions.to_relative(jnp.asarray(chunks, jnp.float32), jnp.asarray(state[:2], jnp.float32))
  np.testing.assert_allclose(np.asarray(got), want, atol=1e-6)
  with pytest.raises(ValueError, match=r"expected \[\.\.\., A\] or \[\.\.\., H, A\]"):
    actions.to_relative(chunks[None], state[:2])


def test_config_value_checked():
  config = fx.tiny_config("unused")
  assert actions.translation(config.model) == "relative"  # the paper's offsets by default
  config.model.action_translation = "world"
  with pytest.raises(ValueError, match=r"config.model.action_translation: expected one of "
                                       r"\('relative', 'absolute'\), got 'world'"):
    actions.translation(config.model)


def test_loader_gives_each_steps_target_position(tmp_path):
  """The loader's actions are BOUNDS_Q99 of ``state[:3] + action[:3]`` of each step (statistics
  of those targets, float64), the rest of the action as stored."""
  n = 6
  fx.write_sim(tmp_path, num_episodes=n)
  config = fx.tiny_config(tmp_path)
  config.model.action_translation = "absolute"
  episodes = [fx.sim_episode(i)["steps"] for i in range(n)]
  targets = [np.concatenate([e["observation"]["state"][:, :3] + e["action"][:, :3],
                             e["action"][:, 3:]], axis=1).astype(np.float64) for e in episodes]
  flat = np.concatenate(targets)
  lo, hi = np.quantile(flat, 0.01, axis=0), np.quantile(flat, 0.99, axis=0)
  norm = np.arange(7) < 6
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  np.testing.assert_allclose(loader.norm_stats["fisjax_sim"]["action"]["q99"], hi, rtol=1e-5)
  # Which stored episode each dataset index is (plain tfds; the writer may shuffle them).
  import tensorflow_datasets as tfds
  source = tfds.builder_from_directory(str(tmp_path / "fisjax_sim" / "1.0.0")).as_data_source(
      "train")
  original = [int(source[k]["steps"][0]["action"][1]) for k in range(len(source))]
  h_count, checked = config.model.action_chunk, 0
  for _ in range(2):
    batch = next(loader)
    for k in range(config.data.batch_size):
      i = original[batch["info"]["episode"][k]]
      t, length = int(batch["info"]["t"][k]), fx.episode_length(i)
      want = targets[i][[min(t + h, length - 1) for h in range(h_count)]]
      with np.errstate(divide="ignore", invalid="ignore"):
        y = np.where(hi == lo, 0.0, np.clip(2 * (want - lo) / (hi - lo) - 1, -1, 1))
      np.testing.assert_allclose(batch["actions"][k], np.where(norm, y, want), atol=1e-5)
      checked += 1
  loader.close()
  assert checked == 2 * config.data.batch_size
