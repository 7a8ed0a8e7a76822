"""Small LeRobot (v3.0) datasets written by the real ``lerobot`` package's own writer.

``lerobot`` is a test-only dependency, installed beside the CPU torch without its pins
(pyproject.toml, the ``test`` extra's comment says how). Episode ``i`` of ``T_i`` steps:
  state[t]  = [t, i, 0.5 t, 1, -t, 0.25 i, (t % 3) / 2]     (float32, exact in parquet)
  action[t] = [t, i, 0.1 t, -0.2 t, 0.3, 0.05 i, t % 2]
  task      = "task <i % 3>"
  frames: random colours in 8x8-pixel blocks (random, and smooth enough for a lossy codec to
  keep each frame far closer to itself than to any other frame); the wrist camera's frame is
  the front one inverted.
"""

from __future__ import annotations

import numpy as np

FPS = 10
HEIGHT, WIDTH = 32, 48


def episode_length(i: int) -> int:
  return 3 + (i * 3) % 5  # 3..7 frames


def frames(i: int, num: int, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
  """[num, H, W, 3] uint8: episode ``i``'s front-camera frames."""
  rng = np.random.default_rng(1000 + i)
  blocks = rng.integers(24, 232, (num, height // 8, width // 8, 3), dtype=np.uint8)
  return np.repeat(np.repeat(blocks, 8, axis=1), 8, axis=2)


def vectors(i: int, num: int) -> tuple[np.ndarray, np.ndarray]:
  t = np.arange(num, dtype=np.float32)
  state = np.stack([t, np.full_like(t, i), 0.5 * t, np.ones_like(t), -t,
                    np.full_like(t, 0.25 * i), (t % 3) / 2], axis=1)
  action = np.stack([t, np.full_like(t, i), 0.1 * t, -0.2 * t, np.full_like(t, 0.3),
                     np.full_like(t, 0.05 * i), t % 2], axis=1)
  return state.astype(np.float32), action.astype(np.float32)


def cloud(i: int, t: int, points: int) -> np.ndarray:
  """[points, 3] float32: step ``t`` of episode ``i``'s stored point cloud (i, t, k)."""
  out = np.zeros((points, 3), np.float32)
  out[:, 0], out[:, 1], out[:, 2] = i, t, np.arange(points)
  return out


def write(root, num_episodes: int = 4, cameras=("front", "wrist"), height: int = HEIGHT,
          width: int = WIDTH, vcodec: str = "libsvtav1", lengths=None, points: int = 0,
          state_dim: int = 7):
  """Writes the dataset into ``root`` (which must not exist) with ``LeRobotDataset``;
  ``points > 0`` adds ``observation.point_cloud`` float32 [points, 3] (:func:`cloud`);
  ``state_dim > 7`` pads the state with zeros."""
  from lerobot.datasets.lerobot_dataset import LeRobotDataset
  features = {f"observation.images.{c}": {"dtype": "video", "shape": (height, width, 3),
                                         "names": ["height", "width", "channels"]}
              for c in cameras}
  features["observation.state"] = {"dtype": "float32", "shape": (state_dim,), "names": None}
  features["action"] = {"dtype": "float32", "shape": (7,), "names": None}
  if points:
    features["observation.point_cloud"] = {"dtype": "float32", "shape": (points, 3),
                                            "names": None}
  ds = LeRobotDataset.create("fisjax/test", fps=FPS, features=features, root=str(root),
                             use_videos=True, vcodec=vcodec)
  for i in range(num_episodes):
    num = lengths[i] if lengths is not None else episode_length(i)
    front = frames(i, num, height, width)
    state, action = vectors(i, num)
    state = np.pad(state, ((0, 0), (0, state_dim - 7)))
    for t in range(num):
      frame = {"observation.state": state[t], "action": action[t], "task": f"task {i % 3}"}
      if points:
        frame["observation.point_cloud"] = cloud(i, t, points)
      for c in cameras:
        frame[f"observation.images.{c}"] = front[t] if c == "front" else 255 - front[t]
      ds.add_frame(frame)
    ds.save_episode(parallel_encoding=False)  # its process pool forks JAX's threads: deadlocks
  ds.finalize()
  return root
