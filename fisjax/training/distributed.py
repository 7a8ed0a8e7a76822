"""Starting JAX's distributed runtime for multi-host training.

Launch one process per host (or per GPU group) with the same command; each calls
:func:`maybe_initialize` before touching any device. Two ways to say where the coordinator is:

1. Explicitly, by flags of ``train.py`` or the environment variables JAX itself reads::

       # host 0                                     # host 1
       JAX_COORDINATOR_ADDRESS=host0:1234 \\          JAX_COORDINATOR_ADDRESS=host0:1234 \\
       JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \\        JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 \\
       python train.py --config ... --workdir W      python train.py --config ... --workdir W

   (or ``--coordinator_address=host0:1234 --num_processes=2 --process_id=0``). The workdir must
   be on a file system that every host sees (orbax writes one checkpoint from all of them).

2. Under a cluster scheduler that JAX detects (SLURM with more than one task, Open MPI's
   ``mpirun``, Kubernetes, Cloud TPU): nothing to pass, ``jax.distributed.initialize()`` reads
   the scheduler's environment.

On CPU the processes exchange collectives through gloo (``jax_cpu_collectives_implementation``),
which :func:`maybe_initialize` selects.
"""

from __future__ import annotations

import os

import jax


def _scheduler_detected() -> bool:
  # The environments jax.distributed.initialize() auto-detects, with more than one process.
  for var in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE"):
    if int(os.environ.get(var, "1") or 1) > 1:
      return True
  return False


def maybe_initialize(coordinator_address: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> bool:
  """Calls ``jax.distributed.initialize`` when the arguments or the environment ask for it.

  Args:
    coordinator_address: ``host:port`` of process 0; defaults to ``$JAX_COORDINATOR_ADDRESS``.
    num_processes: defaults to ``$JAX_NUM_PROCESSES``.
    process_id: defaults to ``$JAX_PROCESS_ID``.

  Returns:
    True when the distributed runtime was started (then ``jax.process_count()`` > 1 is possible).
  """
  coordinator_address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
  if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
    num_processes = int(os.environ["JAX_NUM_PROCESSES"])
  if process_id is None and os.environ.get("JAX_PROCESS_ID"):
    process_id = int(os.environ["JAX_PROCESS_ID"])
  explicit = coordinator_address is not None or (num_processes or 1) > 1
  if not explicit and not _scheduler_detected():
    return False
  if explicit and None in (coordinator_address, num_processes, process_id):
    raise ValueError(
        "multi-host training needs all of coordinator_address, num_processes and process_id "
        f"(flags or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID); got "
        f"coordinator_address={coordinator_address!r}, num_processes={num_processes!r}, "
        f"process_id={process_id!r}")
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  if explicit:
    jax.distributed.initialize(coordinator_address=coordinator_address,
                               num_processes=num_processes, process_id=process_id)
  else:
    jax.distributed.initialize()
  return True
