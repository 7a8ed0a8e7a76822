"""What fisjax promises about a run (docs/design.md, "What fisjax promises about your runs"),
each case as a hostile user meets it on a small trained toy run (tests/training_toy.py): a
resume with a changed config is refused and changes nothing, a policy-only export is no resume
target, a damaged checkpoint is moved aside (never deleted) and metrics.jsonl is only appended
to, a second trainer on a workdir stops at once naming the first, and inference loading falls
back past a damaged latest checkpoint."""

from __future__ import annotations

import glob
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
import training_toy as toy

import fisjax
from fisjax.inference import policy as policy_lib
from fisjax.training import checkpoint, guard, logger, trainer


def _train(config, workdir, init_fn=toy.init_fn, **kwargs):
  return trainer.train(config, str(workdir), init_fn=init_fn, loss_fn=toy.loss_fn,
                       loader=toy.ToyLoader(config.data.batch_size), progress=False, **kwargs)


def _snapshot(workdir) -> dict[str, str]:
  """``{relative path: sha1}`` of every file under ``workdir`` but the lock files."""
  out = {}
  for d, _, files in os.walk(workdir):
    for f in files:
      path = os.path.join(d, f)
      rel = os.path.relpath(path, workdir)
      if not rel.startswith("lock" + os.sep):
        with open(path, "rb") as fh:
          out[rel] = hashlib.sha1(fh.read()).hexdigest()
  return out


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
  """A toy run of 4 steps with checkpoints 2 and 4 (copy it before changing it)."""
  workdir = tmp_path_factory.mktemp("toy_run") / "run"
  _train(toy.toy_config(steps=4), workdir)
  return str(workdir)


def _copy(toy_run, tmp_path) -> str:
  target = str(tmp_path / "run")
  shutil.copytree(toy_run, target, ignore=shutil.ignore_patterns("lock"))
  return target


def test_changed_config_and_export_are_refused_and_change_nothing(toy_run, tmp_path):
  run = _copy(toy_run, tmp_path)
  before = _snapshot(run)
  # The command: train.steps (safe) with train.ema_decay and a model size (not safe).
  config = toy.toy_config(steps=6, ema_decay=0.999)
  config.model.llm.width = 128
  with pytest.raises(guard.WorkdirError) as e:
    _train(config, run)
  message = str(e.value)
  assert f"cannot resume {run}/checkpoints/4 with a changed config" in message
  assert "train.ema_decay: saved 0.9, requested 0.999" in message
  assert "model.llm.width: saved " in message and "requested 128" in message
  assert "train.steps" not in message.split("Only these keys")[0]  # safe: not listed as a change
  assert "Only these keys may change on resume: train.steps," in message
  assert _snapshot(run) == before  # nothing moved, nothing truncated
  assert not os.path.exists(os.path.join(run, "checkpoints_corrupted"))

  # The same config but a model of other shapes (e.g. code changed): refused, not "corrupt".
  def wider(config, rng):
    params = toy.init_fn(config, rng)
    params["norm"]["scale"] = np.ones((toy.HIDDEN + 1,), np.float32)
    return params
  with pytest.raises(checkpoint.NotResumableError, match=r"\['norm'\]\['scale'\] has shape "
                     r"\(64,\), this config's \(65,\)"):
    _train(toy.toy_config(steps=4), run, init_fn=wider)
  assert _snapshot(run) == before

  # A policy-only export is read by eval.py and load_policy, but is no resume target.
  export = str(tmp_path / "export")
  checkpoint.export_for_inference(run, export)
  exported = _snapshot(export)
  with pytest.raises(checkpoint.NotResumableError, match="is a policy-only export"):
    _train(toy.toy_config(steps=6), export)
  assert _snapshot(export) == exported

  # Safe changes resume: two more steps, and metrics.jsonl keeps its records and marks the resume.
  old_metrics = open(os.path.join(run, "metrics.jsonl")).read()
  out = _train(toy.toy_config(steps=6, log_every=2, keep_checkpoints=5), run)
  assert out["start_step"] == 4 and out["step"] == 6
  assert open(os.path.join(run, "metrics.jsonl")).read().startswith(old_metrics)
  raw = logger.read_metrics(run, raw=True)
  assert [r.get("event") for r in raw] == [None] * 4 + ["resume", None]
  assert [r["step"] for r in logger.read_metrics(run)] == [1, 2, 3, 4, 6]


