"""The offline diagnostic (fisjax.eval.offline): where the action tokens are, and its numbers on
a real training run against the training loss's own metric and NumPy."""

from __future__ import annotations

import _policy_fixtures as pfx
import numpy as np
import pytest
from _model_testing import fast_jit

from fisjax import losses, tokenizers
from fisjax.data import normalization, pipeline
from fisjax.eval import offline
from fisjax.inference import policy as policy_lib


def test_action_token_positions_are_the_actions_of_build_prompt():
  """Positions found from the target mask alone hold exactly the encoded actions, with a plan
  before them and eos after; a sequence without action targets gives None."""
  c = pfx.policy_config(**{"model.text.max_len": 64}).model
  text, action = tokenizers.make_tokenizers(c)
  acts = np.random.default_rng(0).uniform(-1, 1, (2, c.action_dim))
  seq = tokenizers.build_prompt(text, action, "close the box", 64, plan="reach the lid",
                                actions=acts)
  pos = offline.action_token_positions(seq["target_mask"], acts.size)
  np.testing.assert_array_equal(seq["tokens"][pos], action.encode(acts).reshape(-1))
  assert seq["tokens"][pos[-1] + 1] == text.eos_id
  plan_only = tokenizers.build_prompt(text, action, "close the box", 64, plan="go")
  assert offline.action_token_positions(plan_only["target_mask"], acts.size) is None


def test_follow_slope_is_the_least_squares_slope():
  rng = np.random.default_rng(0)
  demo = rng.normal(size=(50, 3))
  pred = np.stack([0.3 * demo[:, 0] + 0.1 * rng.normal(size=50), rng.normal(size=50),
                   np.full(50, 2.0)], axis=1)
  demo[:, 2] = 5.0  # constant: no slope
  got = offline.follow_slope(pred, demo)
  for d in range(2):
    np.testing.assert_allclose(got[d], np.polyfit(demo[:, d], pred[:, d], 1)[0], rtol=1e-10)
  assert np.isnan(got[2])


def test_offline_cli_on_a_real_run_matches_the_training_metric_and_numpy(trained_run, tmp_path,
                                                                          monkeypatch):
  """The CLI on the run's own first batches writes its table, and its numbers hold: System 2's
  exact-token rate equals ``fis_loss``'s ``action_token_accuracy`` (a separate implementation
  of teacher-forced argmax), and the zero-action row's errors equal |demonstration| computed in
  NumPy from the loader's batches. The decoder of the decoded row: tests/test_model.py."""
  results = []

  def offline_errors(*args, **kwargs):  # the real one, compiled faster, its result kept
    results.append(real(*args, **{**kwargs, "jit": fast_jit}))
    return results[-1]

  real = offline.offline_errors
  monkeypatch.setattr(offline, "offline_errors", offline_errors)
  out = tmp_path / "offline.md"
  with pytest.raises(ValueError, match="batches: expected at least 1, got 0"):
    offline.main(["--workdir", trained_run["workdir"], "--batches", "0", "--out", str(out)])
  assert offline.main(["--workdir", trained_run["workdir"], "--batches", "2",
                       "--out", str(out)]) == 0
  text = out.read_text()
  assert "| system1 |" in text and "| never_moves |" in text and "step 2" in text
  result = results[-1]
  rows = {(r.head, r.group): r for r in result["errors"]}

  policy = policy_lib.load_policy(trained_run["workdir"])
  config = policy.config
  stats = policy_lib.resolve_norm_stats(policy.norm_stats)["action"]
  accuracy, demos = [], []
  with pipeline.make_train_loader(config, log=lambda _: None) as loader:
    for _, batch in zip(range(2), loader):
      _, metrics = fast_jit(lambda p, b: losses.fis_loss(p, config.model, b, np.uint32([0, 1])))(
          policy.params, batch)
      accuracy.append(float(metrics["action_token_accuracy"]))
      valid = np.asarray(batch["action_mask"], bool)
      demos.append(np.asarray(normalization.unnormalize(batch["actions"], stats))[valid])
  np.testing.assert_allclose(result["token_accuracy"], np.mean(accuracy), atol=1e-6)

  demo = np.concatenate(demos).astype(np.float64)
  zero = rows[("never_moves", "all")]
  assert zero.decisions == rows[("system1", "all")].decisions == len(demo)
  np.testing.assert_allclose(zero.abs_error[:6], np.abs(demo[:, :6]).mean(0), rtol=1e-5)
  assert zero.abs_error[6] == 0  # the gripper as demonstrated
  # A zero motion follows none of the demonstrated motion; the copied gripper all of it.
  np.testing.assert_allclose(zero.slope[:6][np.isfinite(zero.slope[:6])], 0.0, atol=1e-12)
  if np.var(demo[:, 6]) > 0:
    np.testing.assert_allclose(zero.slope[6], 1.0, rtol=1e-9)
  assert "follows, per dimension" in text and "| never_moves | " in text.split("follows")[1]
  np.testing.assert_allclose(zero.gap.translation_mm,
                             1e3 * np.linalg.norm(demo[:, :3], axis=1).mean(), rtol=1e-5)
  js = [g for h, g in rows if h == "system1" and g != "all"]
  assert js and sum(rows[("system1", g)].decisions for g in js) == len(demo)
  s1 = rows[("system1", "all")]
  assert np.all(np.isfinite(s1.abs_error)) and s1.gap is not None
  forced, decoded = rows[("system2_tokens", "teacher forced")], rows[("system2_tokens", "decoded")]
  assert decoded.decisions == forced.decisions > 0 and np.all(np.isfinite(decoded.abs_error))
  assert "| system2_tokens, decoded |" in text.split("follows")[1]


