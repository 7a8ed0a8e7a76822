"""How precise must a policy be? The scripted expert's success when its actions are perturbed.

    python -m fisjax.eval.tolerance [--tasks all --episodes 50 --noise 0,0.005,0.01,0.02,0.04]

A trained policy lands its keyframes some centimetres from the expert's
(``python -m fisjax.eval.imitation``); whether that is close enough depends on the task. This
diagnostic needs no policy: it runs the scripted expert closed-loop with Gaussian noise of
standard deviation ``sigma`` (m, per axis, fresh at every decision) added to its translation,
with its rotation or only its yaw withheld (those components set to 0), and with its translation
pulled towards the batch's mean (``follow`` f < 1: ``f * expert + (1 - f) * mean`` over the
episodes at the same decision, i.e. the same keyframe of the plan). The last one models a
systematic error: a policy that follows only a fraction f of how the demonstrations vary with
the objects' placement (``fisjax.eval.offline``'s follow slopes), the same way at every
decision, so that re-planning does not average it out. The gripper command is never perturbed.
In keyframe mode the expert re-plans from the reached pose at every decision, as a policy does,
so that independent errors do not accumulate.

The mean distance of such a perturbation is ``sigma * sqrt(8 / pi)`` (about 1.6 sigma; the mean
of a 3-D Gaussian's norm), which is what the imitation diagnostic's translation error measures.
The initial states are those ``eval.py`` uses (:func:`fisjax.eval.rollout.reset_keys`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fisjax import sim
from fisjax.eval import rollout
from fisjax.eval.evaluate import resolve_tasks

#: Action components withheld by each rotation variant (indices into the 7-D ee action).
ROTATION_MASKS = {"expert": (), "no_yaw": (5,), "no_rotation": (3, 4, 5)}


@dataclasses.dataclass(frozen=True)
class Perturbation:
  """Translation noise ``sigma`` (m, per axis), the rotation components withheld, and the
  fraction ``follow`` of the translation's deviation from the batch mean that is kept."""
  sigma: float = 0.0
  rotation: str = "expert"  # a key of ROTATION_MASKS
  follow: float = 1.0

  def __post_init__(self):
    if not (math.isfinite(self.sigma) and self.sigma >= 0):
      raise ValueError(f"Perturbation.sigma must be a finite number >= 0 (m), got {self.sigma!r}")
    if self.rotation not in ROTATION_MASKS:
      raise ValueError(f"Perturbation.rotation must be one of {sorted(ROTATION_MASKS)}, got "
                       f"{self.rotation!r}")
    if not (math.isfinite(self.follow) and 0 <= self.follow <= 1):
      raise ValueError(f"Perturbation.follow must be in [0, 1], got {self.follow!r}")

  @property
  def label(self) -> str:
    parts = []
    if self.sigma:
      parts.append(f"sigma {self.sigma * 100:g} cm (mean {mean_distance_mm(self.sigma):.0f} mm)")
    if self.rotation != "expert":
      parts.append(self.rotation.replace("_", " "))
    if self.follow != 1:
      parts.append(f"follow {self.follow:g}")
    return ", ".join(parts) or "expert"


def mean_distance_mm(sigma: float) -> float:
  """Mean norm (mm) of a 3-D isotropic Gaussian of per-axis std ``sigma`` (m): sigma sqrt(8/pi)."""
  return 1000.0 * sigma * math.sqrt(8.0 / math.pi)


def perturb(action: jax.Array, rng: jax.Array, sigma, keep: jax.Array, follow=1.0,
            alive: jax.Array | None = None) -> jax.Array:
  """``action`` [B, 7] with its translation pulled towards the mean over the ``alive`` [B] (bool;
  default all) episodes (``follow``: the fraction of the deviation kept), then N(0, sigma^2)
  added to it, and ``keep`` [7] (0 or 1) multiplied in (the withheld rotation components)."""
  move = action[:, :3]
  w = (jnp.ones(move.shape[0]) if alive is None else alive.astype(move.dtype))[:, None]
  mean = jnp.sum(w * move, axis=0, keepdims=True) / jnp.maximum(jnp.sum(w), 1.0)
  move = follow * move + (1 - follow) * mean
  noise = sigma * jax.random.normal(rng, move.shape, action.dtype)
  return action.at[:, :3].set(move + noise) * keep.astype(action.dtype)


