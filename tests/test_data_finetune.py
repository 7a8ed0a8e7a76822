"""configs/finetune_rlds.py and configs/finetune_lerobot.py (on the tiny model, ``:tiny``) train
2 steps through fisjax.training.trainer on the fake datasets of test_data_oxe.py (bridge_orig,
in its feature spec) and test_data_lerobot.py (written by lerobot's own writer)."""

import json
import os

import numpy as np
import pytest
import training_toy as toy

from fisjax.data import rlds_writer
from fisjax.training import checkpoint, trainer

# The tiny model shrunk as in tests/test_training_real.py (its train step compiles fast).
SHRINK = {
    "model.image_size": 16, "model.action_chunk": 3, "model.llm.depth": 2, "model.s1_blocks": 1,
    "model.vision.siglip.depth": 2, "model.vision.dino.depth": 2,
    "model.diffusion.repeated_diffusion_steps": 2, "model.text.max_len": 48,
    "data.batch_size": 2, "train.steps": 2, "train.warmup_steps": 1,
    "train.checkpoint_every": 2, "train.log_every": 1,
    "train.compilation_cache_dir": toy.XLA_CACHE,
}


def _train(config, workdir):
  import fisjax
  fisjax.apply_overrides(config, SHRINK)
  assert trainer.train(config, str(workdir), progress=False)["step"] == 2
  records = [json.loads(line) for line in open(workdir / "metrics.jsonl")]
  assert [r["step"] for r in records] == [1, 2]
  assert all(np.isfinite(r["loss"]) for r in records)


@pytest.mark.slow
def test_finetune_rlds_two_steps(tmp_path):
  import test_data_oxe as oxe_fakes

  import fisjax
  features, episode, _, _ = oxe_fakes.SPECS["bridge_orig"]()
  rlds_writer.write_rlds_dataset(tmp_path / "oxe", "bridge_orig",
                                 (episode(i) for i in range(3)), features)
  config = fisjax.load_config(os.path.join(toy.ROOT, "configs", "finetune_rlds.py:tiny"))
  config.data.datasets[0].data_dir = str(tmp_path / "oxe")
  _train(config, tmp_path / "run")
  stats = checkpoint.load_for_inference(tmp_path / "run")["norm_stats"]
  assert len(stats["bridge_orig"]["state"]["q01"]) == 8  # OpenVLA's state encoding


@pytest.mark.slow
def test_finetune_lerobot_two_steps(tmp_path):
  pytest.importorskip("lerobot", reason="test-only dependency (pyproject.toml, test extra)")
  import _lerobot_fixtures as lf

  import fisjax
  # An 8-D state, as the RLDS test's: the same train step, compiled once for both tests.
  lf.write(tmp_path / "lerobot" / "fisjax" / "test", num_episodes=3, cameras=("front",),
           state_dim=8)
  config = fisjax.load_config(os.path.join(toy.ROOT, "configs", "finetune_lerobot.py:tiny"))
  entry = config.data.datasets[0]
  entry.data_dir, entry.name = str(tmp_path / "lerobot"), "fisjax/test"
  config.model.state_dim = 8  # what the config reads from the dataset's meta/info.json
  _train(config, tmp_path / "run")
  stats = checkpoint.load_for_inference(tmp_path / "run")["norm_stats"]
  assert len(stats["fisjax/test"]["action"]["q99"]) == 7
