"""RLDS and LeRobot data for FiS-VLA: reading, writing, feature mappings (Open X-Embodiment and
DROID by name, fisjax/data/oxe.py), windows, normalisation, mixtures.

    loader = fisjax.data.make_train_loader(config, jax.process_index(), jax.process_count())
    batch = next(loader)   # docs/design.md, "Training batch"

    fisjax.data.write_rlds_dataset("data", "fisjax_sim", episodes, fisjax.data.sim_features())
"""

from fisjax.data.lerobot import LeRobotSource
from fisjax.data.mappings import FeatureMapping, get_mapping, register_mapping
from fisjax.data.normalization import normalize, unnormalize
from fisjax.data.pipeline import TrainLoader, make_train_loader
from fisjax.data.rlds import RldsSource, find_version_dir
from fisjax.data.rlds_writer import sim_features, write_rlds_dataset

__all__ = [
    "FeatureMapping", "LeRobotSource", "get_mapping", "register_mapping", "normalize",
    "unnormalize", "TrainLoader", "make_train_loader", "RldsSource", "find_version_dir",
    "sim_features", "write_rlds_dataset",
]
