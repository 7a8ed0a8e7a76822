"""`python -m fisjax.data.stats`: per-dataset statistics (the loader's cached file) and the
pooled mixture's, against NumPy float64 on the whole data."""

import json
import os
import subprocess
import sys

import _data_fixtures as fx
import numpy as np
import training_toy as toy

CONFIG_FILE = '''
import sys
sys.path.insert(0, {tests!r})
import _data_fixtures as fx
import ml_collections

def get_config():
  config = fx.tiny_config({data_dir!r}, name="sim_a")
  config.data.datasets = (config.data.datasets[0],
                          ml_collections.ConfigDict(dict(config.data.datasets[0], name="sim_b",
                                                         weight=3.0)))
  return config
'''


def _numpy_stats(values: np.ndarray) -> dict:
  values = values.astype(np.float64)
  return {"q01": np.quantile(values, 0.01, axis=0), "q99": np.quantile(values, 0.99, axis=0),
          "mean": values.mean(0), "std": values.std(0)}


def _raw(num_episodes):
  episodes = [fx.sim_episode(i)["steps"] for i in range(num_episodes)]
  return (np.concatenate([e["action"] for e in episodes]),
          np.concatenate([e["observation"]["state"] for e in episodes]))


def test_stats_command_matches_numpy(tmp_path):
  fx.write_sim(tmp_path, "sim_a", num_episodes=5)
  fx.write_sim(tmp_path, "sim_b", num_episodes=8)
  config_file = tmp_path / "config.py"
  config_file.write_text(CONFIG_FILE.format(tests=os.path.dirname(__file__),
                                            data_dir=str(tmp_path)))
  out = tmp_path / "stats.json"
  proc = subprocess.run([sys.executable, "-m", "fisjax.data.stats", "--config",
                         str(config_file), "--out", str(out)], cwd=toy.ROOT,
                        capture_output=True, text=True, timeout=600,
                        env={**os.environ, "PYTHONPATH": toy.ROOT})
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "== sim_a (" in proc.stdout and "mixture (all steps pooled)" in proc.stdout
  result = json.loads(out.read_text())
  raw = {"sim_a": _raw(5), "sim_b": _raw(8)}
  pooled = tuple(np.concatenate([raw["sim_a"][k], raw["sim_b"][k]]) for k in range(2))
  for name, (action, state) in [*raw.items(), ("mixture", pooled)]:
    stats = result["mixture"] if name == "mixture" else result["datasets"][name]
    for part, values in (("action", action), ("state", state)):
      want = _numpy_stats(values)
      for key, value in want.items():
        np.testing.assert_allclose(stats[part][key], value, rtol=1e-6, atol=1e-6,
                                   err_msg=f"{name} {part} {key}")
      assert stats[part]["count"] == len(values)
    if name != "mixture":  # the very file the loader (train.py) reads on its next run
      cached = json.loads(next((tmp_path / name / "1.0.0").glob("fisjax_norm_stats.*.json"))
                          .read_text())
      for part in ("action", "state"):  # the cache holds the statistics, the config the bounds
        assert stats[part]["bounds"] == "q01_q99"
        assert cached[part] == {k: v for k, v in stats[part].items() if k != "bounds"}
