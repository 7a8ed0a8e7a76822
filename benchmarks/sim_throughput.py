"""Batched MJX simulation with ray-cast RGB-D rendering versus a C-MuJoCo + OpenGL loop.

Env-steps per second (one env step = the physics substeps of a control step + one front-camera
RGB-D image) for ``jax.vmap`` over B MJX environments, and, in the same run, for a Python loop
over single C-MuJoCo environments (``mujoco.mj_step`` + ``mujoco.Renderer`` with
``MUJOCO_GL=egl``) at the same resolution. Also, with ``--render-table``, the per-image cost of
the ray-cast camera alone at several resolutions and batch sizes.

Run from the repository root:

    PYTHONPATH=$PWD python benchmarks/sim_throughput.py                 # task scene if present
    PYTHONPATH=$PWD python benchmarks/sim_throughput.py --scene panda_like --render-table

Scenes: ``panda_like`` (benchmarks/panda_like.xml: a Panda-like capsule arm, a table, a box with
a lid, a cube) or a task name of ``fisjax.sim.make`` (the env's own ``step``, which renders its
observation). Timings: compiled and warmed up twice before timing (a step's output fed back can
compile once more), best of ``--repeats`` timed runs.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import fisjax  # isort: skip  (sets the MJX CPU XLA flag before JAX starts)  # noqa: F401

import argparse
import datetime
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from fisjax.sim.camera import Camera

HERE = os.path.dirname(os.path.abspath(__file__))


# --------------------------------------------------------------------------------------------------
# Scenes: a host model, its camera, the MJX per-env step and the matching C-MuJoCo step.

class PandaLikeScene:
  """benchmarks/panda_like.xml driven by smooth joint targets around its home keyframe."""

  camera = "front"

  def __init__(self, substeps: int):
    self.mj_model = mujoco.MjModel.from_xml_path(os.path.join(HERE, "panda_like.xml"))
    self.substeps = substeps
    key = self.mj_model.key("home")
    self.home_qpos, self.home_ctrl = key.qpos.copy(), key.ctrl.copy()
    self.phase = np.linspace(0.0, np.pi, self.mj_model.nu)

  def ctrl(self, t, xp=np):
    # Joint targets swinging +-0.3 rad (fingers +-0.01 m) around home, a few seconds per period.
    amp = xp.where(xp.arange(self.mj_model.nu) < 7, 0.3, 0.01)
    return self.home_ctrl + amp * xp.sin(0.05 * t + self.phase)

  def mjx_setup(self, res):
    mx = mjx.put_model(self.mj_model)
    cam = Camera(self.mj_model, self.camera, res, res)
    d = mujoco.MjData(self.mj_model)
    mujoco.mj_resetDataKeyframe(self.mj_model, d, 0)
    d0 = mjx.put_data(self.mj_model, d)

    def physics(data, t):
      data = data.replace(ctrl=self.ctrl(t, jnp).astype(jnp.float32))
      return jax.lax.fori_loop(0, self.substeps, lambda _, x: mjx.step(mx, x), data)

    def step(data, t):
      data = physics(data, t)
      rgb, depth = cam.render(mx, data)
      return data, (rgb, depth)

    def init(batch):
      return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), d0)

    return dict(physics=physics, step=step, init=init, model=mx, cam=cam)

  def c_setup(self):
    d = mujoco.MjData(self.mj_model)
    mujoco.mj_resetDataKeyframe(self.mj_model, d, 0)

    def physics(t):
      d.ctrl[:] = self.ctrl(t)
      for _ in range(self.substeps):
        mujoco.mj_step(self.mj_model, d)

    return self.mj_model, d, physics


class TaskScene:
  """A ``fisjax.sim.make`` task in dense mode: one env step = IK + the controller's physics
  substeps + the observation (front RGB-D and point cloud); physics only = the same env without
  cameras. The C-MuJoCo loop steps the same MjModel from the same reset state, holding the
  servo targets (no IK)."""

  camera = "front"

  def __init__(self, name: str):
    import fisjax.sim

    self.name = name
    self.make = fisjax.sim.make
    self.blind = self.make(name, mode="dense", cameras=())
    self.mj_model = self.blind.mj_model
    self.substeps = self.blind.controller.substeps

  @staticmethod
  def _action(t):
    # A slow side-to-side sweep of the end effector, gripper open.
    return jnp.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 1.0]) * jnp.array(
        [1.0, jnp.sin(0.1 * t), 1.0, 1.0, 1.0, 1.0, 1.0])

  def mjx_setup(self, res):
    env = self.make(self.name, mode="dense", image_size=res)

    def step(state, t):
      state = env.step(state, self._action(t))
      return state, (state.obs["image"], state.obs["depth"])

    def physics(state, t):
      return self.blind.step(state, self._action(t))

    def init(batch, e=env):
      return jax.jit(jax.vmap(e.reset))(jax.random.split(jax.random.key(0), batch))

    # The physics-only step runs on states without image observations.
    return dict(physics=physics, step=step, init=init, init_physics=lambda b: init(b, self.blind))

  def c_setup(self):
    state = jax.jit(self.blind.reset)(jax.random.key(0))
    d = mjx.get_data(self.mj_model, state.data)
    ctrl = d.ctrl.copy()

    def physics(t):
      del t
      d.ctrl[:] = ctrl
      for _ in range(self.substeps):
        mujoco.mj_step(self.mj_model, d)

    return self.mj_model, d, physics


# --------------------------------------------------------------------------------------------------
# Timing.

def _best_rate(run_once, items_per_run, repeats):
  """Best items/s over ``repeats`` runs of ``run_once`` (already warmed up)."""
  best = 0.0
  for _ in range(repeats):
    start = time.perf_counter()
    run_once()
    best = max(best, items_per_run / (time.perf_counter() - start))
  return best


def time_mjx(setup, batch, fn_name, seconds, repeats):
  """Env-steps/s of ``jax.vmap(setup[fn_name])`` at ``batch`` envs, in a Python loop of calls."""
  fn = setup[fn_name]
  if fn is None:
    return float("nan")
  if fn_name == "physics":
    fn = lambda d, t, f=setup["physics"]: (f(d, t), ())
  step = jax.jit(jax.vmap(fn, in_axes=(0, None)))
  init = setup.get("init_physics", setup["init"]) if fn_name == "physics" else setup["init"]
  state = init(batch)
  t = jnp.float32(0.0)
  for _ in range(2):  # compile, then a possible second compile on fed-back outputs
    state, out = step(state, t)
    jax.block_until_ready((state, out))
  start = time.perf_counter()
  state, out = step(state, t)
  jax.block_until_ready((state, out))
  n = max(2, int(seconds / max(time.perf_counter() - start, 1e-6)))

  def run_once():
    nonlocal state
    s, o = state, None
    for i in range(n):
      s, o = step(s, jnp.float32(i))
    jax.block_until_ready((s, o))
    state = s

  return _best_rate(run_once, n * batch, repeats)


def time_c(scene, res, seconds, repeats):
  """Env-steps/s of a C-MuJoCo loop: physics only, + RGB, + RGB and depth (two GL renders)."""
  model, data, physics = scene.c_setup()
  rgb_renderer = mujoco.Renderer(model, res, res)
  depth_renderer = mujoco.Renderer(model, res, res)
  depth_renderer.enable_depth_rendering()
  frames = []

  def make(rgb, depth):
    def run(n):
      for i in range(n):
        physics(i)
        if rgb:
          rgb_renderer.update_scene(data, camera=scene.camera)
          frames.append(rgb_renderer.render())
        if depth:
          depth_renderer.update_scene(data, camera=scene.camera)
          frames.append(depth_renderer.render())
        if len(frames) > 8:
          frames.clear()
    return run

  rates = {}
  for key, run in (("physics", make(False, False)), ("rgb", make(True, False)),
                   ("rgbd", make(True, True))):
    run(3)
    start = time.perf_counter()
    run(3)
    n = max(3, int(seconds / max((time.perf_counter() - start) / 3, 1e-6)))
    rates[key] = _best_rate(lambda r=run, k=n: r(k), n, repeats)
  rgb_renderer.close()
  depth_renderer.close()
  return rates


def render_table(scene, resolutions, batches, repeats):
  """ms per image of the camera alone (no physics) on the scene's home state."""
  mx = mjx.put_model(scene.mj_model)
  _, d, _ = scene.c_setup()  # the scene's start state
  mujoco.mj_forward(scene.mj_model, d)
  d0 = mjx.put_data(scene.mj_model, d)
  rows = []
  for res in resolutions:
    cam = Camera(scene.mj_model, scene.camera, res, res)
    row = [f"{res}x{res}"]
    for batch in batches:
      data = jax.tree.map(lambda x, b=batch: jnp.broadcast_to(x, (b, *x.shape)), d0)
      render = jax.jit(jax.vmap(cam.render, in_axes=(None, 0)))
      jax.block_until_ready(render(mx, data))
      jax.block_until_ready(render(mx, data))
      n = max(2, 64 // batch)

      def run_once(render=render, data=data, n=n):
        for _ in range(n):
          out = render(mx, data)
        jax.block_until_ready(out)

      rate = _best_rate(run_once, n * batch, repeats)
      row.append(f"{1e3 / rate:.2f}")
    rows.append(row)
  return rows


def geom_cost_table(res, counts, repeats, batch=16):
  """ms per image (batch ``batch``) for scenes of n geoms of one type in front of the camera."""
  rows = []
  for name, size in (("sphere", "0.05"), ("capsule", "0.03 0.06"), ("ellipsoid", "0.04 0.05 0.06"),
                     ("box", "0.05 0.04 0.03"), ("plane", "0.2 0.2 0.1")):
    row = [name]
    for n in counts:
      geoms = "".join(
          f'<geom type="{name}" size="{size}" pos="{0.6 * np.cos(k):.3f} {0.6 * np.sin(k):.3f} '
          f'{0.1 * (k % 5):.2f}" euler="{20 * k} {35 * k} 0" contype="0" conaffinity="0"/>'
          for k in range(n))
      xml = (f'<mujoco><worldbody><camera name="front" pos="0 -2 1.5" xyaxes="1 0 0 0 0.6 0.8"/>'
             f'{geoms}</worldbody></mujoco>')
      m = mujoco.MjModel.from_xml_string(xml)
      d = mujoco.MjData(m)
      mujoco.mj_forward(m, d)
      mx, d0 = mjx.put_model(m), mjx.put_data(m, d)
      cam = Camera(m, "front", res, res)
      data = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), d0)
      render = jax.jit(jax.vmap(cam.render, in_axes=(None, 0)))
      jax.block_until_ready(render(mx, data))

      def run_once(render=render, data=data, mx=mx):
        for _ in range(4):
          out = render(mx, data)
        jax.block_until_ready(out)

      row.append(f"{1e3 / _best_rate(run_once, 4 * batch, repeats):.2f}")
    rows.append(row)
  return rows


