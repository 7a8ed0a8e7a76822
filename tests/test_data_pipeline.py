"""The training loader end to end: contract, values, epochs, resume, shards, mixtures, errors."""

import dataclasses
import json

import _data_fixtures as fx
import numpy as np
import pytest
import tensorflow_datasets as tfds

from fisjax import tokenizers
from fisjax.data import mappings, normalization
from fisjax.data.pipeline import make_train_loader

SIM_EPISODES = 12


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
  data_dir = tmp_path_factory.mktemp("sim")
  fx.write_sim(data_dir, num_episodes=SIM_EPISODES)
  return data_dir


@pytest.fixture(scope="module")
def mix_dir(tmp_path_factory):
  data_dir = tmp_path_factory.mktemp("mix")
  fx.write_sim(data_dir, "sim_a", num_episodes=6)
  fx.write_sim(data_dir, "sim_b", num_episodes=6)
  fx.write_bridge(data_dir)
  return data_dir


def _original_index(data_dir, name="fisjax_sim"):
  """Dataset episode k -> the i it was made from (read with plain tfds, not our reader)."""
  source = tfds.builder_from_directory(str(data_dir / name / "1.0.0")).as_data_source("train")
  return [int(source[k]["steps"][0]["action"][1]) for k in range(len(source))]


def _q99_stats(raw: np.ndarray, mask) -> dict:
  """Reference statistics (NumPy float64 quantiles) in the stats-dict format."""
  return {"q01": np.quantile(raw.astype(np.float64), 0.01, axis=0),
          "q99": np.quantile(raw.astype(np.float64), 0.99, axis=0), "mask": mask}


def _ref_normalize(x, stats):
  """BOUNDS_Q99 in float64, written out independently of fisjax.data.normalization."""
  lo, hi = stats["q01"], stats["q99"]
  with np.errstate(divide="ignore", invalid="ignore"):
    y = np.clip(2 * (x - lo) / (hi - lo) - 1, -1, 1)
  y = np.where(hi == lo, 0.0, y)
  return np.where(stats["mask"], y, x)


def _batches(loader, n):
  return [next(loader) for _ in range(n)]


def _assert_batches_equal(a, b):
  flat_a = dict(_flatten(a))
  flat_b = dict(_flatten(b))
  assert flat_a.keys() == flat_b.keys()
  for key in flat_a:
    np.testing.assert_array_equal(flat_a[key], flat_b[key], err_msg=key)


def _flatten(tree, prefix=""):
  for key, value in tree.items():
    if isinstance(value, dict):
      yield from _flatten(value, f"{prefix}{key}/")
    else:
      yield f"{prefix}{key}", value