class NoisyExpert:
  """A rollout controller (:func:`fisjax.eval.rollout.rollout_task`): the batched scripted
  expert of ``env`` under one :class:`Perturbation`. ``fn`` is shared between perturbations of
  a task (sigma and the mask are arguments, so it compiles once)."""

  policy = None
  traces = None  # unknown: the first call of each task counts as compiling

  def __init__(self, fn, perturbation: Perturbation, action_dim: int = 7):
    self._fn = fn
    self._sigma = np.float32(perturbation.sigma)
    self._follow = np.float32(perturbation.follow)
    keep = np.ones(action_dim, np.float32)
    keep[list(ROTATION_MASKS[perturbation.rotation])] = 0.0
    self._keep = keep

  @staticmethod
  def make_fn(env):
    expert = jax.vmap(env.expert)
    return jax.jit(lambda state, rng, sigma, keep, follow:
                   perturb(expert(state)[0], rng, sigma, keep, follow, state.done == 0))

  def init(self, env, state, prompt, rng):
    del env, state, prompt
    return rng

  def act(self, env, carry, state, prompt):
    del env, prompt
    rng, key = jax.random.split(carry)
    return rng, self._fn(state, key, self._sigma, self._keep, self._follow)


def task_rates(env, reset, step, perturbations: Sequence[Perturbation], episodes: int,
               seed: int = 0) -> np.ndarray:
  """Success rates ``[len(perturbations)]`` of ``env``'s perturbed expert, ``episodes`` vmapped
  episodes each, from the same initial states; ``reset``/``step`` are ``env``'s batched
  (``fisjax.sim.batched``) functions."""
  fn = NoisyExpert.make_fn(env)
  return np.array([
      rollout.rollout_task(env, NoisyExpert(fn, p, env.action_dim), episodes=episodes, seeds=1,
                           seed=seed, reset=reset, step=step).success.mean()
      for p in perturbations])


def tolerance_table(tasks: Sequence[str], perturbations: Sequence[Perturbation], episodes: int,
                    seed: int = 0, mode: str = "keyframe", progress: bool = True) -> np.ndarray:
  """Success rates ``[len(tasks), len(perturbations)]`` of the perturbed expert, ``episodes``
  vmapped episodes per cell, the same initial states in every column of a task."""
  rates = np.zeros((len(tasks), len(perturbations)))
  for i, task in enumerate(tasks):
    t0 = time.perf_counter()
    env = sim.make(task, mode=mode, cameras=())  # no rendering: the expert reads the state
    fns = sim.batched(env)
    rates[i] = task_rates(env, fns.reset, fns.step, perturbations, episodes, seed)
    if progress:
      print(f"tolerance: {task}: {' '.join(f'{r:.2f}' for r in rates[i])} "
            f"({time.perf_counter() - t0:.0f} s)", flush=True)
  return rates


def table(tasks: Sequence[str], perturbations: Sequence[Perturbation], rates: np.ndarray) -> str:
  """Markdown: a row per task plus the mean, a column per perturbation."""
  head = "| task | " + " | ".join(p.label for p in perturbations) + " |"
  lines = [head, "|---" * (len(perturbations) + 1) + "|"]
  for task, row in zip(tasks, rates):
    lines.append(f"| {task} | " + " | ".join(f"{r:.2f}" for r in row) + " |")
  lines.append("| **mean** | " + " | ".join(f"**{r:.2f}**" for r in rates.mean(axis=0)) + " |")
  return "\n".join(lines)


