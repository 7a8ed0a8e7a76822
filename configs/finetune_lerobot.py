"""Fine-tune FiS-VLA on one LeRobot dataset (parquet + mp4, format v3.0).

    python train.py --config configs/finetune_lerobot.py --workdir runs/my_robot

Change the three lines below; the rest follows from the dataset (its state and action sizes are
read from its meta/info.json). ``configs/finetune_lerobot.py:tiny`` is the same on the tiny
model (a CPU check that the data flows). Point clouds are off: a LeRobot dataset has images,
state and action (map a depth or point-cloud feature in the entry to turn them on,
fisjax/data/lerobot.py).
"""

import json
import os

import ml_collections

from fisjax.config import load_sibling

DATA_DIR = "~/.cache/huggingface/lerobot"  # the folder holding <DATASET>/meta/info.json
DATASET = "my_user/my_robot_dataset"  # the dataset's repo id (its folder under DATA_DIR)
CAMERAS = {"front": "observation.images.front"}  # model camera -> the dataset's video key


def _base(arg):
  name = "tiny.py" if arg == "tiny" else "fis7b.py"
  return load_sibling(__file__, name)


def _vector_size(info: dict, key: str, default: int) -> int:
  feature = info.get("features", {}).get(key)
  return int(feature["shape"][0]) if feature else default


def get_config(arg: str | None = None):
  config = _base(arg)
  root = os.path.join(os.path.expanduser(DATA_DIR), DATASET)
  info_path = os.path.join(root, "meta", "info.json")
  info = {}
  if os.path.exists(info_path):  # the dataset's state and action sizes
    with open(info_path) as f:
      info = json.load(f)
  model = config.model
  model.cameras = tuple(CAMERAS)
  model.state_dim = _vector_size(info, "observation.state", model.state_dim)
  model.action_dim = _vector_size(info, "action", model.action_dim)
  model.system1_inputs = ("image", "state")
  model.system2_inputs = ("image", "language")
  config.data.datasets = (ml_collections.ConfigDict(dict(
      name=DATASET, format="lerobot", data_dir=os.path.expanduser(DATA_DIR),
      images=dict(CAMERAS), weight=1.0, mapping="", image_size="any")),)
  config.data.build_if_missing = False
  if "init" not in config:  # pretrained weights (fisjax/weights): filled in by the user / CLI
    config.init = ml_collections.ConfigDict(dict(weights=()))
  return config
