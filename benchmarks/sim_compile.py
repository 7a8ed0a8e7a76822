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

``--parts`` compiles the pieces of the batched step on their own, each in a fresh process
(MJX kinematics, one ``mjx.step``, the IK, a keyframe, the whole step), with the IK as it was
until 2026-12-17 (MJX kinematics + Jacobian of the whole scene) beside today's (the arm's chain
alone), their run times, and how far the two IKs' results lie apart:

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
  p.add_argument("--levels", default="default,0",
                 help="'default' or xla_backend_optimization_level")
  p.add_argument("--options", default=None,
                 help="';'-separated sets of 'name=value,...' XLA options ('default': none), "
                      "compiled from one lowering (replaces --levels)")
  p.add_argument("--no-camera", action="store_true",
                 help="the camera-less env of the sim tests (tests/sim_cache.py)")
  p.add_argument("--parts", action="store_true",
                 help="compile the step's pieces separately, the IK before and now")
  p.add_argument("--part", choices=PARTS + ("equality",), help=argparse.SUPPRESS)
  args = p.parse_args()
  config = fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py"))
  if args.no_camera:
    config.model.system1_inputs, config.model.system2_inputs = ("state",), ("language",)
  env = rollout.make_env(args.task, config)
  print(fisjax.utils.run_info())
  if args.options is not None:
    return compare_options(env, args.batch, args.options)
  if args.part:
    return run_part(env, args.batch, args.part)
  if args.parts:
    return compare_parts(args)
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


def _mjx_ik(ctl, model, data, pos_target, rot_target):
  """The controller's IK as it was until 2026-12-17: the TCP pose and Jacobian from
  ``mjx.kinematics`` + ``mjx.com_pos`` + ``mjx.jac`` of the whole scene at the servo targets
  (today's ``Controller.ik`` composes the arm's chain alone)."""
  from mujoco import mjx

  from fisjax.sim import panda
  from fisjax.sim.controller import rotation_error

  jnp = jax.numpy
  q = data.ctrl[:7]
  virtual = data.replace(qpos=data.qpos.at[jnp.array(ctl.arm_qadr)].set(q))
  virtual = mjx.com_pos(model, mjx.kinematics(model, virtual))
  pos, rot = ctl.ee_pose(virtual)
  err = jnp.concatenate([pos_target - pos, ctl.rot_weight * rotation_error(rot_target, rot)])
  jacp, jacr = mjx.jac(model, virtual, pos, ctl.hand_body)
  dofs = jnp.array(ctl.arm_dofadr)
  jac = jnp.concatenate([jacp[dofs].T, ctl.rot_weight * jacr[dofs].T])
  pinv = jac.T @ jnp.linalg.inv(jac @ jac.T + ctl.damping ** 2 * jnp.eye(6))
  null = (jnp.eye(7) - pinv @ jac) @ (ctl.null_gain * (jnp.asarray(panda.HOME_QPOS) - q))
  dq = jnp.clip(pinv @ err + null, -ctl.max_joint_step, ctl.max_joint_step)
  return jnp.clip(q + dq, panda.Q_MIN, panda.Q_MAX)


PARTS = ("mjx.kinematics", "mjx.step", "ik, mjx kinematics (before)", "ik, arm chain (now)",
         "keyframe, ik before", "keyframe, ik now", "env.step")


def compare_parts(args) -> None:
  """Each part in a fresh process (a second compile in one process is not timed like the first:
  of two equal-sized programs, the first compiled was the faster in three runs out of three),
  then the two IKs' results side by side in one more."""
  import subprocess

  base = [sys.executable, os.path.abspath(__file__), "--task", args.task, "--batch",
          str(args.batch)] + (["--no-camera"] if args.no_camera else [])
  print(f"{'part':>34s} {'lower s':>8s} {'compile s':>9s} {'run s':>7s}", flush=True)
  for name in PARTS + ("equality",):
    out = subprocess.run(base + ["--part", name], capture_output=True, text=True, check=True)
    print(out.stdout.strip().splitlines()[-1], flush=True)


def _parts(env, batch: int):
  from mujoco import mjx

  ctl = env.controller

  def keyframe(fn):
    return lambda s, a: fn(env.model_for(s.info), s.data, *_ik_target(ctl, s, a), a[-1])

  class Before(type(ctl)):  # the controller with the IK it had before
    def ik(self, model, data, pos_target, rot_target):
      return _mjx_ik(self, model, data, pos_target, rot_target)

  before = Before(**{f: getattr(ctl, f) for f in ctl.__dataclass_fields__})

  def ik(fn):
    return lambda s, a: fn(env.model_for(s.info), s.data, *_ik_target(ctl, s, a))

  return dict(zip(PARTS, (
      lambda s, a: mjx.kinematics(env.model_for(s.info), s.data),
      lambda s, a: mjx.step(env.model_for(s.info), s.data),
      ik(before.ik), ik(ctl.ik),
      keyframe(before.move_to_pose), keyframe(ctl.move_to_pose),
      env.step)))


def run_part(env, batch: int, name: str) -> None:
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  state = jax.jit(jax.vmap(env.reset))(keys)
  action, _ = jax.jit(jax.vmap(env.expert))(state)
  parts = _parts(env, batch)
  if name == "equality":
    q_before, q_now = (jax.jit(jax.vmap(parts[k]))(state, action) for k in PARTS[2:4])
    a, b = (jax.jit(jax.vmap(parts[k]))(state, action) for k in PARTS[4:6])
    print(f"IK targets: max |before - now| = {float(jax.numpy.abs(q_before - q_now).max()):.2e} "
          f"rad; after one keyframe: max |qpos before - now| = "
          f"{float(jax.numpy.abs(a.qpos - b.qpos).max()):.2e}")
    return
  t0 = time.perf_counter()
  lowered = jax.jit(jax.vmap(parts[name])).lower(state, action)
  t1 = time.perf_counter()
  compiled = lowered.compile()
  t2 = time.perf_counter()
  jax.block_until_ready(compiled(state, action))
  runs = []
  for _ in range(3):
    t = time.perf_counter()
    jax.block_until_ready(compiled(state, action))
    runs.append(time.perf_counter() - t)
  print(f"{name:>34s} {t1 - t0:8.1f} {t2 - t1:9.1f} {np.median(runs):7.3f}", flush=True)


def _ik_target(ctl, state, action):
  """The TCP pose target of a keyframe action [7] from ``state``: (pos [3], rot [3, 3])."""
  from fisjax.sim.controller import euler_to_mat
  pos, rot = ctl.ee_pose(state.data)
  return pos + action[:3], euler_to_mat(action[3:6]) @ rot


if __name__ == "__main__":
  main()
