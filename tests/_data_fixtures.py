"""Small hand-made RLDS datasets for the data tests, with values that name their origin.

Sim layout (docs/design.md), episode ``i`` of ``T_i`` steps, step ``t``:
  action[t]  = [t, i, 0.1 t, -0.2 t, 0.3, 0.05 i, t % 2]   (gripper 0/1 last)
  state[t]   = [t, i, 0.5 t, 1, -t, 0.25 i, (t % 3) / 2]  (gripper opening last)
  image[t]   = R = i, G = t, B = 200
  point_cloud[t][k] = (i, t, k)
  plan[t]    = "plan <t>",  language = "task <i % 3>"
  depth      = a plane at (1 + 0.1 t) metres
"""

from __future__ import annotations

import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.core import utils as tfds_utils

import fisjax
from fisjax import geometry
from fisjax.data import rlds_writer

IMAGE = 16
POINTS = 24


def episode_length(i: int) -> int:
  return 2 + (i * 5) % 6  # 2..7 steps: some shorter than the chunk and the ratio


def sim_episode(i: int, image: int = IMAGE, points: int = POINTS) -> dict:
  t_count = episode_length(i)
  t = np.arange(t_count, dtype=np.float32)
  action = np.stack([t, np.full_like(t, i), 0.1 * t, -0.2 * t, np.full_like(t, 0.3),
                     np.full_like(t, 0.05 * i), t % 2], axis=1)
  state = np.stack([t, np.full_like(t, i), 0.5 * t, np.ones_like(t), -t,
                    np.full_like(t, 0.25 * i), (t % 3) / 2], axis=1)
  img = np.zeros((t_count, image, image, 3), np.uint8)
  img[..., 0] = i
  img[..., 1] = t.astype(np.uint8)[:, None, None]
  img[..., 2] = 200
  cloud = np.zeros((t_count, points, 3), np.float32)
  cloud[..., 0] = i
  cloud[..., 1] = t[:, None]
  cloud[..., 2] = np.arange(points)
  depth = np.ones((t_count, image, image), np.float32) * (1 + 0.1 * t)[:, None, None]
  return {
      "steps": {
          "observation": {"image": img, "depth": depth, "point_cloud": cloud, "state": state,
                          "joint_pos": np.zeros((t_count, 9), np.float32)},
          "action": action,
          "language_instruction": f"task {i % 3}",
          "plan": [f"plan {s}" for s in range(t_count)],
          "reward": (t == t_count - 1).astype(np.float32),
      },
      "episode_metadata": {"task": f"task {i % 3}",
                           "intrinsics": geometry.intrinsics_from_fovy(60.0, image, image),
                           "extrinsics": np.eye(4, dtype=np.float32)},
  }


def wrist_image(front: np.ndarray) -> np.ndarray:
  """The fixture's wrist view of a step: its front image with the blue channel replaced."""
  out = np.array(front)
  out[..., 2] = 255 - front[..., 1]
  return out


def write_sim(data_dir, name: str = "fisjax_sim", num_episodes: int = 12, cameras=("front",),
              **kw):
  """The fixture dataset; ``cameras=("front", "wrist")`` adds each step's :func:`wrist_image`."""
  def episodes():
    for i in range(num_episodes):
      ep = sim_episode(i)
      obs = ep["steps"]["observation"]
      if "wrist" in cameras:
        obs["image_wrist"] = wrist_image(obs["image"])
      yield ep
  return rlds_writer.write_rlds_dataset(
      data_dir, name, episodes(),
      rlds_writer.sim_features(image_size=IMAGE, num_points=POINTS, cameras=cameras), **kw)


def bridge_episode(i: int, image: int = 24) -> dict:
  t_count = episode_length(i)
  t = np.arange(t_count, dtype=np.float32)
  img = np.zeros((t_count, image, image, 3), np.uint8)
  img[..., 0] = i
  img[..., 1] = t.astype(np.uint8)[:, None, None]
  return {"steps": [
      {"observation": {"image_0": img[s], "image_1": img[s],
                       "state": np.array([s, i, 0, 0, 0, 0, 1], np.float32)},
       "action": np.array([s, i, 0.1 * s, 0, 0, 0.5, s % 2], np.float32),
       "language_instruction": f"put item {i}", "is_first": s == 0, "is_last": s == t_count - 1,
       "is_terminal": s == t_count - 1, "reward": 0.0, "discount": 1.0}
      for s in range(t_count)],
      "episode_metadata": {"file_path": f"ep{i}"}}


class BridgeLike(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """The Open X-Embodiment bridge layout, written as TFRecord by a plain tfds builder."""

  name = "bridge"
  VERSION = tfds.core.Version("0.1.0")
  NUM_EPISODES = 9

  @tfds_utils.classproperty
  @classmethod
  def code_path(cls):  # tfds 4.9 looks up checksums via importlib_resources (not installed)
    return None

  def _info(self):
    f = tfds.features
    return tfds.core.DatasetInfo(builder=self, features=f.FeaturesDict({
        "steps": f.Dataset({
            "observation": f.FeaturesDict({
                "image_0": f.Image(shape=(24, 24, 3), dtype=np.uint8, encoding_format="jpeg"),
                "image_1": f.Image(shape=(24, 24, 3), dtype=np.uint8, encoding_format="jpeg"),
                "state": f.Tensor(shape=(7,), dtype=np.float32),
            }),
            "action": f.Tensor(shape=(7,), dtype=np.float32),
            "language_instruction": f.Text(),
            "is_first": np.bool_, "is_last": np.bool_, "is_terminal": np.bool_,
            "reward": f.Scalar(dtype=np.float32), "discount": f.Scalar(dtype=np.float32),
        }),
        "episode_metadata": f.FeaturesDict({"file_path": f.Text()}),
    }))

  def _split_generators(self, dl_manager):
    return {"train": self._generate_examples()}

  def _generate_examples(self):
    for i in range(self.NUM_EPISODES):
      yield i, bridge_episode(i)


def write_bridge(data_dir) -> None:
  BridgeLike(data_dir=str(data_dir), file_format="tfrecord").download_and_prepare()


def tiny_config(data_dir, **entry):
  """The tiny config shrunk for tests, reading the sim dataset written in ``data_dir``."""
  config = fisjax.load_config("tiny")
  config.model.image_size = IMAGE
  config.model.pointcloud.num_points = POINTS
  config.model.action_chunk = 3
  config.model.slow_fast_ratio = 4
  config.data.latent_age = "steps"  # j < 4 steps back whatever H (the windows' tests are of it)
  config.data.batch_size = 8
  config.data.prefetch = 2
  fields = dict(name="fisjax_sim", data_dir=str(data_dir), weight=1.0, mapping="fisjax_sim",
                version="", split="train", image_size=None)
  fields.update(entry)
  import ml_collections
  config.data.datasets = (ml_collections.ConfigDict(fields),)
  return config
