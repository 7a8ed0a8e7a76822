"""FPS, kNN and the point tokenizer against float64 NumPy brute force."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fisjax.models import pointcloud as pc


def fps_ref(points, m, valid=None, start=0):
  """Brute-force FPS on one cloud, float64: argmax of the min distance to the chosen set."""
  n = len(points)
  valid = np.ones(n, bool) if valid is None else valid
  p = points.astype(np.float64)
  first = start if valid[start] else int(np.argmax(valid))  # all invalid: 0, as the XLA loop
  chosen = [first]
  for _ in range(1, m):
    d = np.array([min(np.sum((p[j] - p[c]) ** 2) for c in chosen) if valid[j] else -1.0
                  for j in range(n)])
    chosen.append(int(np.argmax(d)))
  return np.array(chosen)


def knn_ref(query, points, k, valid=None):
  out = []
  for q in query.astype(np.float64):
    d = np.array([np.sum((q - p) ** 2) for p in points.astype(np.float64)])
    if valid is not None:
      d[~valid] = np.inf
    out.append(np.argsort(d, kind="stable")[:k])
  return np.array(out)


@pytest.fixture(scope="module")
def clouds():
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.5, 0.5, (3, 40, 3)).astype(np.float32)
  valid = rng.uniform(size=(3, 40)) > 0.3
  valid[1, 0] = False  # start point invalid
  valid[2, :] = False
  valid[2, [5, 17, 30]] = True  # fewer valid points than samples
  return points, valid


def test_fps_matches_brute_force(clouds):
  points, valid = clouds
  fps = jax.jit(pc.farthest_point_sample, static_argnums=1)
  got = np.asarray(fps(points, 12))
  assert got.dtype == np.int32 and got.shape == (3, 12)
  for b in range(3):
    np.testing.assert_array_equal(got[b], fps_ref(points[b], 12))
  got = np.asarray(fps(points, 12, valid))
  for b in range(3):
    np.testing.assert_array_equal(got[b], fps_ref(points[b], 12, valid[b]))
    assert valid[b][got[b]].all()  # never an invalid point while valid ones exist
  assert set(got[2].tolist()) == {5, 17, 30}
  assert got[1, 0] == np.argmax(valid[1])


@pytest.fixture(scope="module")
def masked_clouds():
  """Four clouds of 60 points (the kernel pads to 64): a random mask; points 0 and 3 (the starts
  tried) invalid; 5 valid points, fewer than the 16 samples; no valid point."""
  rng = np.random.default_rng(4)
  points = rng.uniform(-0.5, 0.5, (4, 60, 3)).astype(np.float32)
  valid = rng.uniform(size=(4, 60)) > 0.3
  valid[1, [0, 3]] = False
  valid[2] = False
  valid[2, [2, 9, 31, 44, 59]] = True
  valid[3] = False
  return points, valid


@pytest.mark.parametrize("impl", ["xla", "pallas"])
def test_fps_with_masks_matches_brute_force(masked_clouds, impl):
  # "pallas": the kernel itself, in interpret mode (its result on the GPU is checked by
  # benchmarks/gpu_fis7b.py --variants xla+pallas against the XLA loop).
  points, valid = masked_clouds
  if impl == "pallas":
    from fisjax.models import fps_pallas
    fn = functools.partial(fps_pallas.farthest_point_sample, interpret=True)
  else:
    fn = pc.farthest_point_sample
  fps = jax.jit(fn, static_argnums=(1, 3))
  for v, start in ((None, 0), (valid, 0), (valid, 3)):  # the checks after: the last call
    got = np.asarray(fps(points, 16, v, start))
    assert got.dtype == np.int32 and got.shape == (4, 16)
    for b in range(4):
      want = fps_ref(points[b], 16, None if v is None else v[b], start)
      np.testing.assert_array_equal(got[b], want, err_msg=f"cloud {b}, start {start}")
  assert valid[0][got[0]].all() and valid[1][got[1]].all()
  assert got[1, 0] == np.argmax(valid[1])  # the start is invalid: the first valid point
  # All 5 valid points (the first valid one starts), then the lowest-index one again.
  assert sorted(got[2, :5]) == [2, 9, 31, 44, 59] and (got[2, 5:] == 2).all()
  assert (got[3] == 0).all()  # no valid point: index 0, whatever the start


def test_knn_matches_brute_force(clouds):
  points, valid = clouds
  query = points[:, ::5] + 0.01
  got = np.asarray(jax.jit(pc.knn, static_argnums=2)(query, points, 6))
  assert got.dtype == np.int32 and got.shape == (3, 8, 6)
  for b in range(3):
    np.testing.assert_array_equal(got[b], knn_ref(query[b], points[b], 6))
  got = np.asarray(pc.knn(query[:2], points[:2], 6, valid[:2]))
  for b in range(2):
    np.testing.assert_array_equal(got[b], knn_ref(query[b], points[b], 6, valid[b]))
  # Ties go to the lower index: three copies of the same point, queried at that point.
  dup = np.zeros((1, 6, 3), np.float32)
  dup[0, :, 0] = [3.0, 1.0, 2.0, 1.0, 5.0, 1.0]
  np.testing.assert_array_equal(np.asarray(pc.knn(dup[:, 1:2], dup, 4))[0, 0], [1, 3, 5, 2])
  with pytest.raises(ValueError, match="k=7"):
    pc.knn(dup, dup, 7)


def test_gather():
  x = np.arange(2 * 5 * 3, dtype=np.float32).reshape(2, 5, 3)
  idx = np.array([[[4, 0]], [[1, 1]]])
  got = np.asarray(pc.gather(x, idx))
  assert got.shape == (2, 1, 2, 3)
  np.testing.assert_array_equal(got[0, 0], x[0, [4, 0]])
  np.testing.assert_array_equal(got[1, 0], x[1, [1, 1]])


# --------------------------------------------------------------------------------------------
# The tokenizer.

GROUPS, SIZES, WIDTH, N = (16, 8, 4), (8, 4, 4), 16, 48


def _gelu_tanh(x):
  return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))


def tokenizer_ref(params, points):
  """The tokenizer in float64 NumPy on one cloud, with brute-force FPS and kNN."""
  p = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in params.items()}
  xyz = points.astype(np.float64)
  feats = xyz
  for i, (g, k) in enumerate(zip(GROUPS, SIZES)):
    centres = xyz[fps_ref(xyz, g)]
    nbr = knn_ref(centres, xyz, k)
    off = xyz[nbr] - centres[:, None]
    off = off / (np.sqrt((off**2).sum(-1).max(-1))[:, None, None] + 1e-6)
    h = np.concatenate([feats[nbr], off], -1)
    d, ln, d2 = p[f"stage_{i}_dense_in"], p[f"stage_{i}_norm"], p[f"stage_{i}_dense_out"]
    h = h @ d["kernel"] + d["bias"]
    mu, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
    h = (h - mu) / np.sqrt(var + 1e-6) * ln["scale"] + ln["bias"]
    h = _gelu_tanh(h) @ d2["kernel"] + d2["bias"]
    feats, xyz = h.max(1), centres
  return feats, xyz


@pytest.fixture(scope="module")
def tokenizer():
  model = pc.PointTokenizer(GROUPS, SIZES, WIDTH)
  points = np.random.default_rng(1).uniform(-0.5, 0.5, (2, N, 3)).astype(np.float32)
  params = jax.jit(model.init)(jax.random.key(0), points)["params"]
  apply = jax.jit(lambda prm, x: model.apply({"params": prm}, x))
  return model, params, apply, points


def test_tokenizer_matches_numpy(tokenizer):
  model, params, apply, points = tokenizer
  tokens, centres = apply(params, points)
  assert tokens.shape == (2, GROUPS[-1], WIDTH) and centres.shape == (2, GROUPS[-1], 3)
  assert [params[f"stage_{i}_dense_out"]["kernel"].shape[1] for i in range(3)] == [4, 8, 16]
  for b in range(2):
    ref_tokens, ref_centres = tokenizer_ref(params, points[b])
    np.testing.assert_allclose(np.asarray(centres[b]), ref_centres, atol=1e-7)
    np.testing.assert_allclose(np.asarray(tokens[b]), ref_tokens, rtol=1e-4, atol=1e-5)


def test_tokenizer_invariant_to_point_order_after_the_start(tokenizer):
  # FPS starts at index 0, so keep point 0 in place: any order of the rest gives the same
  # centres (as a set at stage 0, in the same FPS order) and the same max-pooled groups.
  _, params, apply, points = tokenizer
  perm = np.r_[0, 1 + np.random.default_rng(2).permutation(N - 1)]
  a = apply(params, points)
  b = apply(params, points[:, perm])
  np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), atol=0)


def test_random_centres(tokenizer):
  _, params, _, points = tokenizer
  model = pc.PointTokenizer(GROUPS, SIZES, WIDTH, random_centres=True)
  run = jax.jit(lambda x, rng: model.apply({"params": params}, x, rng))
  t1, c1 = run(points, jax.random.key(1))
  t2, c2 = run(points, jax.random.key(1))
  t3, c3 = run(points, jax.random.key(2))
  np.testing.assert_array_equal(np.asarray(t1), np.asarray(t2))
  assert not np.allclose(np.asarray(c1), np.asarray(c3))
  # Stage-0 centres are distinct input points.
  idx = np.asarray(pc.random_centres(jax.random.key(3), N, 16, 2))
  assert all(len(set(row)) == 16 for row in idx) and idx.max() < N
  with pytest.raises(ValueError, match="rng"):
    model.apply({"params": params}, points)


def test_tokenizer_fps_flag_routes(tokenizer):
  """fps="pallas" runs the kernel (interpret mode on the CPU) and gives the "xla" tokens."""
  _, params, apply, points = tokenizer
  model = pc.PointTokenizer(GROUPS, SIZES, WIDTH, fps="pallas")
  run = lambda prm, x: model.apply({"params": prm}, x)
  assert "pallas_call" in str(jax.make_jaxpr(run)(params, points))
  assert "pallas_call" not in str(jax.make_jaxpr(apply)(params, points))  # the default: "xla"
  tokens, centres = jax.jit(run)(params, points)
  want_tokens, want_centres = apply(params, points)
  np.testing.assert_array_equal(np.asarray(centres), np.asarray(want_centres))
  np.testing.assert_allclose(np.asarray(tokens), np.asarray(want_tokens), rtol=1e-6, atol=1e-7)
  assert pc.resolve_fps("auto") == ("pallas" if jax.default_backend() == "gpu" else "xla")


def test_bad_fps_value_names_the_field(tokenizer):
  _, params, _, points = tokenizer
  msg = r"config\.model\.pointcloud\.fps: expected one of \('xla', 'pallas', 'auto'\), got 'cuda'"
  with pytest.raises(ValueError, match=msg):
    pc.PointTokenizer(GROUPS, SIZES, WIDTH, fps="cuda").apply({"params": params}, points)
  with pytest.raises(ValueError, match=msg):
    pc.farthest_point_sample(points, 4, impl="cuda")


def test_validate_point_cloud():
  good = np.zeros((2, 8, 3), np.float32)
  pc.validate_point_cloud(good, 8)
  bad = good.copy()
  bad[1, 3, 2] = np.nan
  with pytest.raises(ValueError, match=r"point_cloud.*\[B, 8, 3\].*\[2, 8, 3\].*\[1, 3\]"):
    pc.validate_point_cloud(bad, 8)
  with pytest.raises(ValueError, match=r"point_cloud.*expected shape \[B, 8, 3\].*\[2, 8, 4\]"):
    pc.validate_point_cloud(np.zeros((2, 8, 4), np.float32), 8)
  with pytest.raises(ValueError, match=r"point_cloud.*\[B, 8, 3\].*\[2, 7, 3\]"):
    pc.validate_point_cloud(np.zeros((2, 7, 3), np.float32), 8)
  with pytest.raises(ValueError, match=r"point_cloud.*int32"):
    pc.validate_point_cloud(np.zeros((2, 8, 3), np.int32), 8)
  # Under jit only the shape is checked (a NaN cannot be seen in a tracer).
  jax.jit(lambda x: pc.validate_point_cloud(x, 8) or x)(jnp.asarray(bad))
  with pytest.raises(ValueError, match=r"point_cloud.*\[2, 8, 4\]"):
    pc.PointTokenizer(GROUPS, SIZES, WIDTH).init(jax.random.key(0), np.zeros((2, 8, 4)))