def test_damaged_checkpoint_is_moved_aside_and_metrics_kept(toy_run, tmp_path):
  run = _copy(toy_run, tmp_path)
  # A run that died after step 4's records but whose checkpoint 4 is damaged (its state's
  # metadata deleted): resume falls back to 2, keeps every file of 4, and appends to the metrics.
  os.remove(os.path.join(run, "checkpoints", "4", "state", "_METADATA"))
  damaged = _snapshot(os.path.join(run, "checkpoints", "4"))
  metrics = open(os.path.join(run, "metrics.jsonl")).read()
  with pytest.warns(UserWarning, match=rf"checkpoint {run}/checkpoints/4 is corrupted"):
    out = _train(toy.toy_config(steps=4), run)
  assert out["start_step"] == 2 and out["step"] == 4
  moved = glob.glob(os.path.join(run, "checkpoints_corrupted", "4.*"))
  assert len(moved) == 1 and _snapshot(moved[0]) == damaged
  assert open(os.path.join(run, "metrics.jsonl")).read().startswith(metrics)
  steps = [r["step"] for r in logger.read_metrics(run)]
  assert steps == [1, 2, 3, 4]  # the redone steps replace the dead run's in the history
  assert [r["step"] for r in logger.read_metrics(run, raw=True)] == [1, 2, 3, 4, 2, 3, 4]


def test_second_trainer_stops_at_once_naming_the_holder_and_sigkill_frees_the_lock(tmp_path):
  run = str(tmp_path / "run")
  holder = subprocess.Popen(
      [sys.executable, "-c", "import sys, time; from fisjax.training import guard; "
       "guard.WorkdirLock(sys.argv[1], 0).acquire(); print('locked', flush=True); time.sleep(600)",
       run], cwd=toy.ROOT, stdout=subprocess.PIPE, text=True,
      env={**os.environ, "PYTHONPATH": toy.ROOT})
  try:
    assert holder.stdout.readline().strip() == "locked"
    # A second train.py exits at once (before the config's dataset is even looked at).
    second = subprocess.run(
        [sys.executable, "train.py", "--config", "configs/tiny.py", "--workdir", run],
        cwd=toy.ROOT, capture_output=True, text=True, timeout=120)
    assert second.returncode == 1, second.stdout + second.stderr
    assert (f"train.py: WorkdirError: workdir {run} is in use by pid {holder.pid} on host "
            f"{socket.gethostname()}") in second.stderr
    assert "Traceback" not in second.stderr
    with pytest.raises(guard.WorkdirError, match=f"in use by pid {holder.pid}"):
      _train(toy.toy_config(steps=2), run)
  finally:
    holder.send_signal(signal.SIGKILL)
    holder.wait()
  # The kernel released the killed holder's lock: no stale lock.
  assert _train(toy.toy_config(steps=2), run)["step"] == 2
  # The workdir is usable again right after, in this process too (the lock was released).
  with guard.WorkdirLock(run):
    pass


def test_inference_loading_falls_back_past_a_damaged_latest_checkpoint(toy_run, tmp_path):
  reference = checkpoint.load_for_inference(toy_run, step=2)
  for damage in ("truncate", "metadata"):
    run = _copy(toy_run, tmp_path / damage)
    if damage == "truncate":
      files = glob.glob(os.path.join(run, "checkpoints", "4", "state", "d", "*"))
      assert files
      for f in files:
        with open(f, "r+b") as fh:
          fh.truncate(8)
    else:
      os.remove(os.path.join(run, "checkpoints", "4", "state", "_METADATA"))
    before = _snapshot(run)
    with pytest.warns(UserWarning, match=rf"skipping checkpoint {run}/checkpoints/4: it cannot be "
                      r"read \(.+\); using step 2"):
      got = checkpoint.load_for_inference(run)
    assert got["step"] == 2
    for a, b in zip(jax.tree.leaves(got["params"]), jax.tree.leaves(reference["params"])):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(checkpoint.UnreadableCheckpointError,
                       match=rf"checkpoint step 4 \({run}/checkpoints/4\) cannot be read"):
      checkpoint.load_for_inference(run, step=4)
    with pytest.warns(UserWarning, match=rf"skipping checkpoint {run}/checkpoints/4"):
      assert policy_lib.load_policy(run).step == 2  # fisjax.load_policy and eval.py read so
    with pytest.raises(checkpoint.UnreadableCheckpointError, match="step 4 .* cannot be read"):
      policy_lib.load_policy(os.path.join(run, "checkpoints", "4"))
    assert _snapshot(run) == before  # loading never moves anything
  with pytest.raises(FileNotFoundError, match=r"no checkpoint step 3 .*steps: \[2, 4\]"):
    checkpoint.load_for_inference(toy_run, step=3)


