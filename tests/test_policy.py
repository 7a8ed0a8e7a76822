"""policy_fn: determinism, un-normalisation against NumPy, load_policy vs in-memory, bad input."""

from __future__ import annotations

import _policy_fixtures as pfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _model_testing import random_params

from fisjax.data import normalization
from fisjax.inference import policy as policy_lib
from fisjax.inference.runner import Runner


@pytest.fixture(scope="module")
def setup():
  config = pfx.policy_config()
  stats = pfx.norm_stats()
  pf = policy_lib.make_policy_fn(config, stats)
  params = random_params(config)  # non-trivial System 1 output (the action head is not zero)
  return {"config": config, "stats": stats, "pf": pf, "params": params,
          "jit": pfx.fast_jit(pf)}


def test_deterministic_for_a_fixed_rng(setup):
  c, pf, f = setup["config"].model, setup["pf"], setup["jit"]
  obs = pfx.robot_obs(c, 2, policy=pf)
  key = jax.random.PRNGKey(3)
  a1, aux1 = f(setup["params"], obs, key)
  a2, aux2 = f(setup["params"], obs, key)
  np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
  np.testing.assert_array_equal(np.asarray(aux1["latent"]), np.asarray(aux2["latent"]))
  a3, _ = f(setup["params"], obs, jax.random.PRNGKey(4))
  assert np.abs(np.asarray(a3) - np.asarray(a1))[..., :-1].max() > 1e-4  # the noise matters
  assert a1.shape == (2, c.action_chunk, c.action_dim) and a1.dtype == jnp.float32
  # Robot units: inside the data's [q01, q99] on normalised dims, gripper exactly 0 or 1.
  act = setup["stats"]["fisjax_sim"]["action"]
  a = np.asarray(a1)
  assert np.all(a[..., :6] >= np.array(act["q01"][:6]) - 1e-6)
  assert np.all(a[..., :6] <= np.array(act["q99"][:6]) + 1e-6)
  assert set(np.unique(a[..., 6])) <= {0.0, 1.0}
  # Reusing System 2's latent with the same key gives the same chunk without running it.
  a4, _ = f(setup["params"], obs, key, aux1)
  np.testing.assert_allclose(np.asarray(a4), a, rtol=1e-6, atol=1e-7)


def test_unbatched_obs(setup):
  c, pf = setup["config"].model, setup["pf"]
  obs = pfx.robot_obs(c, None, policy=pf)
  actions, aux = pfx.fast_jit(pf)(setup["params"], obs)
  assert actions.shape == (c.action_chunk, c.action_dim)
  assert aux["latent"].ndim == 2 and aux["latent_mask"].ndim == 1
  assert np.all(np.isfinite(np.asarray(actions)))


