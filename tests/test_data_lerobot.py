"""LeRobot (v3.0) datasets written by the real ``lerobot`` writer, read back by fisjax.

Video is lossy (LeRobot's default: AV1, yuv420p, crf 30), so a decoded frame is compared with
the frame written: its mean absolute error is at most ``FRAME_MEAN_ERR`` grey levels (measured:
3.5-6.6 on these 8x8-block frames) while any two frames of the fixture differ by about 70 on
average (random colours), and every decoded frame must be nearer to the frame written at its
own step than to any other frame of the episode: that pins each frame to its timestamp.
State, action and task come from parquet and are compared exactly.
"""

import numpy as np
import pytest

pytest.importorskip("lerobot", reason="test-only dependency (pyproject.toml, test extra)")

import _data_fixtures as fx
import _lerobot_fixtures as lf

from fisjax.data import images as image_ops
from fisjax.data import normalization
from fisjax.data.lerobot import LeRobotSource
from fisjax.data.pipeline import make_train_loader

FRAME_MEAN_ERR = 10.0
NUM_EPISODES = 4
KEYS = ["observation.images.front", "observation.images.wrist", "observation.state", "action",
        "task"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  return lf.write(tmp_path_factory.mktemp("lerobot") / "fisjax_test", NUM_EPISODES)


def _assert_frames(got: np.ndarray, written: np.ndarray, where: str):
  got, written = got.astype(np.float64), written.astype(np.float64)
  assert got.shape == written.shape, where
  err = np.abs(got - written).mean(axis=(1, 2, 3))
  assert np.all(err <= FRAME_MEAN_ERR), (where, err)
  cross = np.abs(got[:, None] - written[None]).mean(axis=(2, 3, 4))  # [decoded, written]
  np.testing.assert_array_equal(cross.argmin(axis=1), np.arange(len(got)), err_msg=where)


def test_every_frame_state_action_and_task_read_back(root):
  source = LeRobotSource("fisjax_test", root)
  assert source.num_episodes == NUM_EPISODES and source.fps == lf.FPS
  # Episodes share one video file per camera: each is found by its from_timestamp there.
  assert len({str(source.video_path(i, KEYS[0])) for i in range(NUM_EPISODES)}) == 1
  for i, episode in enumerate(source.read_indices([2, 0, 3, 1], KEYS)):
    i = [2, 0, 3, 1][i]
    num = lf.episode_length(i)
    state, action = lf.vectors(i, num)
    np.testing.assert_array_equal(episode["observation.state"], state)
    np.testing.assert_array_equal(episode["action"], action)
    assert episode["task"] == [f"task {i % 3}"] * num
    front = lf.frames(i, num)
    _assert_frames(episode["observation.images.front"], front, f"episode {i} front")
    _assert_frames(episode["observation.images.wrist"], 255 - front, f"episode {i} wrist")


def test_timestamps_are_honoured(root):
  key = KEYS[0]
  column = f"videos/{key}/from_timestamp"
  # The episode's span starting one frame later: frame k is then the written frame k + 1.
  source = LeRobotSource("fisjax_test", root)
  source._episodes[column] = source._episodes[column] + 1.0 / lf.FPS
  got = next(source.read_indices([1], [key]))[key]
  num = lf.episode_length(1)
  _assert_frames(got[:num - 1], lf.frames(1, num)[1:], "shifted by one frame")
  _assert_frames(got[num - 1:], lf.frames(2, 1), "into the next episode")
  # Half a frame off: no frame within LeRobot's tolerance.
  source = LeRobotSource("fisjax_test", root)
  source._episodes[column] = source._episodes[column] + 0.5 / lf.FPS
  with pytest.raises(ValueError, match=r"observation.images.front' has no video frame within "
                                       r"tolerance_s=0.0001 s"):
    next(source.read_indices([1], [key]))


def test_timestamps_off_the_fps_grid_are_an_error(root, tmp_path):
  import shutil

  import pyarrow.parquet as pq
  copy = tmp_path / "copy"
  shutil.copytree(root, copy)
  path = next((copy / "data").glob("chunk-*/file-*.parquet"))
  table = pq.read_table(path)
  stamps = table.column("timestamp").to_numpy().copy()
  stamps[lf.episode_length(0) + 2] += 0.5 / lf.FPS  # episode 1, frame 2
  table = table.set_column(table.schema.get_field_index("timestamp"), "timestamp",
                           [stamps.astype(np.float32)])
  pq.write_table(table, path)
  source = LeRobotSource("fisjax_test", copy)
  next(source.read_indices([0], KEYS))  # the other episodes are untouched
  with pytest.raises(ValueError, match=r"episode 1, frame 2: timestamp 0.250000 s follows "
                                       r"0.100000 s; expected 1/fps = 0.100000 s later"):
    next(source.read_indices([1], ["action"]))


def _config(root, cameras=("front", "wrist"), **entry):
  fields = dict(name="fisjax_test", format="lerobot", root=str(root), mapping="",
                image_size=(lf.HEIGHT, lf.WIDTH))
  fields.update(entry)
  config = fx.tiny_config("", **fields)
  config.model.cameras = cameras
  config.model.system1_inputs = ("image", "state")
  return config


def test_loader_batches_are_the_written_data(root):
  config = _config(root)
  with make_train_loader(config, return_info=True, log=lambda _: None) as loader:
    batches = [next(loader) for _ in range(3)]
    stats = loader.norm_stats["fisjax_test"]
    position = loader.state()
    after = next(loader)
  all_state = np.concatenate([lf.vectors(i, lf.episode_length(i))[0]
                              for i in range(NUM_EPISODES)])
  all_action = np.concatenate([lf.vectors(i, lf.episode_length(i))[1]
                               for i in range(NUM_EPISODES)])
  for part, values in (("state", all_state), ("action", all_action)):
    np.testing.assert_allclose(stats[part]["q01"], np.quantile(values, 0.01, axis=0), atol=1e-6)
    np.testing.assert_allclose(stats[part]["q99"], np.quantile(values, 0.99, axis=0), atol=1e-6)
  chunk = config.model.action_chunk
  for batch in batches:
    for k in range(config.data.batch_size):
      i, t = int(batch["info"]["episode"][k]), int(batch["info"]["t"][k])
      num = lf.episode_length(i)
      state, action = lf.vectors(i, num)
      steps = np.minimum(t + np.arange(chunk), num - 1)
      np.testing.assert_allclose(batch["actions"][k],
                                 normalization.normalize(action[steps], stats["action"]),
                                 atol=1e-6)
      np.testing.assert_array_equal(batch["action_mask"][k], t + np.arange(chunk) < num)
      np.testing.assert_allclose(batch["s1_obs"]["state"][k],
                                 normalization.normalize(state[t], stats["state"]), atol=1e-6)
      written = image_ops.resize(lf.frames(i, num), fx.IMAGE)
      got = batch["s1_obs"]["images"][k].astype(np.float64)
      assert np.abs(got[0] - written[t]).mean() <= FRAME_MEAN_ERR
      assert np.abs(got[1] - (255 - written[t])).mean() <= FRAME_MEAN_ERR
      s = int(batch["info"]["s2_step"][k])
      assert np.abs(batch["s2_obs"]["images"][k, 0] - written[s].astype(float)).mean() <= \
          FRAME_MEAN_ERR
  # The same exact-resume position as RLDS data.
  with make_train_loader(config, return_info=True, log=lambda _: None) as loader:
    loader.restore(position)
    again = next(loader)
  for key in ("actions", "action_mask"):
    np.testing.assert_array_equal(again[key], after[key])
  np.testing.assert_array_equal(again["s1_obs"]["images"], after["s1_obs"]["images"])
  np.testing.assert_array_equal(again["info"]["episode"], after["info"]["episode"])


def test_missing_camera_and_unknown_feature_are_errors_naming_them(root):
  with pytest.raises(ValueError, match=r"feature 'observation.images.side' \(the images/side "
                                       r"of mapping 'lerobot'\) is missing.*"
                                       r"'observation.images.front'"):
    make_train_loader(_config(root, cameras=("front", "side")), log=lambda _: None)
  with pytest.raises(ValueError, match=r"feature 'observation.joints' \(the state of mapping "
                                       r"'lerobot'\) is missing"):
    make_train_loader(_config(root, state="observation.joints"), log=lambda _: None)
  with pytest.raises(ValueError, match=r"'observation.images.top' \(the images/front"):
    make_train_loader(_config(root, images={"front": "observation.images.top"}),
                      log=lambda _: None)
  with pytest.raises(ValueError, match=r"unknown feature\(s\) \['observation.depth'\]"):
    next(LeRobotSource("fisjax_test", root).read(0, 1, ["observation.depth"]))
  with pytest.raises(FileNotFoundError, match=r"no LeRobot dataset at"):
    make_train_loader(_config(root.parent / "absent"), log=lambda _: None)
  # A camera mapped to another stored view works: the wrist video as the model's front camera.
  config = _config(root, cameras=("front",), images={"front": "observation.images.wrist"})
  with make_train_loader(config, return_info=True, log=lambda _: None) as loader:
    batch = next(loader)
  i, t = int(batch["info"]["episode"][0]), int(batch["info"]["t"][0])
  wrist = 255 - image_ops.resize(lf.frames(i, lf.episode_length(i)), fx.IMAGE)[t]
  assert np.abs(batch["s1_obs"]["images"][0, 0] - wrist.astype(float)).mean() <= FRAME_MEAN_ERR


def test_point_cloud_feature_feeds_system1(tmp_path):
  """A stored [N, 3] cloud per frame (parquet) reaches System 1's point-cloud input."""
  root = lf.write(tmp_path / "clouds", 2, cameras=("front",), points=fx.POINTS)
  config = _config(root, cameras=("front",), point_cloud="observation.point_cloud")
  config.model.system1_inputs = ("image", "point_cloud", "state")
  with make_train_loader(config, return_info=True, log=lambda _: None) as loader:
    batch = next(loader)
  for k in range(config.data.batch_size):
    i, t = int(batch["info"]["episode"][k]), int(batch["info"]["t"][k])
    np.testing.assert_array_equal(batch["s1_obs"]["point_cloud"][k], lf.cloud(i, t, fx.POINTS))
  # Without the entry's point_cloud field the dataset gives no cloud: a clear error.
  config = _config(root, cameras=("front",))
  config.model.system1_inputs = ("image", "point_cloud", "state")
  with pytest.raises(ValueError, match=r"the model takes a point cloud.*observation.point_cloud"):
    make_train_loader(config, log=lambda _: None)
