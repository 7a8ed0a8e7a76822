"""RLDS and LeRobot data for FiS-VLA: reading, writing, feature mappings (Open X-Embodiment and
DROID by name, fisjax/data/oxe.py), windows, normalisation, mixtures.

    loader = fisjax.data.make_train_loader(config, jax.process_index(), jax.process_count())
    batch = next(loader)   # docs/design.md, "Training batch"

    fisjax.data.write_rlds_dataset("data", "fisjax_sim", episodes, fisjax.data.sim_features())
"""

import importlib

# Each name from its module on first use: a policy (fisjax.inference, fisjax.serve) reads only
# normalization and transforms, and must not need tensorflow_datasets on a robot's computer.
_LAZY = {
    "LeRobotSource": "lerobot", "FeatureMapping": "mappings", "get_mapping": "mappings",
    "register_mapping": "mappings", "normalize": "normalization", "unnormalize": "normalization",
    "TrainLoader": "pipeline", "make_train_loader": "pipeline", "RldsSource": "rlds",
    "find_version_dir": "rlds", "sim_features": "rlds_writer",
    "write_rlds_dataset": "rlds_writer",
}
__all__ = list(_LAZY)


def __getattr__(name):
  if name in _LAZY:
    return getattr(importlib.import_module(f"fisjax.data.{_LAZY[name]}"), name)
  raise AttributeError(f"module 'fisjax.data' has no attribute {name!r}")
