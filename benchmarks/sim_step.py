"""Env-steps per second of ``jax.vmap(env.step)`` without rendering, and the expert's success.

    PYTHONPATH=. python benchmarks/sim_step.py --task close_box --mode keyframe --batch 1 64
    PYTHONPATH=. python benchmarks/sim_step.py --task phone_on_base --expert 64

For each batch size: one ``jax.jit(jax.vmap(env.step))`` compile, two warm-up calls (a step's
output fed back in can compile once more), then the mean of ``--repeats`` timed calls. A
keyframe step is ``(move_steps + hold_steps) * substeps`` physics steps; the script prints both
rates. ``--expert N`` also rolls out the scripted expert on N random initial states (vmapped)
and prints its success rate.
"""

from __future__ import annotations

import argparse
import time

import fisjax  # isort: skip  (the MJX XLA flag, before JAX starts)  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np

from fisjax import sim


def _time_steps(env, batch: int, repeats: int) -> float:
  reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.key(0), batch))
  # Hold still. (A finished episode is frozen with jnp.where, which costs the same compute.)
  action = jnp.tile(jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), (batch, 1))
  for _ in range(2):
    state = step(state, action)
  jax.block_until_ready(state)
  start = time.perf_counter()
  for _ in range(repeats):
    state = step(state, action)
  jax.block_until_ready(state)
  return (time.perf_counter() - start) / repeats


def _expert_success(env, episodes: int, seed: int) -> tuple[float, float]:
  def rollout(rng):
    def body(state, _):
      action, _ = env.expert(state)
      return env.step(state, action), None
    return jax.lax.scan(body, env.reset(rng), None, length=env.horizon)[0]

  run = jax.jit(jax.vmap(rollout))
  rngs = jax.random.split(jax.random.key(seed), episodes)
  jax.block_until_ready(run(rngs))  # compile
  start = time.perf_counter()
  final = jax.block_until_ready(run(rngs))
  return float(np.mean(final.metrics["success"])), time.perf_counter() - start


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--task", default="close_box", choices=sim.TASKS)
  parser.add_argument("--mode", default="keyframe", choices=("keyframe", "dense"))
  parser.add_argument("--batch", type=int, nargs="*", default=[1, 64])
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--expert", type=int, default=0, help="expert episodes to roll out")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()

  env = sim.make(args.task, mode=args.mode, cameras=())
  physics = env.controller.substeps * (env.controller.steps_per_keyframe
                                       if args.mode == "keyframe" else 1)
  print(f"{args.task} mode={args.mode}: {physics} physics steps of {env.mj_model.opt.timestep} s "
        f"per env step; devices {jax.devices()}")
  for batch in args.batch:
    seconds = _time_steps(env, batch, args.repeats)
    print(f"batch {batch:4d}: {seconds * 1e3:9.1f} ms per call, "
          f"{batch / seconds:10.1f} env-steps/s, {batch * physics / seconds:10.0f} physics steps/s")
  if args.expert:
    rate, seconds = _expert_success(env, args.expert, args.seed)
    print(f"expert success {rate:.3f} over {args.expert} episodes (seed {args.seed}), "
          f"{args.expert} episodes x {env.horizon} decisions in {seconds:.1f} s")


if __name__ == "__main__":
  main()
