"""RLDS on disk: our writer (array_record, atomic) and a plain tfds builder (tfrecord, bridge)."""

import json
import os
import subprocess
import sys

import _data_fixtures as fx
import ml_collections
import numpy as np
import pytest
import tensorflow_datasets as tfds

from fisjax.data import rlds, rlds_writer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIM_PATHS = ["steps/observation/image", "steps/observation/state", "steps/action",
             "steps/plan", "steps/language_instruction", "steps/observation/point_cloud",
             "episode_metadata/intrinsics"]


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
  data_dir = tmp_path_factory.mktemp("sim")
  fx.write_sim(data_dir, num_episodes=12, metadata={"made_by": "test"})
  return data_dir


@pytest.fixture(scope="module")
def bridge_dir(tmp_path_factory):
  data_dir = tmp_path_factory.mktemp("bridge")
  fx.write_bridge(data_dir)
  return data_dir


def test_writer_output_reads_back_with_plain_tfds(sim_dir):
  builder = tfds.builder_from_directory(str(sim_dir / "fisjax_sim" / "1.0.0"))
  assert builder.info.file_format.value == "array_record"
  assert builder.info.splits["train"].num_examples == 12
  assert builder.info.metadata["made_by"] == "test"
  source = builder.as_data_source("train")
  by_task = {}
  for k in range(12):
    episode = source[k]
    by_task.setdefault(episode["episode_metadata"]["task"], 0)
    by_task[episode["episode_metadata"]["task"]] += 1
    steps = [episode["steps"][s] for s in range(len(episode["steps"]))]
    i = int(steps[0]["action"][1])  # the episode index, written into the action
    assert len(steps) == fx.episode_length(i)
    want = fx.sim_episode(i)["steps"]
    for s, step in enumerate(steps):
      np.testing.assert_array_equal(step["observation"]["image"], want["observation"]["image"][s])
      np.testing.assert_array_equal(step["action"], want["action"][s])
      assert step["plan"] == f"plan {s}".encode()
      assert step["is_first"] == (s == 0) and step["is_last"] == (s == len(steps) - 1)
      assert step["is_terminal"] == step["is_last"] and step["discount"] == 1.0
  assert sorted(by_task.values()) == [4, 4, 4]


def test_array_record_write_and_read_need_no_tensorflow(tmp_path):
  code = ("import sys, _data_fixtures as fx; from fisjax.data import rlds; "
          f"fx.write_sim({str(tmp_path)!r}, num_episodes=3); "
          f"s = rlds.RldsSource('fisjax_sim', {str(tmp_path)!r}); "
          "list(s.read(0, 3, ['steps/observation/image', 'steps/action'])); "
          "print('tensorflow' in sys.modules)")
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]))
  out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       check=True).stdout
  assert out.strip().splitlines()[-1] == "False"


def test_source_reads_array_record_ranges(sim_dir):
  source = rlds.RldsSource("fisjax_sim", sim_dir)
  assert source.num_episodes == 12 and source.file_format == "array_record"
  episodes = list(source.read(3, 7, SIM_PATHS))
  assert len(episodes) == 4
  for episode in episodes:
    i = int(episode["steps/action"][0, 1])
    want = fx.sim_episode(i)
    np.testing.assert_array_equal(episode["steps/action"], want["steps"]["action"])
    np.testing.assert_array_equal(episode["steps/observation/point_cloud"],
                                  want["steps"]["observation"]["point_cloud"])
    assert episode["steps/plan"] == want["steps"]["plan"]
    assert episode["steps/language_instruction"] == [f"task {i % 3}"] * fx.episode_length(i)
    np.testing.assert_allclose(episode["episode_metadata/intrinsics"],
                               want["episode_metadata"]["intrinsics"])
  # Episode k is the k-th of the split in file order, whatever range reads it.
  whole = [int(e["steps/action"][0, 1]) for e in source.read(0, 12, ["steps/action"])]
  assert [int(e["steps/action"][0, 1]) for e in episodes] == whole[3:7]
  assert sorted(whole) == list(range(12))
  outside = r"dataset 'fisjax_sim': episodes \[12, 13\] outside \[0, 12\)"
  with pytest.raises(ValueError, match=outside):
    list(source.read_indices([11, 12, 13], ["steps/action"]))


