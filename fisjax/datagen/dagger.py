"""One DAgger round: a trained policy drives the sim, the scripted expert labels its states.

    python -m fisjax.datagen.dagger --workdir runs/tiny --rollouts 100 --data-dir data
    python train.py --config configs/tiny.py:dagger --workdir runs/tiny_dagger

A policy trained on clean demonstrations misses its first move by a few centimetres and then
makes the demonstration's next move from wherever it is (``python -m fisjax.eval.imitation
--drive policy``): the clean data never shows a state off the expert's path, so the policy never
learned the way back. DAgger (Ross, Gordon and Bagnell, 2011) collects exactly those states. Here
the run's policy acts for the first 1 .. K decisions of each episode (K the task's keyframes,
drawn per episode), then the expert finishes it; every step stores the observation and the
expert's action from that state (:class:`fisjax.sim.episodes.Driver`). The successful rollouts
become the dataset ``<out>/fisjax_sim_dagger/1.0.0``, with new initial states (neither the clean
collection's nor evaluation's). ``configs/tiny.py:dagger`` trains on it beside the clean
demonstrations, normalised with the clean data's statistics (``stats_from``), so that one set of
statistics un-normalises the policy's actions.

The policy acts as :mod:`fisjax.eval.imitation` drives it: its chunk's first action with System 2
run fresh at every decision (eval.py's runner refreshes System 2 once per ``slow_fast_ratio``
steps; a keyframe-mode episode has only a few decisions). The envs are the run's (its config's sim
section), so their compiled programs load from the run's compilation cache.
"""

from __future__ import annotations

import fisjax  # noqa: F401  isort: skip  (sets the MJX XLA flag before JAX starts)

import sys

from fisjax import compile_cache
from fisjax.datagen import collect
from fisjax.eval import cli, imitation
from fisjax.sim import episodes
from fisjax.training import trainer


def policy_driver(policy):
  """The :class:`fisjax.sim.episodes.Driver` of a loaded policy (:func:`fisjax.load_policy`):
  its first action with System 2 fresh at each decision, on each env's own instruction."""
  act_for = imitation.policy_act_for(policy)
  return episodes.Driver(name=f"policy step {policy.step} of {policy.path}",
                         act_for=lambda task, env: act_for(env))


def main(argv=None) -> int:
  parser = cli.policy_parser("python -m fisjax.datagen.dagger", __doc__.split("\n\n")[1])
  parser.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
  parser.add_argument("--rollouts", type=int, default=100,
                      help="policy-led rollouts per task, in whole batches of the run's "
                           "eval.episodes (rounded up); their successful ones are kept")
  parser.add_argument("--data-dir", default="data",
                      help=f"tfds data directory; the dataset goes to "
                           f"<data-dir>/{trainer.DAGGER_DATASET}")
  parser.add_argument("--name", default=trainer.DAGGER_DATASET, help="the dataset's name")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
  args = parser.parse_args(argv)
  if args.rollouts < 1:
    parser.error(f"--rollouts must be >= 1, got {args.rollouts}")

  policy, _ = cli.load_policy(args, "dagger")
  config = policy.config  # the run's sim section made its data: the same envs
  compile_cache.use_run_compilation_cache(config, args.workdir)  # the collection's programs load
  collect.collect(args.tasks, args.rollouts, args.data_dir,
                  settings=episodes.settings_from_config(config), name=args.name,
                  overwrite=args.overwrite, driver=policy_driver(policy))
  return 0


if __name__ == "__main__":
  sys.exit(main())