def _table(header, rows):
  widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
  line = lambda r: "| " + " | ".join(str(x).rjust(w) for x, w in zip(r, widths)) + " |"
  sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
  return "\n".join([line(header), sep, *map(line, rows)])


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--scene", default=None,
                      help="panda_like or a task name (default: close_box if fisjax.sim.make "
                           "exists, else panda_like)")
  parser.add_argument("--res", type=int, default=64, help="image width = height, pixels")
  parser.add_argument("--batches", default="1,16,64", help="MJX batch sizes")
  parser.add_argument("--substeps", type=int, default=5,
                      help="physics steps per env step (panda_like only; tasks use their own)")
  parser.add_argument("--seconds", type=float, default=3.0, help="target seconds per timed run")
  parser.add_argument("--repeats", type=int, default=3, help="timed runs per number (best kept)")
  parser.add_argument("--render-table", action="store_true",
                      help="also time the camera alone at 32/64/96 pixels, batch 1 and 64")
  parser.add_argument("--geom-cost", action="store_true",
                      help="also time the camera on scenes of 1, 10, 40 geoms of each type")
  parser.add_argument("--skip-sim", action="store_true", help="only the camera tables")
  args = parser.parse_args()

  name = args.scene
  if name is None:
    import fisjax.sim
    name = "close_box" if hasattr(fisjax.sim, "make") else "panda_like"
  scene = PandaLikeScene(args.substeps) if name == "panda_like" else TaskScene(name)
  batches = [int(b) for b in args.batches.split(",")]

  m = scene.mj_model
  visible = int(np.sum(m.geom_group < 3))
  processor = platform.processor() or platform.machine()
  print(f"# sim_throughput  {datetime.date.today()}  {platform.node()}  {processor}"
        f"  cpus={os.cpu_count()}  jax {jax.__version__}  mujoco {mujoco.__version__}")
  print(f"# scene={name} ngeom={m.ngeom} (visible {visible}) substeps={scene.substeps} "
        f"timestep={m.opt.timestep} res={args.res}x{args.res}"
        f"  XLA_FLAGS={os.environ.get('XLA_FLAGS')}  MUJOCO_GL={os.environ.get('MUJOCO_GL')}")

  if not args.skip_sim:
    c = time_c(scene, args.res, args.seconds, args.repeats)
    setup = scene.mjx_setup(args.res)
    rows = [["C MuJoCo + OpenGL (loop)", "1", f"{c['physics']:.0f}", f"{c['rgb']:.1f}",
             f"{c['rgbd']:.1f}", "1.00"]]
    mjx_rgbd = {}
    for batch in batches:
      phys = time_mjx(setup, batch, "physics", args.seconds, args.repeats)
      full = time_mjx(setup, batch, "step", args.seconds, args.repeats)
      mjx_rgbd[batch] = full
      rows.append(["MJX + ray-cast (vmap)", str(batch), f"{phys:.0f}", "-", f"{full:.1f}",
                   f"{full / c['rgbd']:.2f}"])
      print(f"  ... batch {batch}: physics {phys:.0f}/s, with RGB-D {full:.1f}/s", flush=True)
    print()
    print(_table(["path", "batch", "physics only", "+ RGB", "+ RGB-D", "RGB-D ratio"], rows))
    top = max(batches)
    print(f"\nenv-steps/s (one step = {scene.substeps} physics steps + one {args.res}x{args.res} "
          f"front-camera image)")
    print(f"ratio MJX(batch {top}) / C-MuJoCo+OpenGL: {mjx_rgbd[top] / c['rgbd']:.2f}x (RGB-D), "
          f"{mjx_rgbd[top] / c['rgb']:.2f}x (vs RGB only)")

  if args.geom_cost:
    counts = (1, 10, 40)
    rows = geom_cost_table(args.res, counts, args.repeats)
    print(f"\nray-cast camera, ms per {args.res}x{args.res} image (batch 16), n geoms of one type")
    print(_table(["type", *[f"n={n}" for n in counts]], rows))

  if args.render_table:
    rows = render_table(scene, [32, 64, 96], [1, 64], args.repeats)
    print("\nray-cast camera alone, ms per image")
    print(_table(["resolution", "batch 1", "batch 64"], rows))


if __name__ == "__main__":
  main()
