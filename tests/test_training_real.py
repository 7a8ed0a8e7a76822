"""The real FiS model and the real RLDS loader through the trainer and `train.py`: 2 steps, stop,
resume (by `python train.py` on the same workdir) to 4 steps gives the params of 4 uninterrupted
steps; the run's logs and checkpoint contents are there."""

import glob
import os
import subprocess
import sys

import _data_fixtures as fx
import jax
import numpy as np
import pytest
import training_toy as toy

from fisjax.training import checkpoint, logger, trainer

# One config file for the in-process runs and for `train.py`: configs/tiny.py, shrunk so that
# its train step compiles in about a minute on 2 shared cores (once: the persistent compilation
# cache serves the other runs).
CONFIG_FILE = '''
import fisjax, ml_collections

def get_config():
  config = fisjax.load_config({tiny!r})
  fisjax.apply_overrides(config, {{
      "model.image_size": {image}, "model.pointcloud.num_points": {points},
      "model.action_chunk": 3, "model.llm.depth": 2, "model.s1_blocks": 1,
      "model.vision.siglip.depth": 2, "model.vision.dino.depth": 2,
      "model.diffusion.repeated_diffusion_steps": 2, "model.text.max_len": 48,
      "model.pointcloud.num_groups": (8, 4, 2), "model.pointcloud.group_size": (4, 4, 4),
      "data.batch_size": 4,
      "train.steps": 4, "train.warmup_steps": 1, "train.checkpoint_every": 2,
      "train.log_every": 1, "train.ema_decay": 0.5, "train.weight_decay": 0.01,
      "train.compilation_cache_dir": {cache!r}}})
  config.data.datasets = (ml_collections.ConfigDict(dict(
      name="fisjax_sim", data_dir={data_dir!r}, weight=1.0, mapping="fisjax_sim", version="",
      split="train", image_size=None)),)
  return config
'''


@pytest.fixture(scope="module")
def config_file(tmp_path_factory):
  root = tmp_path_factory.mktemp("real")
  fx.write_sim(str(root / "data"))
  path = root / "config.py"
  path.write_text(CONFIG_FILE.format(
      tiny=os.path.join(toy.ROOT, "configs", "tiny.py"), image=fx.IMAGE, points=fx.POINTS,
      cache=toy.XLA_CACHE, data_dir=str(root / "data")))
  return str(path)


@pytest.mark.slow
def test_real_model_resume_through_train_py_is_exact(config_file, tmp_path):
  import fisjax
  config = fisjax.load_config(config_file)
  straight = trainer.train(config, str(tmp_path / "straight"), progress=False)
  first = trainer.train(config, str(tmp_path / "resumed"), until_step=2, progress=False)
  assert first["step"] == 2

  proc = subprocess.run(
      [sys.executable, os.path.join(toy.ROOT, "train.py"), "--config", config_file,
       "--workdir", str(tmp_path / "resumed")],
      cwd=toy.ROOT, capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
  assert f"resuming from {tmp_path}/resumed/checkpoints/2" in proc.stdout
  assert "fisjax train: step 4/4 (2 this run)" in proc.stdout

  resumed = checkpoint.load_for_inference(tmp_path / "resumed")
  assert resumed["step"] == 4
  diffs = jax.tree.map(lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))),
                       resumed["params"], straight["state"]["params"])
  assert max(jax.tree.leaves(diffs)) <= 1e-6
  ema = checkpoint.load_for_inference(tmp_path / "resumed", ema=True)["params"]
  for a, b in zip(jax.tree.leaves(ema), jax.tree.leaves(straight["state"]["ema_params"])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
  # The stats in the checkpoint are the data's (cached beside the dataset by fisjax.data).
  stats_file = glob.glob(os.path.join(os.path.dirname(config_file), "data", "fisjax_sim", "*",
                                      "fisjax_norm_stats.*.json"))
  assert stats_file and "fisjax_sim" in resumed["norm_stats"]
  assert resumed["config"]["model"]["llm"]["depth"] == 2

  records = logger.read_metrics(str(tmp_path / "resumed"))
  straight_records = logger.read_metrics(str(tmp_path / "straight"))
  # The file is appended to, with a marker where the second run resumed.
  raw = logger.read_metrics(str(tmp_path / "resumed"), raw=True)
  assert [r.get("event") for r in raw] == [None, None, "resume", None, None]
  assert raw[2]["step"] == 2
  assert [r["step"] for r in records] == [1, 2, 3, 4]
  np.testing.assert_allclose([r["loss"] for r in records], [r["loss"] for r in straight_records],
                             rtol=1e-6)
  assert records[-1]["l_fast"] > 0 and records[-1]["l_slow"] > 0
  np.testing.assert_allclose(records[-1]["loss"], records[-1]["l_fast"] + records[-1]["l_slow"],
                             rtol=1e-5)
  assert glob.glob(str(tmp_path / "resumed" / "events.out.tfevents.*"))
  assert os.path.getsize(tmp_path / "resumed" / "learning_curve.png") > 1000