def test_batch_contract_and_every_value_by_hand(sim_dir):
  config = fx.tiny_config(sim_dir)
  model = config.model
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  originals = _original_index(sim_dir)
  episodes = [fx.sim_episode(i) for i in range(SIM_EPISODES)]
  all_actions = np.concatenate([e["steps"]["action"] for e in episodes])
  all_states = np.concatenate([e["steps"]["observation"]["state"] for e in episodes])
  gripper_last = np.arange(7) < 6
  a_stats = _q99_stats(all_actions, gripper_last)
  s_stats = _q99_stats(all_states, gripper_last)
  text_tok, action_tok = tokenizers.make_tokenizers(model)
  h_count = model.action_chunk
  for batch in _batches(loader, 3):
    b = config.data.batch_size
    assert batch["s2_obs"]["images"].shape == (b, 1, fx.IMAGE, fx.IMAGE, 3)
    assert batch["s2_obs"]["images"].dtype == np.uint8
    assert batch["s1_obs"]["images"].shape == (b, 1, fx.IMAGE, fx.IMAGE, 3)
    assert batch["s1_obs"]["point_cloud"].shape == (b, fx.POINTS, 3)
    assert batch["s1_obs"]["point_cloud"].dtype == np.float32
    assert batch["s1_obs"]["state"].shape == (b, 7) and batch["s1_obs"]["state"].dtype == np.float32
    for key in ("tokens", "token_mask", "target_mask"):
      assert batch["s2_obs"][key].shape == (b, model.text.max_len)
    assert batch["s2_obs"]["tokens"].dtype == np.int32
    assert batch["s2_obs"]["token_mask"].dtype == bool
    assert batch["actions"].shape == (b, h_count, 7) and batch["actions"].dtype == np.float32
    assert batch["action_mask"].shape == (b, h_count) and batch["action_mask"].dtype == bool
    assert set(batch["s1_obs"]) == {"images", "point_cloud", "state"}
    info = batch["info"]
    for k in range(b):
      i = originals[info["episode"][k]]
      ep = episodes[i]["steps"]
      t, j, s2 = int(info["t"][k]), int(info["j"][k]), int(info["s2_step"][k])
      length = fx.episode_length(i)
      assert 0 <= j < model.slow_fast_ratio and s2 == max(t - j, 0) and 0 <= t < length
      steps = [min(t + h, length - 1) for h in range(h_count)]
      np.testing.assert_allclose(batch["actions"][k],
                                 _ref_normalize(ep["action"][steps].astype(np.float64), a_stats),
                                 atol=1e-5)
      np.testing.assert_array_equal(batch["action_mask"][k],
                                    [t + h < length for h in range(h_count)])
      np.testing.assert_allclose(batch["s1_obs"]["state"][k],
                                 _ref_normalize(ep["observation"]["state"][t], s_stats), atol=1e-5)
      np.testing.assert_array_equal(batch["s1_obs"]["images"][k, 0],
                                    ep["observation"]["image"][t])
      np.testing.assert_array_equal(batch["s2_obs"]["images"][k, 0],
                                    ep["observation"]["image"][s2])
      np.testing.assert_array_equal(batch["s1_obs"]["point_cloud"][k],
                                    ep["observation"]["point_cloud"][t])
      s2_steps = [min(s2 + h, length - 1) for h in range(h_count)]
      want = tokenizers.build_prompt(
          text_tok, action_tok, f"task {i % 3}", model.text.max_len, model.text.prompt,
          plan=f"plan {s2}",
          actions=_ref_normalize(ep["action"][s2_steps].astype(np.float64), a_stats))
      for key in ("tokens", "token_mask", "target_mask"):
        np.testing.assert_array_equal(batch["s2_obs"][key][k], want[key], err_msg=key)
  loader.close()


def test_system2_offsets_uniform(sim_dir):
  config = fx.tiny_config(sim_dir)
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  j = np.concatenate([b["info"]["j"] for b in _batches(loader, 200)])  # 1600 draws
  freq = np.bincount(j, minlength=5) / len(j)
  assert freq[4] == 0
  np.testing.assert_allclose(freq[:4], 0.25, atol=0.04)  # std 0.011
  loader.close()


