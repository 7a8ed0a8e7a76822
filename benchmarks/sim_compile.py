"""Compile time against run time of a task's batched env, by XLA CPU compiler options.

    python benchmarks/sim_compile.py --task close_box --batch 20 --levels default,0
    python benchmarks/sim_compile.py --task water_plants --batch 16 --no-camera \
        --options "default;xla_llvm_disable_expensive_passes=true"

What eval.py compiles per task: ``jax.jit(jax.vmap(env.reset))`` and ``jax.jit(jax.vmap(env.step))``
of the env as ``fisjax.eval.rollout.make_env`` builds it for ``configs/tiny.py`` (ray-cast camera
on). Each level in its own process would be cleaner; one process is what a user's run sees,
and the functions are re-jitted per level, so nothing is shared. Prints, per level: compile +
first call of reset and of step, and the median of 3 later steps.

``--options`` instead traces and lowers reset and step once and compiles the same lowered
programs under each ``;``-separated set of ``name=value,...`` XLA options (``default``: none):
the compile times then exclude tracing, which no option changes.

``--parts`` compiles the pieces of the batched step on their own (MJX kinematics, the IK, one
``mjx.step``, a keyframe, the whole step), and a keyframe built the way the controller built it
before 2026-12-17 (a loop of control steps around a loop of physics steps) beside today's (one
loop of physics steps, the IK under a ``cond``), with the run time of both and their largest
difference after one keyframe:

    python benchmarks/sim_compile.py --task water_plants --batch 16 --no-camera --parts
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import fisjax  # noqa: E402  isort: skip  (XLA flags before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from fisjax.eval import rollout  # noqa: E402


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--task", default="close_box")
  p.add_argument("--batch", type=int, default=20)
  p.add_argument("--levels", default="default,0", help="'default' or xla_backend_optimization_level")
  p.add_argument("--options", default=None,
                 help="';'-separated sets of 'name=value,...' XLA options ('default': none), "
                      "compiled from one lowering (replaces --levels)")
  p.add_argument("--no-camera", action="store_true",
                 help="the camera-less env of the sim tests (tests/sim_cache.py)")
  p.add_argument("--parts", action="store_true",
                 help="compile the step's pieces separately, and the nested-loop keyframe")
  args = p.parse_args()
  config = fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py"))
  if args.no_camera:
    config.model.system1_inputs, config.model.system2_inputs = ("state",), ("language",)
  env = rollout.make_env(args.task, config)
  print(fisjax.utils.run_info())
  if args.options is not None:
    return compare_options(env, args.batch, args.options)
  if args.parts:
    return compare_parts(env, args.batch)
  print(f"{'level':>8s} {'reset s':>8s} {'step s':>8s} {'step run s':>10s}")
  for level in args.levels.split(","):
    opts = {} if level == "default" else {"xla_backend_optimization_level": int(level)}
    reset = jax.jit(jax.vmap(env.reset), compiler_options=opts)
    step = jax.jit(jax.vmap(env.step), compiler_options=opts)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(jax.random.split(jax.random.PRNGKey(0), args.batch)))
    t1 = time.perf_counter()
    hold = rollout.hold_action(args.batch, env.action_dim)
    state = jax.block_until_ready(step(state, hold))
    t2 = time.perf_counter()
    runs = []
    for _ in range(4):
      t = time.perf_counter()
      state = jax.block_until_ready(step(state, hold))
      runs.append(time.perf_counter() - t)
    print(f"{level:>8s} {t1 - t0:8.1f} {t2 - t1:8.1f} {np.median(runs[1:]):10.2f}", flush=True)


def _parse_options(text: str) -> dict:
  if text.strip() == "default":
    return {}
  out = {}
  for item in text.split(","):
    name, _, value = item.partition("=")
    if not value:
      raise SystemExit(f"--options: expected name=value, got {item!r}")
    value = value.strip()
    out[name.strip()] = (value.lower() == "true" if value.lower() in ("true", "false")
                         else int(value) if value.lstrip("-").isdigit() else value)
  return out


def compare_options(env, batch: int, options: str) -> None:
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  hold = rollout.hold_action(batch, env.action_dim)
  t0 = time.perf_counter()
  reset_traced = jax.jit(jax.vmap(env.reset)).trace(keys)
  reset_lowered = reset_traced.lower()
  step_lowered = jax.jit(jax.vmap(env.step)).trace(reset_traced.out_info, hold).lower()
  print(f"trace + lower of reset and step: {time.perf_counter() - t0:.1f} s")
  print(f"{'options':>48s} {'reset s':>8s} {'step s':>8s} {'step run s':>10s} {'run ratio':>9s}")
  base = None
  for text in options.split(";"):
    opts = _parse_options(text)
    t0 = time.perf_counter()
    reset = reset_lowered.compile(compiler_options=opts)
    t1 = time.perf_counter()
    step = step_lowered.compile(compiler_options=opts)
    t2 = time.perf_counter()
    state = jax.block_until_ready(reset(keys))
    runs = []
    for _ in range(4):
      t = time.perf_counter()
      state = jax.block_until_ready(step(state, hold))
      runs.append(time.perf_counter() - t)
    run = float(np.median(runs[1:]))
    base = run if base is None else base
    print(f"{text.strip()[:48]:>48s} {t1 - t0:8.1f} {t2 - t1:8.1f} {run:10.3f} "
          f"{run / base:9.2f}", flush=True)


def _nested_keyframe(ctl, model, data, pos_target, rot_target, grip):
  """A keyframe as the controller ran it until 2026-12-17: ``fori`` over the control steps, each
  the IK then a ``fori`` over ``substeps`` physics steps (the same operations in the same order
  as ``Controller.move_to_pose``)."""
  from mujoco import mjx  # noqa: PLC0415
  from fisjax.sim.controller import mat_to_quat, quat_slerp, quat_to_mat  # noqa: PLC0415

  pos0, rot0 = ctl.ee_pose(data)
  q0, q1 = mat_to_quat(rot0), mat_to_quat(rot_target)

  def body(k, d):
    t = jax.numpy.minimum((k + 1) / ctl.move_steps, 1.0)
    q = ctl.ik(model, d, pos0 + t * (pos_target - pos0), quat_to_mat(quat_slerp(q0, q1, t)))
    d = d.replace(ctrl=ctl._ctrl(q, grip, d.ctrl.dtype))
    return jax.lax.fori_loop(0, ctl.substeps, lambda _, d: mjx.step(model, d), d)

  return jax.lax.fori_loop(0, ctl.steps_per_keyframe, body, data)


def compare_parts(env, batch: int) -> None:
  from mujoco import mjx  # noqa: PLC0415
  from fisjax.sim.controller import euler_to_mat  # noqa: PLC0415

  jnp = jax.numpy
  ctl = env.controller
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  state = jax.jit(jax.vmap(env.reset))(keys)
  action, _ = jax.jit(jax.vmap(env.expert))(state)

  def keyframe(fn):
    def run(s, a):
      pos, rot = ctl.ee_pose(s.data)
      return fn(env.model_for(s.info), s.data, pos + a[:3], euler_to_mat(a[3:6]) @ rot, a[-1])
    return run

  parts = {
      "mjx.kinematics": lambda s, a: mjx.kinematics(env.model_for(s.info), s.data),
      "controller.ik": lambda s, a: ctl.ik(env.model_for(s.info), s.data, *_ik_target(ctl, s, a)),
      "mjx.step": lambda s, a: mjx.step(env.model_for(s.info), s.data),
      "keyframe, nested loops (before)": keyframe(
          lambda *args: _nested_keyframe(ctl, *args)),
      "keyframe, one loop (move_to_pose)": keyframe(ctl.move_to_pose),
      "env.step": env.step,
  }
  print(f"{'part':>34s} {'lower s':>8s} {'compile s':>9s} {'run s':>7s}")
  finals = {}
  for name, fn in parts.items():
    t0 = time.perf_counter()
    lowered = jax.jit(jax.vmap(fn)).lower(state, action)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    out = jax.block_until_ready(compiled(state, action))
    runs = []
    for _ in range(3):
      t = time.perf_counter()
      out = jax.block_until_ready(compiled(state, action))
      runs.append(time.perf_counter() - t)
    finals[name] = out
    print(f"{name:>34s} {t1 - t0:8.1f} {t2 - t1:9.1f} {np.median(runs):7.3f}", flush=True)
  a, b = finals["keyframe, nested loops (before)"], finals["keyframe, one loop (move_to_pose)"]
  for field in ("qpos", "qvel"):
    diff = float(jnp.abs(getattr(a, field) - getattr(b, field)).max())
    print(f"after one keyframe, max |{field} before - {field} now| = {diff:.2e}")


def _ik_target(ctl, state, action):
  from fisjax.sim.controller import euler_to_mat  # noqa: PLC0415
  pos, rot = ctl.ee_pose(state.data)
  return pos + action[:3], euler_to_mat(action[3:6]) @ rot


if __name__ == "__main__":
  main()