def test_source_reads_tfrecord_bridge_layout(bridge_dir):
  source = rlds.RldsSource("bridge", bridge_dir)
  assert source.file_format == "tfrecord" and source.num_episodes == 9
  paths = ["steps/observation/image_0", "steps/observation/state", "steps/action",
           "steps/language_instruction", "episode_metadata/file_path"]
  whole = list(source.read(0, 9, paths))
  part = list(source.read(2, 5, paths))
  assert [e["episode_metadata/file_path"] for e in part] == [
      e["episode_metadata/file_path"] for e in whole[2:5]]
  seen = set()
  for episode in whole:
    i = int(episode["episode_metadata/file_path"][2:])
    seen.add(i)
    want = fx.bridge_episode(i)["steps"]
    assert episode["steps/action"].shape == (len(want), 7)
    np.testing.assert_array_equal(episode["steps/action"], [s["action"] for s in want])
    assert episode["steps/language_instruction"] == [f"put item {i}"] * len(want)
    image = episode["steps/observation/image_0"]
    assert image.shape == (len(want), 24, 24, 3) and image.dtype == np.uint8
    np.testing.assert_allclose(image[..., 1].mean(axis=(1, 2)), np.arange(len(want)), atol=3)
  assert seen == set(range(9))


def test_find_version_dir(sim_dir, bridge_dir):
  assert rlds.find_version_dir(sim_dir, "fisjax_sim").name == "1.0.0"
  assert rlds.find_version_dir(bridge_dir, "bridge", "0.1.0").name == "0.1.0"
  assert rlds.find_version_dir(bridge_dir, "bridge/0.1.0").name == "0.1.0"
  assert rlds.find_version_dir(sim_dir, "fisjax_sim", "9.9.9") is None
  assert rlds.find_version_dir(sim_dir, "nope") is None
  with pytest.raises(FileNotFoundError, match="nope.*holds.*fisjax_sim"):
    rlds.RldsSource("nope", sim_dir)


def test_entry_version_dir(sim_dir, bridge_dir):
  entry = ml_collections.ConfigDict({"name": "fisjax_sim", "data_dir": str(sim_dir), "version": ""})
  assert rlds.entry_version(entry) is None  # "" takes the highest version present
  assert rlds.entry_version_dir(entry).name == "1.0.0"
  entry.version = "9.9.9"
  assert rlds.entry_version(entry) == "9.9.9" and rlds.entry_version_dir(entry) is None
  bridge = {"name": "bridge", "data_dir": str(bridge_dir), "version": "0.1.0"}  # a plain dict too
  assert rlds.entry_version_dir(bridge).name == "0.1.0"


def test_interrupted_write_leaves_no_dataset(tmp_path):
  def episodes():
    yield fx.sim_episode(0)
    yield fx.sim_episode(1)
    raise KeyboardInterrupt  # the collector is killed mid-way

  with pytest.raises(KeyboardInterrupt):
    rlds_writer.write_rlds_dataset(tmp_path, "fisjax_sim", episodes(),
                                   rlds_writer.sim_features(fx.IMAGE, fx.POINTS))
  assert rlds.find_version_dir(tmp_path, "fisjax_sim") is None
  assert not (tmp_path / "fisjax_sim" / "1.0.0").exists()
  assert not [p for p in os.listdir(tmp_path) if p.startswith(".incomplete")]
  # A later complete run succeeds, and an existing dataset is not overwritten by accident.
  fx.write_sim(tmp_path, num_episodes=2)
  with pytest.raises(FileExistsError, match="overwrite=True"):
    fx.write_sim(tmp_path, num_episodes=2)
  fx.write_sim(tmp_path, num_episodes=3, overwrite=True)
  assert rlds.RldsSource("fisjax_sim", tmp_path).num_episodes == 3
  info = json.loads((tmp_path / "fisjax_sim" / "1.0.0" / "dataset_info.json").read_text())
  assert str(tmp_path) not in json.dumps(info)  # nothing points at the temporary folder


@pytest.mark.parametrize("change, message", [
    (lambda e: e["steps"].__setitem__("action", e["steps"]["action"][:, :6]),
     r"episode 0: steps/action: expected shape \(\d, 7\).*got \(\d, 6\)"),
    (lambda e: e["steps"]["observation"].pop("state"),
     r"episode 0: steps/observation/state: missing"),
    (lambda e: e["steps"].__setitem__("extra", np.zeros(3)),
     r"episode 0: steps: keys \['extra'\] are not in the features"),
    (lambda e: e["steps"].__setitem__("plan", ["a"]),
     r"episode 0: steps/plan: expected \d strings \(one per step\), got 1"),
])
def test_writer_names_bad_episode_fields(tmp_path, change, message):
  episode = fx.sim_episode(0)
  change(episode)
  with pytest.raises(ValueError, match=message):
    rlds_writer.write_rlds_dataset(tmp_path, "bad", [episode],
                                   rlds_writer.sim_features(fx.IMAGE, fx.POINTS))
  assert rlds.find_version_dir(tmp_path, "bad") is None
