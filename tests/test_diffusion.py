"""fisjax.diffusion against closed-form float64 NumPy formulas."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fisjax import diffusion

T = 100


def _f64(x):
  return np.asarray(x, np.float64)


def test_linear_schedule_closed_form():
  sched = diffusion.make_schedule("linear", T)
  betas = 1e-4 * 10 + (0.02 * 10 - 1e-4 * 10) * np.arange(T) / (T - 1)  # 1000 / T = 10
  abar = np.cumprod(1.0 - betas)
  np.testing.assert_allclose(_f64(sched.betas), betas, rtol=1e-6)
  np.testing.assert_allclose(_f64(sched.alphas_cumprod), abar, rtol=1e-6)
  np.testing.assert_allclose(_f64(sched.alphas_cumprod_prev), np.r_[1.0, abar[:-1]], rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(sched.timestep_map), np.arange(T))
  assert all(a.dtype == jnp.float32 for a in sched[:3]) and sched.timestep_map.dtype == jnp.int32


def test_cosine_schedule_closed_form():
  sched = diffusion.make_schedule("squaredcos_cap_v2", T)
  s = np.arange(T + 1) / T
  f = np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2
  # Below the 0.999 cap the product telescopes: abar_i = f((i+1)/T) / f(0).
  uncapped = 1.0 - f[1:] / f[:-1] < 0.999
  assert uncapped[:-1].all() and not uncapped[-1]  # only the last step (f(1) ~ 0) is capped
  np.testing.assert_allclose(_f64(sched.betas)[:-1], (1.0 - f[1:] / f[:-1])[:-1], rtol=1e-6)
  assert float(sched.betas[-1]) == pytest.approx(0.999, rel=1e-7)
  abar = f[1:] / f[0]
  abar[-1] = abar[-2] * (1.0 - 0.999)
  np.testing.assert_allclose(_f64(sched.alphas_cumprod), abar, rtol=1e-5)


def test_unknown_schedule_names_it():
  with pytest.raises(ValueError, match="cosine_typo"):
    diffusion.make_schedule("cosine_typo")


def test_respace_ddim4():
  base = diffusion.make_schedule("squaredcos_cap_v2", T)
  sched = diffusion.respace(base, "ddim4")
  np.testing.assert_array_equal(np.asarray(sched.timestep_map), [0, 25, 50, 75])
  kept_abar = _f64(base.alphas_cumprod)[[0, 25, 50, 75]]
  # The re-derived betas reproduce the original marginals at the kept steps.
  np.testing.assert_allclose(np.cumprod(1.0 - _f64(sched.betas)), kept_abar, rtol=1e-5)
  np.testing.assert_allclose(_f64(sched.alphas_cumprod), kept_abar, rtol=1e-6)
  np.testing.assert_allclose(_f64(sched.alphas_cumprod_prev), np.r_[1.0, kept_abar[:-1]],
                             rtol=1e-6)
  # Respacing composes: index 1 of "ddim2" of ddim4 is original step 50.
  np.testing.assert_array_equal(np.asarray(diffusion.respace(sched, [0, 2]).timestep_map),
                                [0, 50])


def test_space_timesteps_sections_and_errors():
  # 10 steps in two sections of 5: 2 steps over [0, 4] (stride 4), 3 over [5, 9] (stride 2).
  assert diffusion.space_timesteps(10, "2,3") == [0, 4, 5, 7, 9]
  assert diffusion.space_timesteps(100, "ddim10") == list(range(0, 100, 10))
  assert diffusion.space_timesteps(100, [75, 0, 50, 25]) == [0, 25, 50, 75]
  with pytest.raises(ValueError, match="ddim11"):  # strides 9 and 10 give 12 and 10 steps
    diffusion.space_timesteps(100, "ddim11")
  with pytest.raises(ValueError, match=r"\[0, 100\)"):
    diffusion.space_timesteps(100, [0, 100])
  for bad in ("ddimX", "ddim", "4 steps", ""):
    with pytest.raises(ValueError, match="expected 'ddimN', 'trailingN' or comma-separated"):
      diffusion.space_timesteps(100, bad)


def test_trailing_spacing_ends_at_the_last_step():
  # The "trailing" spacing of Lin et al. (diffusers' timestep_spacing="trailing"), in NumPy:
  # N points counted down from T by T / N, rounded, minus one.
  for t_steps, n in [(100, 1), (100, 3), (100, 4), (100, 7), (1000, 50), (10, 10)]:
    want = sorted((np.round(np.arange(t_steps, 0, -t_steps / n)) - 1).astype(int).tolist())
    got = diffusion.space_timesteps(t_steps, f"trailing{n}")
    assert got == want and got[-1] == t_steps - 1 and len(got) == n
  assert diffusion.space_timesteps(100, "trailing4") == [24, 49, 74, 99]
  sched = diffusion.respace(diffusion.make_schedule("squaredcos_cap_v2", T), "trailing1")
  np.testing.assert_array_equal(np.asarray(sched.timestep_map), [T - 1])
  for bad in ("trailing0", "trailing101"):
    with pytest.raises(ValueError, match="expected 1 to 100 steps"):
      diffusion.space_timesteps(100, bad)


@pytest.fixture(scope="module")
def setup():
  sched = diffusion.make_schedule("squaredcos_cap_v2", T)
  rng = np.random.default_rng(0)
  x0 = rng.standard_normal((5, 2, 3)).astype(np.float32)
  x_t = rng.standard_normal((5, 2, 3)).astype(np.float32)
  eps = rng.standard_normal((5, 2, 3)).astype(np.float32)
  t = np.array([0, 1, 37, 98, 99], np.int32)
  return sched, x0, x_t, eps, t


def _coefs(sched, t):
  b = _f64(sched.betas)[t][:, None, None]
  a = _f64(sched.alphas_cumprod)[t][:, None, None]
  ap = _f64(sched.alphas_cumprod_prev)[t][:, None, None]
  return b, a, ap


def test_q_sample_and_predict_x0(setup):
  sched, x0, _, eps, t = setup
  _, a, _ = _coefs(sched, t)
  x_t = diffusion.q_sample(sched, x0, t, eps)
  np.testing.assert_allclose(_f64(x_t), np.sqrt(a) * x0 + np.sqrt(1 - a) * eps, atol=1e-6)
  x0_hat = diffusion.predict_x0(sched, x_t, eps, t)
  x_t = _f64(x_t).astype(np.float32)
  ref = (x_t - np.sqrt(1 - a) * eps) / np.sqrt(a)
  # x_t - sqrt(1 - abar) eps cancels to ~sqrt(abar): float32 rounding of the inputs is
  # amplified by 1 / sqrt(abar) (~2000 at the last cosine step).
  tol = 4 * 2.0**-24 * (np.abs(x_t) + np.abs(eps)) / np.sqrt(a) + 1e-6
  assert np.all(np.abs(_f64(x0_hat) - ref) <= tol)


def test_ddpm_step_mean_and_variance(setup):
  sched, _, x_t, eps, t = setup
  b, a, ap = _coefs(sched, t)
  x0 = (x_t - np.sqrt(1 - a) * eps) / np.sqrt(a)
  mean = b * np.sqrt(ap) / (1 - a) * x0 + (1 - ap) * np.sqrt(1 - b) / (1 - a) * x_t
  var = b * (1 - ap) / (1 - a)
  got_mean, got_var = diffusion.posterior_mean_variance(
      sched, jnp.asarray(x0, jnp.float32), x_t, t)
  np.testing.assert_allclose(_f64(got_mean), mean, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(_f64(got_var)[:, 0, 0], var[:, 0, 0], rtol=1e-5, atol=1e-12)
  # The step draws its noise as jax.random.normal(rng, x_t.shape); none at index 0.
  rng = jax.random.key(1)
  z = _f64(jax.random.normal(rng, x_t.shape))
  nonzero = (t != 0)[:, None, None]
  step = diffusion.ddpm_step(sched, rng, x_t, eps, t)
  ref = mean + nonzero * np.sqrt(var) * z
  np.testing.assert_allclose(_f64(step)[:4], ref[:4], rtol=1e-5, atol=1e-5)
  # At index 99, x0 = (x_t - ...) / sqrt(abar) amplifies float32 rounding by ~2000.
  np.testing.assert_allclose(_f64(step)[4], ref[4], rtol=1e-4, atol=2e-3)
  # And statistically: many draws have the closed-form mean and variance (at index 37).
  keys = jax.random.split(jax.random.key(2), 4000)
  draws = _f64(jax.vmap(lambda k: diffusion.ddpm_step(sched, k, x_t[2], eps[2], t[2]))(keys))
  np.testing.assert_allclose(draws.mean(0), mean[2], atol=5 * np.sqrt(var[2, 0, 0] / 4000))
  np.testing.assert_allclose(draws.var(0), np.full((2, 3), var[2, 0, 0]), rtol=0.15)


def test_ddim_step(setup):
  sched, _, x_t, eps, t = setup
  sched = diffusion.respace(sched, "ddim4")
  t = np.array([0, 1, 2, 3, 3], np.int32)
  _, a, ap = _coefs(sched, t)
  x0 = (x_t - np.sqrt(1 - a) * eps) / np.sqrt(a)
  ref = np.sqrt(ap) * x0 + np.sqrt(1 - ap) * eps
  np.testing.assert_allclose(_f64(diffusion.ddim_step(sched, x_t, eps, t)), ref, rtol=1e-5,
                             atol=1e-5)
  eta, rng = 0.7, jax.random.key(3)
  sigma = eta * np.sqrt((1 - ap) / (1 - a)) * np.sqrt(1 - a / ap)
  z = _f64(jax.random.normal(rng, x_t.shape))
  ref = np.sqrt(ap) * x0 + np.sqrt(1 - ap - sigma**2) * eps + sigma * z
  got = diffusion.ddim_step(sched, x_t, eps, t, eta=eta, rng=rng)
  np.testing.assert_allclose(_f64(got), ref, rtol=1e-5, atol=1e-5)
  # vmap over examples with scalar t gives the batched result.
  vm = jax.vmap(lambda x, e, i: diffusion.ddim_step(sched, x, e, i))(x_t, eps, t)
  np.testing.assert_allclose(_f64(vm), _f64(diffusion.ddim_step(sched, x_t, eps, t)), atol=1e-6)
  with pytest.raises(ValueError, match="rng"):
    diffusion.ddim_step(sched, x_t, eps, t, eta=0.5)


def _oracle(base, x_star):
  """The exact eps of data concentrated at x_star, on the ORIGINAL timesteps of ``base``."""
  abar = base.alphas_cumprod

  def eps_fn(x_t, model_t):
    a = abar[model_t][:, None, None]
    return (x_t - jnp.sqrt(a) * x_star) / jnp.sqrt(1.0 - a)
  return eps_fn


@pytest.mark.parametrize("name", ["squaredcos_cap_v2", "linear"])
def test_sampling_recovers_a_point(name):
  base = diffusion.make_schedule(name, T)
  x_star = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (1, 2, 3)), jnp.float32)
  shape = (4, 2, 3)
  eps_fn = _oracle(base, x_star)
  ddim4 = diffusion.respace(base, "ddim4")
  run = jax.jit(lambda s, rng: diffusion.sample(s, eps_fn, rng, shape, "ddim"))
  out = run(ddim4, jax.random.key(0))
  np.testing.assert_allclose(_f64(out), np.broadcast_to(_f64(x_star), shape), atol=1e-5)
  out = jax.jit(lambda rng: diffusion.sample(base, eps_fn, rng, shape, "ddpm"))(jax.random.key(1))
  np.testing.assert_allclose(_f64(out), np.broadcast_to(_f64(x_star), shape), atol=1e-4)
  # Stochastic DDIM also ends on the point.
  out = diffusion.sample(ddim4, eps_fn, jax.random.key(2), shape, "ddim", eta=1.0)
  np.testing.assert_allclose(_f64(out), np.broadcast_to(_f64(x_star), shape), atol=1e-4)


def test_prediction_targets_and_their_inverses_closed_form():
  """x0 and v targets against float64 NumPy, and ``eps_from_output`` maps each target back to the
  noise that made ``x_t`` (v: Salimans & Ho 2022, eq. 10-11)."""
  sched = diffusion.make_schedule("squaredcos_cap_v2", T)
  rng = np.random.default_rng(3)
  x0 = rng.uniform(-1, 1, (5, 2, 3))
  eps = rng.normal(size=x0.shape)
  t = np.array([0, 10, 50, 75, 99])
  abar = np.cumprod(1.0 - _f64(sched.betas))[t][:, None, None]
  x_t = np.sqrt(abar) * x0 + np.sqrt(1.0 - abar) * eps
  v = np.sqrt(abar) * eps - np.sqrt(1.0 - abar) * x0
  args = [jnp.asarray(a, jnp.float32) for a in (x0, eps)] + [jnp.asarray(t, jnp.int32)]
  np.testing.assert_allclose(_f64(diffusion.training_target(sched, *args, "v")), v, atol=1e-6)
  np.testing.assert_array_equal(_f64(diffusion.training_target(sched, *args, "sample")),
                                _f64(args[0]))
  np.testing.assert_array_equal(_f64(diffusion.training_target(sched, *args, "epsilon")),
                                _f64(args[1]))
  xt32, t32 = jnp.asarray(x_t, jnp.float32), jnp.asarray(t, jnp.int32)
  for name, out, tol in (("epsilon", eps, 0), ("v", v, 1e-5), ("sample", x0, 1e-3)):
    got = _f64(diffusion.eps_from_output(sched, xt32, jnp.asarray(out, jnp.float32), t32, name))
    # x0 -> eps divides by sqrt(1 - abar_0) = 0.006: float32 rounding of x_t grows 160x there.
    np.testing.assert_allclose(got, eps, atol=tol, err_msg=name)
  with pytest.raises(ValueError, match=r"model.diffusion.prediction.*'noise'"):
    diffusion.training_target(sched, *args, "noise")


@pytest.mark.parametrize("prediction", ["sample", "v"])
def test_sampling_recovers_a_point_for_x0_and_v_models(prediction):
  """The exact x0 / v model of data concentrated at x_star: DDIM-4 and full DDPM end on it."""
  base = diffusion.make_schedule("squaredcos_cap_v2", T)
  x_star = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (1, 2, 3)), jnp.float32)
  shape = (4, 2, 3)
  eps_oracle = _oracle(base, x_star)

  def out_fn(x_t, model_t):
    if prediction == "sample":
      return jnp.broadcast_to(x_star, x_t.shape)
    a = base.alphas_cumprod[model_t][:, None, None]
    return jnp.sqrt(a) * eps_oracle(x_t, model_t) - jnp.sqrt(1.0 - a) * x_star

  for sched, sampler, tol in ((diffusion.respace(base, "ddim4"), "ddim", 1e-5),
                              (base, "ddpm", 1e-4)):
    out = jax.jit(lambda rng, s=sched, m=sampler: diffusion.sample(
        s, out_fn, rng, shape, m, prediction=prediction))(jax.random.key(0))
    np.testing.assert_allclose(_f64(out), np.broadcast_to(_f64(x_star), shape), atol=tol,
                               err_msg=sampler)


def test_sample_calls_model_with_original_timesteps_and_clips():
  base = diffusion.make_schedule("squaredcos_cap_v2", T)
  seen = []

  def eps_fn(x_t, model_t):
    jax.debug.callback(lambda v: seen.append(np.asarray(v)), model_t)
    return jnp.zeros_like(x_t)

  x_T = jnp.full((2, 1, 3), 3.0)
  out = diffusion.sample(diffusion.respace(base, "ddim4"), eps_fn, jax.random.key(0), (2, 1, 3),
                         x_T=x_T, clip_x0=1.0)
  jax.effects_barrier()
  assert [int(v[0]) for v in seen] == [75, 50, 25, 0] and all(v.shape == (2,) for v in seen)
  assert all(v.dtype == np.int32 for v in seen)
  # eps = 0 predicts x0 = x_T / sqrt(abar) > 1: clipped to 1 at every step, so the output is 1.
  np.testing.assert_allclose(_f64(out), 1.0, atol=1e-6)
  with pytest.raises(ValueError, match="x_T"):
    diffusion.sample(base, eps_fn, jax.random.key(0), (2, 1, 3), x_T=jnp.zeros((2, 3)))
  assert math.isfinite(float(jnp.sum(out)))


@pytest.mark.parametrize("clip", [0.0, 0.5])
def test_policy_sampler_takes_clip_x0_from_the_config(clip):
  """``model.diffusion.clip_x0`` reaches the policy's sampler (``fisjax.sampling``): with eps = 0
  the DDIM x0 estimate is ``x_t / sqrt(abar_t)``, so an unclipped chain from ``x_T ~ N(0, I)``
  ends on values beyond 0.5 and a clipped one stays inside [-clip, clip] (its last step
  returns the clipped estimate)."""
  import fisjax
  from fisjax import sampling

  c = fisjax.load_config("tiny", {"model.diffusion.clip_x0": clip,
                                  "model.diffusion.prediction": "epsilon"}).model
  zero_eps = lambda x_t, t: jnp.zeros_like(x_t)
  out = np.asarray(sampling.sample_chunk(c, zero_eps, jax.random.key(0), 64))
  assert out.shape == (64, c.action_chunk, c.action_dim)
  if clip:
    assert np.abs(out).max() <= clip + 1e-6
  else:
    assert np.abs(out).max() > 1.0
    bad = fisjax.load_config("tiny", {"model.diffusion.clip_x0": -1.0}).model
    with pytest.raises(ValueError, match=r"model.diffusion.clip_x0: expected a bound >= 0.*-1"):
      sampling.sample_chunk(bad, zero_eps, jax.random.key(0), 2)
