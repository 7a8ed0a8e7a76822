"""BOUNDS_Q99 normalisation against its closed form; statistics against NumPy; the JSON cache."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fisjax.data import normalization


def _data(rng, n=500):
  x = np.stack([rng.normal(0.0, 0.02, n), rng.uniform(-3, 5, n), np.full(n, 0.7),
                rng.integers(0, 2, n).astype(float)], axis=1)
  return x, np.array([True, True, True, False])  # last dim: the gripper, untouched


def test_stats_equal_numpy_float64():
  rng = np.random.default_rng(0)
  x, mask = _data(rng)
  stats = normalization.compute_stats(x.astype(np.float32), mask)
  x64 = x.astype(np.float32).astype(np.float64)
  np.testing.assert_allclose(stats["q01"], np.percentile(x64, 1, axis=0), rtol=0, atol=1e-12)
  np.testing.assert_allclose(stats["q99"], np.percentile(x64, 99, axis=0), rtol=0, atol=1e-12)
  np.testing.assert_allclose(stats["mean"], x64.sum(0) / len(x64), rtol=1e-12)
  np.testing.assert_allclose(stats["std"], np.sqrt(((x64 - x64.mean(0)) ** 2).mean(0)),
                             rtol=1e-12)
  np.testing.assert_array_equal(stats["min"], x64.min(0))
  np.testing.assert_array_equal(stats["max"], x64.max(0))
  lo, hi = np.percentile(x64, [1, 99], axis=0)
  for d in range(x.shape[1]):  # the share of sum |x| beyond [q01, q99], summed in a loop
    beyond = sum(max(v - hi[d], lo[d] - v, 0.0) for v in x64[:, d])
    np.testing.assert_allclose(stats["clip_share"][d], beyond / np.abs(x64[:, d]).sum(),
                               rtol=1e-9, atol=1e-12)
  assert stats["mask"] == mask.tolist() and stats["count"] == len(x)
  json.dumps(stats)  # plain lists: goes into a checkpoint as is


def test_normalize_closed_form_and_round_trip():
  rng = np.random.default_rng(1)
  x, mask = _data(rng)
  stats = normalization.compute_stats(x, mask)
  y = normalization.normalize(x.astype(np.float32), stats)
  lo, hi = np.asarray(stats["q01"]), np.asarray(stats["q99"])
  # Closed form in float64 on the two varying normalised dims.
  for d in (0, 1):
    want = np.clip(2 * (x[:, d] - lo[d]) / (hi[d] - lo[d]) - 1, -1, 1)
    np.testing.assert_allclose(y[:, d], want, atol=1e-5)
  np.testing.assert_array_equal(y[:, 2], 0.0)  # constant dimension: 0, not NaN
  np.testing.assert_array_equal(y[:, 3], x[:, 3].astype(np.float32))  # gripper untouched
  assert np.all(np.abs(y[:, :3]) <= 1)
  back = normalization.unnormalize(y, stats)
  inside = np.all((x[:, :2] >= lo[:2]) & (x[:, :2] <= hi[:2]), axis=1)
  assert inside.sum() > 400
  np.testing.assert_allclose(back[inside], x[inside].astype(np.float32), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(back[:, 2], 0.7, rtol=1e-6)  # constant dim comes back
  np.testing.assert_array_equal(back[:, 3], x[:, 3].astype(np.float32))
  outside = ~inside
  assert np.all(back[outside, :2] >= lo[:2] - 1e-5) and np.all(back[outside, :2] <= hi[:2] + 1e-5)


def test_jnp_matches_numpy_under_jit():
  rng = np.random.default_rng(2)
  x, mask = _data(rng, 64)
  stats = normalization.compute_stats(x, mask)
  x = x.astype(np.float32)
  y = jax.jit(lambda a: normalization.normalize(a, stats))(jnp.asarray(x))
  assert isinstance(y, jax.Array)
  np.testing.assert_allclose(np.asarray(y), normalization.normalize(x, stats), atol=1e-6)
  z = jax.jit(lambda a: normalization.unnormalize(a, stats))(y)
  np.testing.assert_allclose(np.asarray(z), normalization.unnormalize(np.asarray(y), stats),
                             atol=1e-6)


def test_dimension_mismatch_is_an_error():
  stats = normalization.compute_stats(np.random.default_rng(0).normal(size=(10, 3)),
                                      np.ones(3, bool))
  with pytest.raises(ValueError, match="3 dimensions.*shape \\(2, 4\\)"):
    normalization.normalize(np.zeros((2, 4), np.float32), stats)


def test_cache_written_then_reused_and_invalidated(tmp_path):
  rng = np.random.default_rng(3)
  episodes = [(rng.normal(size=(5, 2)), rng.normal(size=(5, 3))) for _ in range(4)]
  calls = []

  def read():
    calls.append(1)
    return iter(episodes)

  kw = dict(dataset="d", version_dir=tmp_path, mapping_name="m", fingerprint="f1",
            num_episodes=4, read_action_state=read, action_mask=np.array([True, False]),
            state_mask=np.array([True, True, False]), log=lambda _: None)
  first = normalization.load_or_compute_stats(**kw)
  assert len(calls) == 1
  assert normalization.stats_cache_path(tmp_path, "m").exists()
  actions = np.concatenate([a for a, _ in episodes])
  np.testing.assert_allclose(first["action"]["q99"], np.quantile(actions, 0.99, axis=0))
  second = normalization.load_or_compute_stats(**kw)
  assert len(calls) == 1, "second load recomputed instead of reading the cache"
  assert second == first
  normalization.load_or_compute_stats(**{**kw, "fingerprint": "f2"})  # mapping changed
  assert len(calls) == 2


def test_corrupt_cache_is_reported_and_rebuilt(tmp_path):
  """A stats cache with non-numbers or cut-off JSON: a warning naming the file, then the stats
  are computed again (equal to a fresh computation) and a valid cache is written back."""
  rng = np.random.default_rng(4)
  episodes = [(rng.normal(size=(5, 2)), rng.normal(size=(5, 3))) for _ in range(3)]
  kw = dict(dataset="d", version_dir=tmp_path, mapping_name="m", fingerprint="f1",
            num_episodes=3, read_action_state=lambda: iter(episodes),
            action_mask=np.array([True, False]), state_mask=np.array([True, True, False]),
            log=lambda _: None)
  fresh = normalization.load_or_compute_stats(**kw)
  path = normalization.stats_cache_path(tmp_path, "m")
  good = json.loads(path.read_text())
  bad = json.loads(path.read_text())
  bad["action"]["q99"] = ["abc", 1.0]
  for text, why in ((json.dumps(bad), r"action.q99 must be a list of numbers"),
                    (path.read_text()[:40], r"Expecting|Unterminated")):
    path.write_text(text)
    with pytest.warns(UserWarning, match=rf"normalisation statistics cache {path} is corrupt "
                      rf"\(.*({why}).*\); it is computed again"):
      again = normalization.load_or_compute_stats(**kw)
    assert again == fresh
    assert json.loads(path.read_text()) == good
  normalization.check_stats(fresh, "fresh")  # a computed one passes


def test_min_max_bounds_keep_a_rare_large_action_that_q01_q99_clips():
  """``"bounds": "min_max"`` (OpenVLA's BOUNDS): the closed form with the data's min and max, an
  exact round trip on all of it; the default q01/q99 (BOUNDS_Q99) turns a dimension that moves
  in under 1% of the steps (one tilt of 0.85 in 200 steps) into ~0 and back. Bad bounds name
  where they came from."""
  x = np.zeros((200, 2))
  x[:, 0] = np.linspace(-1.0, 1.0, 200)
  x[7, 1] = 0.85  # the rare tilt
  stats = normalization.compute_stats(x, np.array([True, True]))
  q99 = normalization.unnormalize(normalization.normalize(x, stats), stats)
  assert abs(q99[7, 1]) < 1e-6  # q01 = q99 = 0 there: the tilt is lost
  wide = normalization.with_bounds({"action": stats, "state": stats}, "min_max")["action"]
  assert "bounds" not in stats and wide["q99"] == stats["q99"]  # a copy; the statistics kept
  y = normalization.normalize(x.astype(np.float32), wide)
  lo, hi = x.min(0), x.max(0)
  np.testing.assert_allclose(y, 2 * (x - lo) / (hi - lo) - 1, atol=1e-6)
  np.testing.assert_allclose(normalization.unnormalize(y, wide), x, atol=1e-6)
  assert normalization.bounds_keys(wide) == ("min", "max")
  assert normalization.bounds_keys(stats) == ("q01", "q99")  # absent: the default
  assert stats["clip_share"][0] < 0.01 and stats["clip_share"][1] == 1.0  # the tilt: all lost
  both = {"action": stats, "state": stats}
  assert "(dim 1: 100%)" in normalization.clip_warning(both, "sim")
  assert normalization.clip_warning(normalization.with_bounds(both, "min_max"), "sim") is None

  with pytest.raises(ValueError, match=r"config.data.normalization: expected one of "
                                       r"\['min_max', 'q01_q99'\], got 'minmax'"):
    normalization.with_bounds({"action": stats, "state": stats}, "minmax")
  payload = {"action": {**stats, "bounds": "q99"}, "state": stats}
  with pytest.raises(ValueError, match=r"cache.json: action: bounds 'q99'; expected one of"):
    normalization.check_stats(payload, "cache.json")
