"""A trainer killed with SIGKILL in the middle of a checkpoint save resumes from the last complete
checkpoint and finishes with the params of an uninterrupted run; a corrupted latest checkpoint is
reported and the previous one used."""

import glob
import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest
import training_toy as toy

import fisjax  # noqa: F401  (XLA flags)
from fisjax.training import checkpoint, trainer

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "training_toy.py")


def _run(*args):
  return subprocess.run([sys.executable, SCRIPT, *args], cwd=toy.ROOT, capture_output=True,
                        text=True, timeout=300)


def _assert_same(a, b, tol=1e-6):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=tol)


@pytest.mark.slow
def test_sigkill_during_save_then_resume_and_corrupted_latest(tmp_path):
  workdir = str(tmp_path / "run")
  config = toy.toy_config(steps=6)
  reference = trainer.train(config, str(tmp_path / "reference"), init_fn=toy.init_fn,
                            loss_fn=toy.loss_fn, loader=toy.ToyLoader(16), progress=False)

  # 1. Killed while writing checkpoint 4 (after checkpoint 2 is complete).
  killed = _run("--workdir", workdir, "--steps", "6", "--kill_in_save", "4")
  assert killed.returncode == -signal.SIGKILL, killed.stdout + killed.stderr
  assert "KILLING during save of step 4" in killed.stdout
  entries = sorted(os.listdir(os.path.join(workdir, "checkpoints")))
  assert "2" in entries and "4" not in entries, entries
  assert any(e.startswith("4.orbax-checkpoint-tmp") for e in entries), entries  # a partial save

  # 2. Restarted: resumes from 2 (the partial 4 is ignored and cleaned up) and finishes.
  resumed = _run("--workdir", workdir, "--steps", "6")
  assert resumed.returncode == 0, resumed.stdout + resumed.stderr
  assert f"resuming from {workdir}/checkpoints/2" in resumed.stdout
  assert sorted(os.listdir(os.path.join(workdir, "checkpoints"))) == ["2", "4", "6"]
  _assert_same(toy.params_of(workdir), reference["state"]["params"])

  # 3. The latest checkpoint (6) is damaged after the fact: its array data are truncated.
  data_files = glob.glob(os.path.join(workdir, "checkpoints", "6", "state", "d", "*"))
  assert data_files
  for f in data_files:
    with open(f, "r+b") as fh:
      fh.truncate(8)
  with pytest.warns(UserWarning, match=rf"checkpoint {workdir}/checkpoints/6 is corrupted"):
    again = trainer.train(config, workdir, init_fn=toy.init_fn, loss_fn=toy.loss_fn,
                          loader=toy.ToyLoader(16), progress=False)
  assert again["start_step"] == 4 and again["step"] == 6
  _assert_same(again["state"]["params"], reference["state"]["params"])
  assert glob.glob(os.path.join(workdir, "checkpoints_corrupted", "6.*"))
  assert checkpoint.Checkpointer(workdir, keep=3).all_steps() == [2, 4, 6]