def test_offline_on_other_episodes_normalises_them_with_the_checkpoints_statistics(
    trained_run, tmp_path, monkeypatch):
  """``--data-dir``: episodes the run never saw (other actions, so other statistics of their
  own) are read with the checkpoint's statistics, and the tool's numbers are theirs: the
  zero-action row equals |demonstration| of the loader's first batch on them, in NumPy."""
  import _data_fixtures as dfx

  from fisjax.data import rlds_writer

  c = trained_run["config"].model
  heldout = str(tmp_path / "heldout")
  rlds_writer.write_rlds_dataset(
      heldout, pfx.DATASET, (dfx.sim_episode(i, c.image_size, c.pointcloud.num_points)
                             for i in range(pfx.RUN_EPISODES, pfx.RUN_EPISODES + 4)),
      rlds_writer.sim_features(image_size=c.image_size, num_points=c.pointcloud.num_points))
  policy = policy_lib.load_policy(trained_run["workdir"])
  config = offline._on_episodes(policy.config, heldout)
  assert [d.data_dir for d in config.data.datasets] == [heldout]
  assert policy.config.data.datasets[0].data_dir != heldout  # the policy's config is kept

  with pipeline.make_train_loader(config, log=lambda _: None) as own:
    own_stats = own.norm_stats[pfx.DATASET]["action"]
  ckpt = policy_lib.resolve_norm_stats(policy.norm_stats)["action"]
  assert not np.allclose(own_stats["q99"], ckpt["q99"])  # else the test could not tell them apart
  with pipeline.make_train_loader(config, log=lambda _: None,
                                  norm_stats=policy.norm_stats) as loader:
    np.testing.assert_array_equal(loader.norm_stats[pfx.DATASET]["action"]["q99"], ckpt["q99"])
    batch = next(iter(loader))
    valid = np.asarray(batch["action_mask"], bool)
    demo = np.asarray(normalization.unnormalize(batch["actions"], ckpt), np.float64)[valid]

  bad = {pfx.DATASET: {**policy.norm_stats[pfx.DATASET]}}
  bad[pfx.DATASET]["action"] = {**bad[pfx.DATASET]["action"],
                                "mask": [not m for m in ckpt["mask"]]}
  with pytest.raises(ValueError, match="the given norm_stats normalises action dimensions"):
    pipeline.make_train_loader(config, log=lambda _: None, norm_stats=bad)
  with pytest.raises(ValueError, match=r"no statistics for dataset\(s\) \['fisjax_sim'\]"):
    pipeline.make_train_loader(config, log=lambda _: None, norm_stats={"other": {}})

  results = []
  real = offline.offline_errors
  monkeypatch.setattr(offline, "offline_errors",
                      lambda *a, **k: results.append(real(*a, **{**k, "jit": fast_jit}))
                      or results[-1])
  out = tmp_path / "offline.md"
  with pytest.raises(ValueError, match="data_dir: expected a folder of episodes"):
    offline.main(["--workdir", trained_run["workdir"], "--data-dir", str(tmp_path / "none"),
                  "--out", str(out)])
  assert offline.main(["--workdir", trained_run["workdir"], "--data-dir", heldout,
                       "--batches", "1", "--out", str(out)]) == 0
  assert f"batches of the episodes in {heldout}" in out.read_text()
  zero = {(r.head, r.group): r for r in results[-1]["errors"]}[("never_moves", "all")]
  assert zero.decisions == len(demo)
  np.testing.assert_allclose(zero.abs_error[:6], np.abs(demo[:, :6]).mean(0), rtol=1e-5)