def parse_floats(text: str, flag: str = "--noise", high: float = math.inf,
                 allow_empty: bool = False) -> list[float]:
  """``"0,0.01,0.02"`` -> [0.0, 0.01, 0.02]: comma-separated finite values in ``[0, high]``;
  an error naming ``flag`` for anything else."""
  try:
    values = [float(x) for x in text.split(",") if x.strip()]
  except ValueError:
    raise ValueError(f"{flag}: expected comma-separated numbers, e.g. 0,0.01,0.02; got "
                     f"{text!r}") from None
  if (not values and not allow_empty) or any(not (math.isfinite(v) and 0 <= v <= high)
                                             for v in values):
    raise ValueError(f"{flag}: expected finite values in [0, {high}], got {text!r}")
  return values


def parse_noise(text: str) -> list[float]:
  """``--noise``: standard deviations (m), ``"0,0.01,0.02"`` -> [0.0, 0.01, 0.02]."""
  return parse_floats(text, "--noise")


def parse_combined(text: str) -> Perturbation:
  """``"0.02:no_yaw:0.6"`` -> ``Perturbation(0.02, "no_yaw", 0.6)``; a clear error otherwise."""
  parts = text.strip().split(":")
  try:
    if len(parts) != 3:
      raise ValueError
    return Perturbation(float(parts[0]), parts[1].strip() or "expert", float(parts[2]))
  except ValueError as e:
    why = f" ({e})" if str(e) else ""
    raise ValueError(f"--combined: expected 'sigma:rotation:follow' (e.g. 0.02:no_yaw:0.6), got "
                     f"{text!r}{why}") from None


def main(argv=None) -> int:
  parser = argparse.ArgumentParser("python -m fisjax.eval.tolerance",
                                   description=__doc__.split("\n\n")[1])
  parser.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
  parser.add_argument("--episodes", type=int, default=50, help="episodes per task and column")
  parser.add_argument("--noise", default="0,0.005,0.01,0.02,0.04",
                      help="translation noise std per axis (m), comma-separated")
  parser.add_argument("--rotation", default="no_yaw,no_rotation",
                      help="rotation variants without translation noise, comma-separated among "
                           f"{sorted(ROTATION_MASKS)} ('' for none)")
  parser.add_argument("--follow", default="0.8,0.6",
                      help="fractions of the translation's deviation from the batch mean kept, "
                           "without noise, comma-separated ('' for none)")
  parser.add_argument("--combined", default="",
                      help="extra columns combining the three, ';'-separated "
                           "'sigma:rotation:follow' triples, e.g. '0.0275:no_yaw:0.6'")
  parser.add_argument("--mode", default="keyframe", help="sim mode: keyframe or dense")
  parser.add_argument("--seed", type=int, default=0, help="initial states: eval.py's of this seed")
  parser.add_argument("--out", default="", help="also write the Markdown table to this file")
  args = parser.parse_args(argv)
  if args.episodes < 1:
    parser.error(f"--episodes must be >= 1, got {args.episodes}")
  try:
    perturbations = [Perturbation(sigma=s) for s in parse_noise(args.noise)]
    perturbations += [Perturbation(rotation=r) for r in args.rotation.split(",") if r.strip()]
    perturbations += [Perturbation(follow=f)
                      for f in parse_floats(args.follow, "--follow", high=1.0, allow_empty=True)]
    perturbations += [parse_combined(c) for c in args.combined.split(";") if c.strip()]
  except ValueError as e:
    parser.error(str(e))
  tasks, skipped = resolve_tasks(args.tasks)
  for t, why in skipped.items():
    print(f"tolerance: skipping {t!r}: {why}")

  rates = tolerance_table(tasks, perturbations, args.episodes, seed=args.seed, mode=args.mode)
  text = table(tasks, perturbations, rates)
  if args.out:
    with open(args.out, "w") as f:
      f.write(f"Scripted expert under perturbed actions, {args.episodes} episodes per cell, "
              f"{args.mode} mode (`python -m fisjax.eval.tolerance`).\n\n{text}\n")
  print(text)
  return 0


if __name__ == "__main__":
  sys.exit(main())
