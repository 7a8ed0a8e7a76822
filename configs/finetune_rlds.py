"""Fine-tune FiS-VLA on one RLDS dataset (Open X-Embodiment, DROID, or your own tfds folder).

    python train.py --config configs/finetune_rlds.py --workdir runs/bridge

Change the three lines below. The dataset's feature mapping is the one registered under its
name (fisjax/data/oxe.py for the Open X-Embodiment datasets and DROID, whose state is
OpenVLA's 8-D encoding; fisjax.data.register_mapping for your own).
``configs/finetune_rlds.py:tiny`` is the same on the tiny model (a CPU check that the data
flows). Point clouds are off: the OXE datasets have no camera calibration.
"""

import ml_collections

from fisjax.config import load_sibling

DATA_DIR = "data/oxe"  # the tfds data directory holding <DATASET>/<version>/
DATASET = "bridge_orig"  # the dataset's folder name (and its mapping's name)
CAMERAS = ("front",)  # which of the mapping's cameras the model sees: front, secondary, wrist


def _base(arg):
  name = "tiny.py" if arg == "tiny" else "fis7b.py"
  return load_sibling(__file__, name)


def get_config(arg: str | None = None):
  from fisjax.data import oxe  # noqa: PLC0415  (the OXE mappings' state and action sizes)
  config = _base(arg)
  model = config.model
  model.cameras = tuple(CAMERAS)
  if DATASET in oxe.OXE_MAPPINGS:
    model.state_dim, model.action_dim = oxe.STATE_DIM, oxe.ACTION_DIM
  model.system1_inputs = ("image", "state")
  model.system2_inputs = ("image", "language")
  config.data.datasets = (ml_collections.ConfigDict(dict(
      name=DATASET, data_dir=DATA_DIR, weight=1.0, mapping=DATASET, version="", split="train",
      image_size="any")),)
  config.data.build_if_missing = False
  if "init" not in config:  # pretrained weights (fisjax/weights): filled in by the user / CLI
    config.init = ml_collections.ConfigDict(dict(weights=()))
  return config