# --- one-line errors instead of tracebacks (issue 26, item 6) ----------------------------------


class _NoDataLoader(toy.ToyLoader):
  """A loader that fails the test when read: config errors must come before any data."""

  def __next__(self):
    raise AssertionError("the data was read before the config was checked")


def test_bad_workdir_and_batch_settings_fail_before_any_data(tmp_path):
  a_file = tmp_path / "file"
  a_file.write_text("not a workdir")
  for workdir, message in ((a_file, r"--workdir .*/file is a file, expected a directory"),
                           (a_file / "run", r"--workdir .*/file/run cannot be created")):
    with pytest.raises(guard.WorkdirError, match=message):
      trainer.train(toy.toy_config(), str(workdir), init_fn=toy.init_fn, loss_fn=toy.loss_fn,
                    loader=_NoDataLoader(16), progress=False)
  assert a_file.read_text() == "not a workdir"
  for overrides, message in (
      ({"data.batch_size": 0}, r"config.data.batch_size must be an integer >= 1, got 0"),
      ({"train.grad_accum_steps": 3},
       r"config.data.batch_size=16 must be a multiple of config.train.grad_accum_steps=3")):
    config = toy.toy_config()
    fisjax.apply_overrides(config, overrides)
    with pytest.raises(trainer.ConfigError, match=message):
      trainer.train(config, str(tmp_path / "run"), init_fn=toy.init_fn, loss_fn=toy.loss_fn,
                    loader=_NoDataLoader(16), progress=False)


def test_unknown_config_key_is_one_line(tmp_path):
  proc = subprocess.run(
      [sys.executable, "train.py", "--config", "configs/tiny.py", "--workdir",
       str(tmp_path / "run"), "--config.train.stpes=802"],
      cwd=toy.ROOT, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 1
  assert proc.stderr.strip() == proc.stderr.strip().splitlines()[0]  # one line
  assert proc.stderr.startswith("train.py: unknown config key 'train.stpes' in "
                                "--config.train.stpes: 'train' has no key 'stpes' (did you "
                                "mean 'train.steps'?); valid keys there: adam_b1, ")
  assert not os.path.exists(tmp_path / "run")  # nothing made


def test_damaged_dataset_folders_are_named(tmp_path):
  import _data_fixtures as dfx

  from fisjax.data import rlds
  dfx.write_sim(str(tmp_path / "data"), num_episodes=2)
  (version_dir,) = glob.glob(str(tmp_path / "data" / "fisjax_sim" / "*"))
  (record,) = glob.glob(os.path.join(version_dir, "*.array_record*"))
  with open(record, "r+b") as f:  # a copy that did not finish
    f.truncate(os.path.getsize(record) // 2)
  source = rlds.RldsSource("fisjax_sim", str(tmp_path / "data"))
  with pytest.raises(rlds.DatasetError, match=rf"dataset 'fisjax_sim': episode 0 cannot be read "
                     rf"from {version_dir} .*damaged or truncated"):
    list(source.read(0, 2, ["steps/action"]))
  os.remove(os.path.join(version_dir, "features.json"))
  with pytest.raises(rlds.DatasetError, match=rf"{version_dir} has no features.json: the "
                     "dataset folder is incomplete"):
    rlds.RldsSource("fisjax_sim", str(tmp_path / "data"))
