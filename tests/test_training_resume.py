"""Exact resume through the real trainer, checkpoint manager and data position; the NaN guard;
the run's logs (metrics.jsonl, TensorBoard events, learning curve)."""

import glob
import os

import jax
import numpy as np
import pytest
import training_toy as toy

import fisjax  # noqa: F401  (XLA flags)
from fisjax.training import checkpoint, logger, trainer


def _max_abs_diff(a, b):
  diffs = [float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
           for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))]
  assert jax.tree.structure(a) == jax.tree.structure(b)
  return max(diffs)


def _train(config, workdir, loader=None, **kwargs):
  loader = loader or toy.ToyLoader(config.data.batch_size)
  return trainer.train(config, str(workdir), init_fn=toy.init_fn, loss_fn=toy.loss_fn,
                       loader=loader, progress=False, **kwargs)


class _ForgetfulLoader(toy.ToyLoader):
  def restore(self, state):  # a loader that loses its position: resume must then differ
    del state


def test_resume_is_exact(tmp_path):
  config = toy.toy_config(steps=4, tensorboard=True)
  straight = _train(config, tmp_path / "straight")

  first = _train(config, tmp_path / "resumed", until_step=2)
  assert first["step"] == 2
  assert checkpoint.Checkpointer(tmp_path / "resumed", keep=3).all_steps() == [2]
  loader = toy.ToyLoader(config.data.batch_size)
  resumed = _train(config, tmp_path / "resumed", loader=loader)
  assert resumed["start_step"] == 2 and resumed["step"] == 4
  assert loader.position == 4  # the data position came back from the checkpoint

  # Everything in the state: params, Adam moments, EMA, step and rng.
  assert _max_abs_diff(straight["state"], resumed["state"]) <= 1e-6
  # The checkpoints on disk agree too, and hold the stats and the data position.
  ckpt = checkpoint.load_for_inference(tmp_path / "resumed")
  assert ckpt["step"] == 4
  assert _max_abs_diff(ckpt["params"], straight["state"]["params"]) <= 1e-6
  ema = checkpoint.load_for_inference(tmp_path / "resumed", ema=True)["params"]
  assert _max_abs_diff(ema, straight["state"]["ema_params"]) <= 1e-6
  assert _max_abs_diff(ema, ckpt["params"]) > 1e-4  # the EMA is not the params
  np.testing.assert_array_equal(ckpt["norm_stats"]["toy"]["action"]["q99"], np.ones(4))
  assert ckpt["config"]["train"]["steps"] == 4

  # The policy-only export: same params, stats and config, no optimizer state, smaller on disk.
  exported = checkpoint.export_for_inference(tmp_path / "resumed", tmp_path / "policy")
  again = checkpoint.load_for_inference(tmp_path / "policy")
  assert again["step"] == 4 and again["config"] == ckpt["config"]
  assert _max_abs_diff(again["params"], ckpt["params"]) == 0.0
  np.testing.assert_array_equal(again["norm_stats"]["toy"]["action"]["q99"], np.ones(4))
  def size(path):
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)
  assert size(exported) < 0.6 * size(tmp_path / "resumed" / "checkpoints" / "4")
  assert checkpoint.main(["--workdir", str(tmp_path / "resumed"), "--out",
                          str(tmp_path / "policy_ema"), "--ema"]) == 0
  assert _max_abs_diff(checkpoint.load_for_inference(tmp_path / "policy_ema")["params"],
                       ema) == 0.0
  with pytest.raises(SystemExit, match="already holds checkpoints"):
    checkpoint.main(["--workdir", str(tmp_path / "resumed"), "--out", str(tmp_path / "policy")])

  # A wall-clock limit (train.time_limit_s) past at the first log step: a checkpoint there and
  # a stop; the run that resumes it (no limit) ends where the straight run did.
  capped = _train(toy.toy_config(steps=4, tensorboard=True, time_limit_s=1e-9),
                  tmp_path / "capped")
  assert capped["stopped_early"] and capped["step"] == 1
  assert checkpoint.Checkpointer(tmp_path / "capped", keep=3).all_steps() == [1]
  with pytest.raises(trainer.ConfigError, match=r"train.time_limit_s must be .* got -1"):
    _train(toy.toy_config(time_limit_s=-1), tmp_path / "negative")
  uncapped = _train(config, tmp_path / "capped")
  assert uncapped["start_step"] == 1 and not uncapped["stopped_early"]
  assert _max_abs_diff(straight["state"], uncapped["state"]) <= 1e-6

  # Negative control: without the data position the resumed run sees other batches.
  _train(config, tmp_path / "forgetful", until_step=2)
  forgetful = _train(config, tmp_path / "forgetful",
                     loader=_ForgetfulLoader(config.data.batch_size))
  assert _max_abs_diff(straight["state"]["params"], forgetful["state"]["params"]) > 1e-4

  # Logs: one metrics record per step even across the restart, a plot, TensorBoard events.
  records = logger.read_metrics(str(tmp_path / "resumed"))
  straight_records = logger.read_metrics(str(tmp_path / "straight"))
  # The file is appended to, with a marker where the second run resumed.
  raw = logger.read_metrics(str(tmp_path / "resumed"), raw=True)
  assert [r.get("event") for r in raw] == [None, None, "resume", None, None]
  assert raw[2]["step"] == 2
  assert [r["step"] for r in records] == [1, 2, 3, 4]
  np.testing.assert_allclose([r["loss"] for r in records], [r["loss"] for r in straight_records],
                             rtol=1e-6)
  assert {"loss", "l_fast", "l_slow", "grad_norm", "lr", "steps_per_sec"} <= set(records[-1])
  assert os.path.getsize(tmp_path / "resumed" / "learning_curve.png") > 1000
  assert glob.glob(str(tmp_path / "straight" / "events.out.tfevents.*"))


def test_nan_guard_names_the_step_and_writes_no_checkpoint(tmp_path):
  # Batch 2 (0-based) holds a NaN: step 3 fails. Metrics are only looked at every 5 steps or at
  # a checkpoint (step 4), so the guard must still name step 3 and must not save step 4.
  config = toy.toy_config(steps=6, log_every=5, checkpoint_every=2)
  loader = toy.ToyLoader(config.data.batch_size, nan_at=2)
  with pytest.raises(trainer.NonFiniteError, match=r"step 3: non-finite \['grad_norm', 'l_fast'"):
    _train(config, tmp_path, loader=loader)
  assert checkpoint.Checkpointer(tmp_path, keep=3).all_steps() == [2]
  assert not glob.glob(str(tmp_path / "checkpoints" / "4*"))