def test_unnormalisation_inverts_the_training_normalisation(setup):
  pf = setup["pf"]
  act = {k: np.asarray(v, np.float64) for k, v in setup["stats"]["fisjax_sim"]["action"].items()
         if k in ("q01", "q99")}
  rng = np.random.default_rng(1)
  raw = rng.uniform(act["q01"], act["q99"], (5, 3, 7))
  raw[..., 6] = rng.integers(0, 2, (5, 3))  # gripper 0/1, unnormalised in the data
  normalised = normalization.normalize(raw.astype(np.float32),
                                       setup["stats"]["fisjax_sim"]["action"])  # as training
  back = np.asarray(pf.postprocess(jnp.asarray(normalised)))
  np.testing.assert_allclose(back[..., :6], raw[..., :6], rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(back[..., 6], raw[..., 6])
  # The NumPy formula on model outputs, out of range ones clipped, the gripper thresholded.
  y = rng.uniform(-1.5, 1.5, (4, 7))
  y[:, 6] = [0.2, 0.5, 0.51, 0.9]
  expected = (np.clip(y[:, :6], -1, 1) + 1) / 2 * (act["q99"][:6] - act["q01"][:6]) \
      + act["q01"][:6]
  got = np.asarray(pf.postprocess(jnp.asarray(y, jnp.float32)))
  np.testing.assert_allclose(got[:, :6], expected, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(got[:, 6], [0.0, 0.0, 1.0, 1.0])


def test_min_max_statistics_unnormalise_to_the_datas_range(setup):
  """Statistics saying ``"bounds": "min_max"`` (``config.data.normalization``) un-normalise
  with min and max (NumPy formula), those without the key with q01/q99 as before; unknown
  bounds are an error naming them."""
  stats = normalization.with_bounds(setup["stats"]["fisjax_sim"], "min_max")
  pf = policy_lib.make_policy_fn(setup["config"], {"fisjax_sim": stats})
  assert pf.stats["action"]["bounds"] == "min_max" and setup["pf"].stats["action"]["bounds"] == (
      "q01_q99")
  lo, hi = (np.asarray(stats["action"][k], np.float64) for k in ("min", "max"))
  assert np.any(hi[:6] > np.asarray(stats["action"]["q99"])[:6])  # else min_max = q01_q99 here
  y = np.random.default_rng(3).uniform(-1.5, 1.5, (4, 7))
  got = np.asarray(pf.postprocess(jnp.asarray(y, jnp.float32)))
  np.testing.assert_allclose(got[:, :6], (np.clip(y[:, :6], -1, 1) + 1) / 2 * (hi - lo)[:6]
                             + lo[:6], rtol=1e-5, atol=1e-6)
  bad = {"fisjax_sim": {**stats, "action": {**stats["action"], "bounds": "std"}}}
  with pytest.raises(ValueError, match=r"norm_stats\['action'\]: bounds 'std'; expected one of"):
    policy_lib.make_policy_fn(setup["config"], bad)


def test_state_normalised_as_in_training(setup):
  c, pf = setup["config"].model, setup["pf"]
  obs = pfx.robot_obs(c, 3, policy=pf)
  st = setup["stats"]["fisjax_sim"]["state"]
  lo, hi = np.asarray(st["q01"], np.float64), np.asarray(st["q99"], np.float64)
  x = obs["state"].astype(np.float64)
  expected = np.where(np.arange(7) < 6, np.clip(2 * (x - lo) / (hi - lo) - 1, -1, 1), x)
  got = np.asarray(pf.model_obs(obs)["state"])
  np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_depth_becomes_a_world_cloud(setup):
  c, pf = setup["config"].model, setup["pf"]
  rng = np.random.default_rng(2)
  depth = rng.uniform(0.5, 1.5, (2, 6, 5)).astype(np.float32)
  depth[:, 0] = 0.0  # no surface: never sampled
  k = np.array([[4.0, 0, 2.5], [0, 4.0, 3.0], [0, 0, 1]], np.float32)
  pose = np.eye(4, dtype=np.float32)
  pose[:3, 3] = [0.1, -0.2, 0.9]
  pose[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
  obs = pfx.robot_obs(c, 2, policy=pf)
  del obs["point_cloud"]
  obs.update(depth={"front": depth}, intrinsics={"front": np.stack([k, k])},
             extrinsics={"front": np.stack([pose, pose])})
  assert pf.check_obs(obs)
  cloud = np.asarray(pf.model_obs(obs, jax.random.PRNGKey(0))["point_cloud"])
  assert cloud.shape == (2, c.pointcloud.num_points, 3)
  for b in range(2):  # every point back-projects a valid pixel (independent NumPy)
    v, u = np.nonzero(depth[b] > 0)
    z = depth[b][v, u]
    cam = np.stack([(u + 0.5 - 2.5) / 4.0 * z, (v + 0.5 - 3.0) / 4.0 * z, z], -1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    d = np.linalg.norm(cloud[b][:, None] - world[None], axis=-1).min(axis=1)
    assert d.max() < 1e-5


@pytest.mark.slow
def test_load_policy_gives_the_in_memory_actions(trained_run):
  """A real run's workdir (real loss, RLDS loader, orbax) restores to the trainer's own params,
  config and the data's statistics, so its policy acts exactly as the in-memory one."""
  import _data_fixtures as dfx
  restored = policy_lib.load_policy(trained_run["workdir"])
  params, config, stats = restored  # unpacks as (params, config, norm_stats)
  assert restored.step == 2 and restored.path.endswith("checkpoints/2")
  assert config.model.to_dict() == trained_run["config"].model.to_dict()
  for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(trained_run["params"])):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # The statistics are those of the dataset's actions and states (independent NumPy).
  c = config.model
  episodes = [dfx.sim_episode(i, c.image_size, c.pointcloud.num_points)["steps"]
              for i in range(pfx.RUN_EPISODES)]  # the run's dataset (pfx.real_run)
  mask = np.arange(7) < 6
  for part, values in (("action", [e["action"] for e in episodes]),
                       ("state", [e["observation"]["state"] for e in episodes])):
    values = np.concatenate(values).astype(np.float64)
    np.testing.assert_allclose(np.asarray(stats[pfx.DATASET][part]["q01"])[mask],
                               np.quantile(values, 0.01, axis=0)[mask], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(stats[pfx.DATASET][part]["q99"])[mask],
                               np.quantile(values, 0.99, axis=0)[mask], rtol=1e-4, atol=1e-5)
  # Same actions: the in-memory params and config with the data's statistics vs the restore.
  mine_fn = policy_lib.make_policy_fn(trained_run["config"], stats)
  obs = pfx.robot_obs(c, 2, seed=5, policy=mine_fn)
  key = jax.random.PRNGKey(7)
  mine, _ = pfx.fast_jit(mine_fn)(trained_run["params"], obs, key)
  theirs, _ = pfx.fast_jit(restored.policy_fn())(params, obs, key)
  np.testing.assert_array_equal(np.asarray(mine), np.asarray(theirs))
  # The step directory itself works too.
  again = policy_lib.load_policy(restored.path)
  assert again.step == 2
  with pytest.raises(FileNotFoundError):
    policy_lib.load_policy(trained_run["workdir"] + "_missing")


def test_from_sim_obs():
  sim_obs = {"image": np.zeros((2, 8, 8, 3), np.uint8), "image_wrist": np.ones((2, 8, 8, 3),
                                                                               np.uint8),
             "depth": np.zeros((2, 8, 8), np.float32), "point_cloud": np.zeros((2, 4, 3)),
             "state": np.zeros((2, 7), np.float32), "joint_pos": np.zeros((2, 9))}
  prompt = {"tokens": np.zeros((2, 5), np.int32), "token_mask": np.ones((2, 5), bool)}
  obs = policy_lib.from_sim_obs(sim_obs, prompt, ("front", "wrist"))
  assert obs["images"]["front"] is sim_obs["image"]
  assert obs["images"]["wrist"] is sim_obs["image_wrist"]
  assert obs["point_cloud"] is sim_obs["point_cloud"] and obs["tokens"] is prompt["tokens"]
  with pytest.raises(ValueError, match="image_side"):
    policy_lib.from_sim_obs(sim_obs, prompt, ("front", "side"))


# --- bad input: a clear error naming the key, expected vs received; no action -----------------


def _bad(setup, mutate):
  c, pf = setup["config"].model, setup["pf"]
  obs = pfx.robot_obs(c, 2, policy=pf)
  mutate(obs)
  return obs


@pytest.mark.parametrize("mutate, message", [
    (lambda o: o["images"].pop("front"),
     r"obs\['images'\]\['front'\]: missing camera, expected \[B, 16, 16, 3\] uint8"),
    (lambda o: o["images"].update(front=np.zeros((2, 32, 32, 3), np.uint8)),
     r"obs\['images'\]\['front'\]: expected \[B, 16, 16, 3\] uint8 .*got \[2, 32, 32, 3\] uint8"),
    (lambda o: o["images"].update(front=np.zeros((2, 16, 16, 3), np.float32)),
     r"obs\['images'\]\['front'\]: expected \[B, 16, 16, 3\] uint8 .*got \[2, 16, 16, 3\] "
     r"float32"),
    (lambda o: o["state"].__setitem__((1, 2), np.nan),
     r"obs\['state'\]: 1 non-finite values .*no action"),
    (lambda o: o.update(state=np.zeros((2, 6), np.float32)),
     r"obs\['state'\]: expected \[B, 7\] float32 .*got \[2, 6\] float32"),
    (lambda o: o.update(state=np.zeros((3, 7), np.float32)),
     r"obs\['state'\]: expected \[B, 7\] float32 \(batch 2 from obs\['tokens'\]\), got \[3, 7\]"),
    (lambda o: o["point_cloud"].__setitem__((0, 0, 0), np.inf),
     r"obs\['point_cloud'\]: 1 non-finite"),
    (lambda o: o.pop("point_cloud"), r"obs\['point_cloud'\]: missing"),
    (lambda o: o.pop("tokens"), r"obs\['tokens'\]: missing, .*policy_fn.tokenize"),
    (lambda o: o["tokens"].__setitem__((1, 3), 99999),
     r"obs\['tokens'\]: 1 ids outside the vocabulary \[0, \d+\) .*e.g. 99999"),
    (lambda o: o["tokens"].__setitem__((0, 0), -1), r"obs\['tokens'\]: 1 ids outside"),
    (lambda o: o.update(images=np.zeros((2, 16, 16, 3), np.uint8)),
     r"obs\['images'\]: expected a dict \{camera"),
])
def test_bad_input_is_a_clear_error(setup, mutate, message):
  obs = _bad(setup, mutate)
  with pytest.raises(ValueError, match=message):
    setup["pf"](setup["params"], obs)
  with pytest.raises(ValueError, match=message):
    setup["pf"].check_obs(obs)


def test_bad_shapes_are_caught_under_jit_too(setup):
  obs = _bad(setup, lambda o: o["images"].update(front=np.zeros((2, 8, 8, 3), np.uint8)))
  with pytest.raises(ValueError, match=r"obs\['images'\]\['front'\]"):
    jax.jit(setup["pf"])(setup["params"], obs)


def test_a_nan_obs_under_jit_gives_the_safe_action_and_a_flag(setup):
  """Under jit values cannot be checked: a NaN state or cloud reaches the model, and its
  non-finite chunk leaves the policy as the documented hold (PolicyFn.hold_if_not_finite): zero
  deltas, the gripper the state's (binarised), aux["unsafe_action"] set for that element only."""
  c, pf, f = setup["config"].model, setup["pf"], setup["jit"]
  obs = pfx.robot_obs(c, 2, policy=pf)
  key = jax.random.PRNGKey(3)
  clean, aux = f(setup["params"], obs, key)
  np.testing.assert_array_equal(np.asarray(aux["unsafe_action"]), [False, False])
  for name, mutate, bad in (("state", lambda o: o["state"].__setitem__((1, 0), np.nan), 1),
                            ("cloud", lambda o: o["point_cloud"].__setitem__((0, 5), np.nan), 0)):
    nan_obs = pfx.robot_obs(c, 2, policy=pf)
    mutate(nan_obs)
    actions, aux = f(setup["params"], nan_obs, key)
    actions = np.asarray(actions)
    assert np.all(np.isfinite(actions)), name
    np.testing.assert_array_equal(np.asarray(aux["unsafe_action"]), [bad == 0, bad == 1])
    gripper = float(obs["state"][bad, -1] > 0.5)
    hold = np.tile(np.array([0, 0, 0, 0, 0, 0, gripper], np.float32), (c.action_chunk, 1))
    np.testing.assert_array_equal(actions[bad], hold, err_msg=name)
    np.testing.assert_allclose(actions[1 - bad], np.asarray(clean)[1 - bad], atol=1e-6)


def test_safe_action_rules_in_both_translation_modes(setup):
  """hold_if_not_finite's gripper: the state's where finite, else the model's own, else open;
  zero deltas also where absolute targets are turned into offsets from a NaN state."""
  config = setup["config"].copy_and_resolve_references()
  config.model.action_translation = "absolute"
  pf_abs = policy_lib.make_policy_fn(config, setup["stats"])
  y = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 2, 7)), jnp.float32)  # [B, H, A]
  state = np.array([[0.4, 0.0, 0.3, 0, 0, 0, 0.9],       # finite: not held
                    [np.nan, 0.0, 0.3, 0, 0, 0, 0.2],    # NaN position: held, gripper 0
                    [0.4, 0.0, 0.3, 0, 0, 0, np.nan]], np.float32)  # NaN gripper reading
  out, unsafe = pf_abs.postprocess(y, state, return_unsafe=True)
  out, unsafe = np.asarray(out), np.asarray(unsafe)
  np.testing.assert_array_equal(unsafe, [[False, False], [True, True], [False, False]])
  np.testing.assert_array_equal(out[1], [[0, 0, 0, 0, 0, 0, 0.0]] * 2)
  assert np.all(np.isfinite(out))
  # A NaN model output (relative mode): the state's gripper, else the model's, else open.
  raw = np.asarray(y).copy()
  raw[0, :, 0] = np.nan  # a NaN translation, finite gripper output
  raw[1, :, 6] = np.nan  # a NaN gripper output
  relative = setup["pf"]
  own = np.asarray(relative.postprocess(jnp.asarray(np.asarray(y))))[..., 6]
  with_state = np.asarray(relative.postprocess(jnp.asarray(raw), state))
  np.testing.assert_array_equal(with_state[0], [[0, 0, 0, 0, 0, 0, 1.0]] * 2)  # state 0.9
  np.testing.assert_array_equal(with_state[1], [[0, 0, 0, 0, 0, 0, 0.0]] * 2)  # state 0.2
  without = np.asarray(relative.postprocess(jnp.asarray(raw)))
  np.testing.assert_array_equal(without[0, :, 6], own[0])  # the model's own gripper
  np.testing.assert_array_equal(without[1, :, 6], [1.0, 1.0])  # nothing known: open
  np.testing.assert_array_equal(without[:2, :, :6], np.zeros((2, 2, 6)))
  np.testing.assert_array_equal(without[2], np.asarray(relative.postprocess(y))[2])


