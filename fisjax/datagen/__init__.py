"""Data generation: the sim dataset's collection, DAgger rounds, and train.py's convenience that
collects a missing sim dataset.

    python -m fisjax.datagen.collect --tasks all --episodes 100 --out data
    python -m fisjax.datagen.dagger --workdir runs/tiny --rollouts 100 --data-dir data
    fisjax.datagen.ensure_sim_dataset(config)

It sits above ``sim``, ``data``, ``training`` and ``eval`` (docs/design.md, "Package map"): the
episodes come from :mod:`fisjax.sim.episodes`, the RLDS writer from :mod:`fisjax.data`, a DAgger
round's policy from :mod:`fisjax.eval.imitation`, so none of those imports another for it.
"""

import importlib

# Looked up on first use: `python -m fisjax.datagen.collect` must not find its own module already
# imported by the package (runpy warns, and the CLI would run a second copy).
_LAZY = {"ensure_sim_dataset": "fisjax.datagen.sim_dataset",
         "sim_dataset_mismatches": "fisjax.datagen.sim_dataset"}


def __getattr__(name):
  if name in _LAZY:
    return getattr(importlib.import_module(_LAZY[name]), name)
  raise AttributeError(f"module 'fisjax.datagen' has no attribute {name!r}")


__all__ = list(_LAZY)