@pytest.mark.parametrize("cache_episodes", [2000, 5])
def test_one_epoch_takes_every_window_once(sim_dir, cache_episodes):
  config = fx.tiny_config(sim_dir)
  config.data.prefetch = 0
  config.data.cache_episodes = cache_episodes  # 5: blocks dealt from a shuffled episode order
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  num_windows = sum(fx.episode_length(i) for i in range(SIM_EPISODES))
  batches = _batches(loader, -(-num_windows // config.data.batch_size))
  pairs = [(int(e), int(t)) for b in batches for e, t in zip(b["info"]["episode"], b["info"]["t"])]
  originals = _original_index(sim_dir)
  want = sorted((k, t) for k in range(SIM_EPISODES) for t in range(
      fx.episode_length(originals[k])))
  assert sorted(pairs[:num_windows]) == want


def test_long_moves_repeat_in_an_epoch(sim_dir):
  """With ``data.repeats_per_metre`` R, one epoch takes window (episode, t) 1 + round(R |dxyz|)
  times, |dxyz| the (q01/q99-clipped) translation of its action, computed here in float64 from
  the raw actions read with plain tfds."""
  config = fx.tiny_config(sim_dir)
  config.data.prefetch = 0
  config.data.repeats_per_metre = 0.3
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  source = tfds.builder_from_directory(str(sim_dir / "fisjax_sim" / "1.0.0")).as_data_source(
      "train")
  raw = {(k, t): np.asarray(step["action"][:3], np.float64)
         for k in range(len(source)) for t, step in enumerate(source[k]["steps"])}
  everything = np.stack(list(raw.values()))
  lo, hi = np.quantile(everything, [0.01, 0.99], axis=0)
  want = {key: 1 + int(np.rint(0.3 * np.linalg.norm(np.clip(a, lo, hi))))
          for key, a in raw.items()}
  assert max(want.values()) >= 3 and min(want.values()) == 1  # the fixture spans both
  total = sum(want.values())
  batches = _batches(loader, -(-total // config.data.batch_size))
  pairs = [(int(e), int(t)) for b in batches for e, t in zip(b["info"]["episode"], b["info"]["t"])]
  counts = {}
  for pair in pairs[:total]:
    counts[pair] = counts.get(pair, 0) + 1
  assert counts == want
  loader.close()
  config.data.repeats_per_metre = -1.0
  with pytest.raises(ValueError, match="repeats_per_metre must be a finite number >= 0"):
    make_train_loader(config, log=lambda _: None)


@pytest.mark.parametrize("cache_episodes, augment", [(2000, False), (5, True)])
def test_resume_reproduces_the_uninterrupted_sequence(sim_dir, cache_episodes, augment):
  config = fx.tiny_config(sim_dir)
  config.data.cache_episodes = cache_episodes  # 5: three streamed blocks of 4 episodes
  config.data.augment = augment
  config.data.shuffle_seed = 3
  # About 9 windows per batch of 8 over 54 windows: 14 batches cross epochs and blocks.
  reference = make_train_loader(config, log=lambda _: None)
  straight = _batches(reference, 14)
  reference.close()

  first = make_train_loader(config, log=lambda _: None)
  _batches(first, 5)
  saved = json.loads(json.dumps(first.state()))  # what a checkpoint keeps
  first.close()
  resumed = make_train_loader(config, log=lambda _: None)
  resumed.restore(saved)
  for a, b in zip(_batches(resumed, 9), straight[5:]):
    _assert_batches_equal(a, b)
  # Restoring a running loader (its prefetch thread ahead) rewinds it exactly too.
  resumed.restore(saved)
  _assert_batches_equal(next(resumed), straight[5])
  resumed.close()


def _bridge_config(data_dir, **entry):
  import ml_collections
  config = fx.tiny_config(data_dir)
  config.model.system1_inputs = ("image", "state")  # bridge has no depth
  fields = dict(name="bridge", data_dir=str(data_dir), weight=1.0, mapping="bridge",
                image_size=(24, 24))  # stored at 24x24, resized to the model's 16x16
  fields.update(entry)
  config.data.datasets = (ml_collections.ConfigDict(fields),)
  return config


def test_resume_streaming_tfrecord_blocks(mix_dir):
  config = _bridge_config(mix_dir)
  config.data.cache_episodes = 4  # 9 episodes: 3 contiguous blocks, read as train[a:b]
  reference = make_train_loader(config, return_info=True, log=lambda _: None)
  straight = _batches(reference, 12)
  reference.close()
  pairs = [(int(e), int(t)) for b in straight for e, t in zip(b["info"]["episode"], b["info"]["t"])]
  num_windows = sum(fx.episode_length(i) for i in range(9))
  assert len(set(pairs[:num_windows])) == num_windows  # one epoch: each window once
  first = make_train_loader(config, return_info=True, log=lambda _: None)
  _batches(first, 4)
  saved = json.loads(json.dumps(first.state()))
  first.close()
  resumed = make_train_loader(config, return_info=True, log=lambda _: None)
  resumed.restore(saved)
  for a, b in zip(_batches(resumed, 8), straight[4:]):
    _assert_batches_equal(a, b)
  resumed.close()


def test_restore_refuses_another_layout(sim_dir):
  config = fx.tiny_config(sim_dir)
  one = make_train_loader(config, log=lambda _: None)
  two = make_train_loader(config, 0, 2, log=lambda _: None)
  with pytest.raises(ValueError, match="process_count is 2; this loader has 1"):
    one.restore(two.state())
  one.close()
  two.close()


def test_two_processes_read_disjoint_shards_that_cover_the_data(sim_dir):
  config = fx.tiny_config(sim_dir)
  seen = []
  for p in range(2):
    loader = make_train_loader(config, p, 2, return_info=True, log=lambda _: None)
    assert loader.batch_size == 4
    batches = _batches(loader, 20)
    assert batches[0]["actions"].shape[0] == 4
    seen.append({int(e) for b in batches for e in b["info"]["episode"]})
    loader.close()
  assert not seen[0] & seen[1]
  assert seen[0] | seen[1] == set(range(SIM_EPISODES))


def test_mixture_weights_respected(mix_dir):
  config = fx.tiny_config(mix_dir)
  entries = [dict(config.data.datasets[0]) for _ in range(2)]
  import ml_collections
  entries[0].update(name="sim_a", weight=3.0)
  entries[1].update(name="sim_b", weight=1.0)
  config.data.datasets = tuple(ml_collections.ConfigDict(e) for e in entries)
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  assert set(loader.norm_stats) == {"sim_a", "sim_b"}
  chosen = np.concatenate([b["info"]["dataset"] for b in _batches(loader, 200)])
  assert abs(np.mean(chosen == 0) - 0.75) < 0.05  # 1600 draws: std 0.011
  loader.close()


def test_stats_from_normalises_with_another_datasets_statistics(sim_dir, tmp_path):
  """A dataset with ``stats_from`` (a DAgger round beside its demonstrations) is normalised with
  the named dataset's statistics, not its own: its actions against a float64 reference of the
  other's quantiles; the checkpointed stats agree; a name not listed before it is an error."""
  import ml_collections

  from fisjax.data import rlds_writer
  far = [fx.sim_episode(i) for i in range(40, 46)]  # action[1] = i: far outside sim_dir's 0..11
  for e in far:
    e["steps"]["action"][:, 0] *= 3.0
  rlds_writer.write_rlds_dataset(tmp_path, "far", iter(far), rlds_writer.sim_features(
      image_size=fx.IMAGE, num_points=fx.POINTS))
  config = fx.tiny_config(sim_dir)
  first = dict(config.data.datasets[0])
  second = dict(first, name="far", data_dir=str(tmp_path), stats_from="fisjax_sim")
  config.data.datasets = tuple(ml_collections.ConfigDict(e) for e in (first, second))
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  assert loader.norm_stats["far"] == loader.norm_stats["fisjax_sim"]
  sim_actions = np.concatenate([fx.sim_episode(i)["steps"]["action"]
                                for i in range(SIM_EPISODES)])
  a_stats = _q99_stats(sim_actions, np.arange(7) < 6)
  originals = _original_index(tmp_path, "far")
  h_count, checked = config.model.action_chunk, 0
  for batch in _batches(loader, 4):
    info = batch["info"]
    for k in np.flatnonzero(info["dataset"] == 1):
      ep = far[originals[info["episode"][k]] - 40]["steps"]
      t, length = int(info["t"][k]), len(ep["action"])
      steps = [min(t + h, length - 1) for h in range(h_count)]
      np.testing.assert_allclose(batch["actions"][k],
                                 _ref_normalize(ep["action"][steps].astype(np.float64), a_stats),
                                 atol=1e-5)
      checked += 1
  assert checked > 0
  loader.close()
  config.data.datasets = tuple(ml_collections.ConfigDict(e) for e in
                               (dict(second, stats_from="bridge"), first))
  with pytest.raises(ValueError, match=r"stats_from='bridge' must name a dataset listed before"):
    make_train_loader(config, log=lambda _: None)


def test_min_max_normalisation_uses_the_datas_whole_range(sim_dir):
  """``config.data.normalization="min_max"``: actions and states against a float64 reference
  with the data's min and max as bounds (the statistics themselves unchanged), the bounds in
  ``norm_stats`` for the checkpoint; an unknown value names the field."""
  config = fx.tiny_config(sim_dir)
  config.data.normalization = "min_max"
  episodes = [fx.sim_episode(i) for i in range(SIM_EPISODES)]
  raw = {"action": np.concatenate([e["steps"]["action"] for e in episodes]).astype(np.float64),
         "state": np.concatenate([e["steps"]["observation"]["state"]
                                  for e in episodes]).astype(np.float64)}
  ref = {k: {"q01": v.min(0), "q99": v.max(0), "mask": np.arange(7) < 6} for k, v in raw.items()}
  with make_train_loader(config, return_info=True, log=lambda _: None) as loader:
    stats = loader.norm_stats["fisjax_sim"]
    assert stats["action"]["bounds"] == stats["state"]["bounds"] == "min_max"
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(raw["action"], 0.99, axis=0),
                               rtol=1e-6)
    originals = _original_index(sim_dir)
    reached = 0.0
    for batch in _batches(loader, 2):
      info = batch["info"]
      for k in range(len(info["t"])):
        i, t = originals[info["episode"][k]], int(info["t"][k])
        ep, length = episodes[i]["steps"], fx.episode_length(i)
        steps = [min(t + h, length - 1) for h in range(config.model.action_chunk)]
        np.testing.assert_allclose(batch["actions"][k], _ref_normalize(
            ep["action"][steps].astype(np.float64), ref["action"]), atol=1e-5)
        np.testing.assert_allclose(batch["s1_obs"]["state"][k], _ref_normalize(
            ep["observation"]["state"][t].astype(np.float64), ref["state"]), atol=1e-5)
      reached = max(reached, float(np.abs(batch["actions"][..., :6]).max()))
  assert reached > 0.9  # near the ends of the range: min/max, not a clip at q01/q99
  config.data.normalization = "q99"
  with pytest.raises(ValueError, match=r"config.data.normalization: expected one of "
                                       r"\['min_max', 'q01_q99'\], got 'q99'"):
    make_train_loader(config, log=lambda _: None)


def test_a_rare_large_action_lost_to_the_q99_clip_is_warned_about(tmp_path):
  """One step of one episode turns far (a single-step tilt, as water_plants' expert gives):
  q01/q99 bounds clip it away and the loader warns, naming the dataset, the dimension and the
  remedy; with ``min_max`` it says nothing."""
  import warnings

  from fisjax.data import rlds_writer
  episodes = [fx.sim_episode(i) for i in range(6)]
  episodes[2]["steps"]["action"][3, 4] = 60.0  # dim 4 is 0.3 in the other ~290 steps
  rlds_writer.write_rlds_dataset(tmp_path, "fisjax_sim", iter(episodes), rlds_writer.sim_features(
      image_size=fx.IMAGE, num_points=fx.POINTS))
  config = fx.tiny_config(tmp_path)
  with pytest.warns(UserWarning, match=r"dataset 'fisjax_sim': the q01/q99 normalisation bounds "
                                       r"clip away .*\(dim 4: \d+%\).*'min_max' keeps it"):
    make_train_loader(config, log=lambda _: None).close()
  config.data.normalization = "min_max"
  with warnings.catch_warnings():
    warnings.filterwarnings("error", message=".*normalisation bounds clip")
    make_train_loader(config, log=lambda _: None).close()


def test_tfrecord_bridge_mixed_with_array_record_sim(mix_dir):
  import ml_collections
  config = _bridge_config(mix_dir)
  sim = dict(fx.tiny_config(mix_dir).data.datasets[0], name="sim_a")
  config.data.datasets = (ml_collections.ConfigDict(sim), config.data.datasets[0])
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  assert set(loader.norm_stats) == {"sim_a", "bridge"}
  batches = _batches(loader, 6)
  info = {k: np.concatenate([b["info"][k] for b in batches]) for k in ("dataset", "t")}
  images = np.concatenate([b["s1_obs"]["images"] for b in batches])
  assert images.shape[1:] == (1, fx.IMAGE, fx.IMAGE, 3)
  assert "point_cloud" not in batches[0]["s1_obs"]
  from_bridge = info["dataset"] == 1
  assert 0 < from_bridge.sum() < len(from_bridge)
  # The bridge images (G channel = step, JPEG) survive decode + resize.
  np.testing.assert_allclose(images[from_bridge, 0, ..., 1].mean(axis=(1, 2)),
                             info["t"][from_bridge], atol=3)
  loader.close()


def test_point_clouds_from_depth(sim_dir):
  m = mappings.get_mapping("fisjax_sim")
  mappings.register_mapping("test_sim_depth", dataclasses.replace(m, point_cloud=None),
                            overwrite=True)
  config = fx.tiny_config(sim_dir, mapping="test_sim_depth")
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  batch = next(loader)
  k_matrix = fx.sim_episode(0)["episode_metadata"]["intrinsics"].astype(np.float64)
  for k in range(config.data.batch_size):
    t = int(batch["info"]["t"][k])
    cloud = batch["s1_obs"]["point_cloud"][k].astype(np.float64)
    assert cloud.shape == (fx.POINTS, 3)
    np.testing.assert_allclose(cloud[:, 2], 1 + 0.1 * t, rtol=1e-6)  # the plane's depth
    # Each point projects back onto a pixel centre (u, v in 0.5 + integers).
    u = k_matrix[0, 0] * cloud[:, 0] / cloud[:, 2] + k_matrix[0, 2]
    v = k_matrix[1, 1] * cloud[:, 1] / cloud[:, 2] + k_matrix[1, 2]
    for coord in (u, v):
      np.testing.assert_allclose(coord - np.floor(coord), 0.5, atol=1e-3)
      assert np.all((coord > 0) & (coord < fx.IMAGE))
    assert len({(round(a, 4), round(b, 4)) for a, b in zip(u, v)}) == fx.POINTS  # no repeats
  loader.close()


def test_stats_are_numpy_quantiles_and_cached(tmp_path, monkeypatch):
  fx.write_sim(tmp_path, num_episodes=5)
  config = fx.tiny_config(tmp_path)
  loader = make_train_loader(config, log=lambda _: None)
  raw = np.concatenate([fx.sim_episode(i)["steps"]["action"] for i in range(5)])
  stats = loader.norm_stats["fisjax_sim"]["action"]
  np.testing.assert_allclose(stats["q01"], np.quantile(raw.astype(np.float64), 0.01, axis=0))
  np.testing.assert_allclose(stats["q99"], np.quantile(raw.astype(np.float64), 0.99, axis=0))
  assert stats["mask"] == [True] * 6 + [False]
  json.dumps(loader.norm_stats)
  loader.close()
  assert normalization.stats_cache_path(tmp_path / "fisjax_sim" / "1.0.0", "fisjax_sim").exists()

  def fail(*args, **kwargs):
    raise AssertionError("statistics recomputed despite the cache")

  monkeypatch.setattr(normalization, "compute_stats", fail)
  again = make_train_loader(config, log=lambda _: None)
  assert again.norm_stats == loader.norm_stats
  again.close()


# --- bad input: errors before training, naming dataset, key, expected and received ------------

def _bad(sim_dir, match, entry=None, **model):
  config = fx.tiny_config(sim_dir, **(entry or {}))
  for key, value in model.items():
    config.model[key] = value
  with pytest.raises(ValueError, match=match):
    make_train_loader(config, log=lambda _: None)


def test_missing_key(sim_dir):
  m = mappings.get_mapping("fisjax_sim")
  mappings.register_mapping("test_sim_bad_language",
                            dataclasses.replace(m, language="steps/instruction"), overwrite=True)
  _bad(sim_dir, r"dataset 'fisjax_sim': feature 'steps/instruction' \(the language.*"
       r"expected a feature at 'steps/instruction', got only: \[.*'steps/language_instruction'",
       entry=dict(mapping="test_sim_bad_language"))


def test_wrong_image_size(sim_dir):
  _bad(sim_dir, r"dataset 'fisjax_sim': images 'steps/observation/image' are \(16, 16, 3\); "
       r"expected \(32, 32, 3\).*image_size=\(H, W\)", image_size=32)
  _bad(sim_dir, r"dataset 'fisjax_sim': images 'steps/observation/image' are \(16, 16, 3\); "
       r"expected \(20, 20, 3\)", entry=dict(image_size=(20, 20)), image_size=32)


def test_declared_image_size_resizes(sim_dir):
  config = fx.tiny_config(sim_dir, image_size=(16, 16))
  config.model.image_size = 32
  loader = make_train_loader(config, return_info=True, log=lambda _: None)
  batch = next(loader)
  assert batch["s1_obs"]["images"].shape[2:] == (32, 32, 3)
  np.testing.assert_array_equal(batch["s1_obs"]["images"][:, 0, :, :, 1],
                                np.broadcast_to(batch["info"]["t"][:, None, None],
                                                (config.data.batch_size, 32, 32)))
  loader.close()


def test_wrong_action_dim(sim_dir):
  _bad(sim_dir, r"dataset 'fisjax_sim': 'steps/action' gives 7-dimensional vectors; expected 6 "
       r"\(config.model.action_dim = 6\), got shape \(7,\)", action_dim=6)


def test_wrong_state_dim(sim_dir):
  _bad(sim_dir, r"dataset 'fisjax_sim': 'steps/observation/state' gives 7-dimensional vectors; "
       r"expected 8 \(config.model.state_dim = 8\)", state_dim=8)


def test_wrong_dim_after_transform(sim_dir):
  m = mappings.get_mapping("fisjax_sim")
  mappings.register_mapping("test_sim_transform",
                            dataclasses.replace(m, state_transform=lambda s: s[:, :5]),
                            overwrite=True)
  _bad(sim_dir, r"dataset 'fisjax_sim', episode 0: 'steps/observation/state' \(after the "
       r"mapping's transform\) has shape \(\d, 5\); expected \[T, 7\]",
       entry=dict(mapping="test_sim_transform"))


def test_unmapped_camera_and_missing_point_cloud(sim_dir, mix_dir):
  _bad(sim_dir, r"dataset 'fisjax_sim': camera 'top'.*expected one of the mapped cameras "
       r"\['front', 'wrist'\], got 'top'", cameras=("front", "top"))
  # Mapped, but this dataset was collected with the front view only.
  _bad(sim_dir, r"feature 'steps/observation/image_wrist' \(the images/wrist of mapping "
       r"'fisjax_sim'\) is missing", cameras=("front", "wrist"))
  _bad(mix_dir, r"dataset 'bridge': the model takes a point cloud.*got none of them",
       entry=dict(name="bridge", mapping="bridge", image_size=(24, 24)))


def test_two_views_from_a_collection_with_the_wrist_camera(tmp_path):
  """A sim dataset collected with ``cameras=("front", "wrist")``: the loader stacks the views
  in ``config.model.cameras`` order, each equal to its stored image at the window's step."""
  n = 4
  fx.write_sim(tmp_path, num_episodes=n, cameras=("front", "wrist"))
  config = fx.tiny_config(tmp_path)
  config.model.cameras = ("front", "wrist")
  import tensorflow_datasets as tfds
  source = tfds.builder_from_directory(str(tmp_path / "fisjax_sim" / "1.0.0")).as_data_source(
      "train")
  original = [int(source[k]["steps"][0]["action"][1]) for k in range(len(source))]
  with make_train_loader(config, return_info=True, log=lambda _: None) as loader:
    batch = next(loader)
  images = batch["s1_obs"]["images"]
  assert images.shape == (config.data.batch_size, 2, fx.IMAGE, fx.IMAGE, 3)
  for k in range(config.data.batch_size):
    front = fx.sim_episode(original[batch["info"]["episode"][k]])["steps"]["observation"][
        "image"][int(batch["info"]["t"][k])]
    np.testing.assert_array_equal(images[k, 0], front)
    np.testing.assert_array_equal(images[k, 1], fx.wrist_image(front))


def test_unknown_mapping_suggests(sim_dir):
  _bad(sim_dir, r"unknown feature mapping 'fisjax_smi'.*Did you mean 'fisjax_sim'",
       entry=dict(mapping="fisjax_smi"))