def test_runner_sends_no_action_for_a_bad_obs(setup):
  c, pf = setup["config"].model, setup["pf"]
  runner = Runner(pf, setup["params"])
  runner.reset("close the box")
  obs = pfx.robot_obs(c, None)
  obs["state"][0] = np.nan
  with pytest.raises(ValueError, match=r"obs\['state'\]: 1 non-finite"):
    runner.act(obs)
  assert runner.log == []
  with pytest.raises(ValueError, match="several datasets"):
    policy_lib.make_policy_fn(setup["config"], {"a": setup["stats"]["fisjax_sim"],
                                                "b": setup["stats"]["fisjax_sim"]})


def test_absolute_targets_leave_the_policy_as_offsets(setup):
  """The same params and obs with ``action_translation="absolute"``: the chunk's translation
  is the relative config's un-normalised output turned into offsets, the first from the
  observed state, each later one from the target before it; the state is required then."""
  config = setup["config"].copy_and_resolve_references()
  config.model.action_translation = "absolute"
  pf_abs = policy_lib.make_policy_fn(config, setup["stats"])
  c = config.model
  obs = pfx.robot_obs(c, 2, policy=pf_abs)
  key = jax.random.PRNGKey(5)
  targets, _ = setup["jit"](setup["params"], obs, key)  # the same model output, un-normalised
  offsets, _ = pfx.fast_jit(pf_abs)(setup["params"], obs, key)
  targets, offsets = np.asarray(targets, np.float64), np.asarray(offsets, np.float64)
  assert c.action_chunk == 2
  state = obs["state"].astype(np.float64)
  np.testing.assert_allclose(offsets[:, 0, :3], targets[:, 0, :3] - state[:, :3], atol=1e-6)
  np.testing.assert_allclose(offsets[:, 1, :3], targets[:, 1, :3] - targets[:, 0, :3],
                             atol=1e-6)
  # Rotation and gripper pass through (to float32 rounding: two programs, fused differently).
  np.testing.assert_allclose(offsets[..., 3:], targets[..., 3:], rtol=0, atol=1e-6)
  y = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (2, 7)), jnp.float32)
  one = np.asarray(pf_abs.postprocess(y, obs["state"]), np.float64)  # one action: from the state
  np.testing.assert_allclose(one[:, :3], np.asarray(setup["pf"].postprocess(y))[:, :3]
                             - state[:, :3], atol=1e-6)
  del obs["state"]
  config.model.system1_inputs = ("image", "point_cloud")  # read by no system: still required
  with pytest.raises(ValueError, match=r"obs\['state'\]: missing"):
    policy_lib.make_policy_fn(config, setup["stats"]).check_obs(obs)
  with pytest.raises(ValueError, match="robot state is needed"):
    pf_abs.postprocess(jnp.zeros((2, 7)))
