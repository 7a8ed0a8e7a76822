"""Trains FiS-VLA.

    python train.py --config configs/tiny.py --workdir runs/tiny
    python train.py --config configs/tiny.py --workdir runs/tiny --config.train.steps=500 \
        --config.train.mesh.fsdp=2

Runs again on the same workdir resume from its latest checkpoint, with the same config (only
``fisjax.training.guard.RESUME_SAFE_KEYS`` such as ``train.steps`` may change; anything else is
refused, listing the keys, and changes nothing); one train.py per workdir at a time (a second
exits naming the first's pid and host). The workdir receives ``checkpoints/``, ``metrics.jsonl``
(appended to, never truncated), TensorBoard event files and ``learning_curve.png``
(docs/design.md, "What fisjax promises about your runs").

Several hosts: start the same command on every host with the coordinator's address, the number
of processes and this process's id (flags below, or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
JAX_PROCESS_ID; under SLURM or mpirun nothing is needed); the workdir must be on a shared file
system. See fisjax/training/distributed.py.
"""

from __future__ import annotations

import fisjax  # isort: skip  (sets XLA flags before JAX starts)

import sys

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "runs/tiny", "Checkpoints, logs and plots go here.")
_COORDINATOR = flags.DEFINE_string("coordinator_address", None,
                                   "host:port of process 0, for multi-host training.")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "Processes of a multi-host job.")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "This process's index in the job.")


def main(argv):
  del argv
  if not flags.FLAGS["verbosity"].present:  # orbax and JAX log much at INFO, under the progress bar
    logging.set_verbosity(logging.WARNING)
  from fisjax import datagen  # noqa: PLC0415
  from fisjax.training import distributed, guard, trainer  # noqa: PLC0415
  distributed.maybe_initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
  try:
    # The sim dataset is collected first when it is missing (config.data.build_if_missing),
    # after the trainer's config checks.
    trainer.train(_CONFIG.value, _WORKDIR.value, prepare_data=datagen.ensure_sim_dataset)
  except Exception as e:
    # A damaged dataset folder too (fisjax.data.rlds.DatasetError; imported only by the loader).
    dataset_error = getattr(sys.modules.get("fisjax.data.rlds"), "DatasetError", None)
    user_errors = (trainer.ConfigError, trainer.NonFiniteError, trainer.UnavailableError,
                   guard.WorkdirError) + ((dataset_error,) if dataset_error else ())
    if not isinstance(e, user_errors) or flags.FLAGS["verbosity"].present:
      raise  # not the user's to fix, or detail asked for: the traceback too
    # Errors the user acts on: said plainly, without a traceback through the trainer.
    print(f"train.py: {type(e).__name__}: {e} (--verbosity=1 shows the traceback)",
          file=sys.stderr, flush=True)
    return 1
  return 0


if __name__ == "__main__":
  app.run(main, flags_parser=fisjax.config.flags_parser("train.py", "configs/tiny.py"))
