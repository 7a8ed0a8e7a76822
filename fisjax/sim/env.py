"""Environments of the MJX suite, in the MuJoCo Playground / Brax style.

    env = fisjax.sim.make("phone_on_base", mode="keyframe", image_size=64, num_points=256)
    state = env.reset(rng)                     # jax.vmap(env.reset)(rngs) for a batch
    state = env.step(state, action)            # jax.vmap(env.step)(states, actions)
    action, phase = env.expert(state)          # the scripted expert's next action, plan phase

Both ``reset`` and ``step`` are pure functions of JAX arrays: they jit, vmap and scan. An
environment that is ``done`` stays frozen (``step`` returns it unchanged, with zero reward), so a
batch of episodes can run for a fixed number of steps.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from fisjax import geometry
from fisjax.sim import panda
from fisjax.sim.camera import Camera  # the ray-cast renderer (fisjax/sim/camera.py)
from fisjax.sim.controller import (
  Controller,
  euler_to_mat,
  mat_to_euler,
  rotation_error,
  rotvec_to_mat,
)
from fisjax.sim.tasks import base, get_task

MODES = ("keyframe", "dense")
CONTROLS = ("ee", "joint")

#: Per-axis bounds of an end-effector action: translation (m), rotation (rad). Larger components
#: are clipped (and flagged in ``info["clipped_action"]``); the gripper is clipped to [0, 1].
EE_ACTION_LIMITS = {"keyframe": (0.5, np.pi), "dense": (0.03, 0.15)}
#: Per-joint bound of a joint-delta action (rad).
JOINT_ACTION_LIMITS = {"keyframe": 2.0, "dense": 0.1}
#: The dense-mode expert's largest step per control step: translation (m), rotation (rad).
DENSE_EXPERT_STEP = (0.012, 0.05)
#: Task bodies (every task has two: the object and its fixture or moving part) and the size of
#: each one's privileged pose: world xyz (m) + the first two columns of its rotation matrix.
PRIVILEGED_BODIES = 2
PRIVILEGED_DIM = PRIVILEGED_BODIES * 9
#: Size of the robot's own ``state`` (TCP xyz, roll/pitch/yaw, gripper).
ROBOT_STATE_DIM = 7


def state_dim(privileged_state: bool = False) -> int:
  """Size of ``obs["state"]``: the robot's, plus the task bodies' poses when privileged."""
  return ROBOT_STATE_DIM + (PRIVILEGED_DIM if privileged_state else 0)


@flax.struct.dataclass
class State:
  """One environment's state (a pytree; add a leading axis for a batch).

  Attributes:
    data: the ``mjx.Data`` of the scene.
    obs: ``state`` [7] float32 (TCP xyz m, roll/pitch/yaw rad relative to the top-down grasp
      orientation, gripper opening 0..1; ``[7 + PRIVILEGED_DIM]`` with ``privileged_state``),
      ``joint_pos`` [9] float32 (arm rad, fingers m); with
      cameras, ``image`` [H, W, 3] uint8, ``depth`` [H, W] float32 (m, 0 = no surface) of the first
      camera, ``image_<name>``/``depth_<name>`` of the others, and ``point_cloud`` [N, 3] float32
      (world frame, m) from the first camera.
    reward: float32, 1 on the step the task succeeds (sparse), else 0.
    done: float32, 1 once the task succeeded or the horizon was reached.
    metrics: ``success`` float32 (0/1).
    info: ``step`` (decisions taken), ``rng``, ``instruction`` (index into
      ``env.task.instructions``), ``phase`` (the expert's plan phase at this step),
      ``invalid_action`` (the last action had NaN/inf and was replaced by a hold),
      ``clipped_action`` (the last action was out of range and clipped), ``truncated`` (done by
      the horizon without success), ``body_pos`` [nbody, 3] / ``body_quat`` [nbody, 4] (the
      episode's fixture poses, see :meth:`Env.model_for`); ``geom_rgba`` [ngeom, 4] and
      ``light_dir`` [3] when colours / lighting are randomised.
  """
  data: mjx.Data
  obs: dict
  reward: jax.Array
  done: jax.Array
  metrics: dict
  info: dict


class Env:
  """A task of the suite on the Panda, with the paper's action space.

  Args:
    task: a task name of :data:`fisjax.sim.TASKS`.
    mode: ``"keyframe"`` (one action = a keyframe reached over ``move_steps + hold_steps``
      control steps; the paper's RLBench protocol) or ``"dense"`` (one action = one control step).
    control: ``"ee"`` (action [7]: dx, dy, dz m, droll, dpitch, dyaw rad in the world frame,
      gripper 1 open / 0 closed) or ``"joint"`` (action [8]: seven arm joint deltas in rad,
      gripper).
    image_size: square image side (pixels).
    num_points: points per ``point_cloud``.
    point_bounds: optional workspace box ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` (world
      frame, metres): ``point_cloud`` samples only the seen surfaces inside it (the table top
      below it is ~90% of the view). None: every seen surface.
    cameras: camera names to render (``"front"``, ``"wrist"``); ``()`` renders nothing and the
      observation has only ``state`` and ``joint_pos``.
    colours: randomise the colours of the task's recolourable geoms (and distractors) per episode.
    lighting: randomise the light direction per episode.
    distractors: number of visual distractor objects placed on the table per episode.
    privileged_state: a diagnostic, never a policy's input on a robot: ``state`` gets the task
      bodies' poses appended (:meth:`privileged`), ``[7 + PRIVILEGED_DIM]``, so that a policy
      can be trained without having to perceive where the objects are.
    substeps, move_steps, hold_steps: the controller's timing (see :class:`Controller`).
  """

  def __init__(self, task: str, *, mode: str = "keyframe", control: str = "ee",
               image_size: int = 64, num_points: int = 256, point_bounds=None,
               cameras=("front",),
               colours: bool = False, lighting: bool = False, distractors: int = 0,
               privileged_state: bool = False,
               substeps: int = 5, move_steps: int = 25, hold_steps: int = 10):
    task_cls = get_task(task)
    if mode not in MODES:
      raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if control not in CONTROLS:
      raise ValueError(f"control must be one of {CONTROLS}, got {control!r}")
    cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    unknown = [c for c in cameras if c not in panda.CAMERAS]
    if unknown:
      raise ValueError(f"cameras must be among {panda.CAMERAS}, got {unknown}")
    for name, value, low in (("image_size", image_size, 1), ("num_points", num_points, 1),
                             ("distractors", distractors, 0), ("substeps", substeps, 1),
                             ("move_steps", move_steps, 1), ("hold_steps", hold_steps, 0)):
      if int(value) != value or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if distractors and not task_cls.distractor_regions:
      raise ValueError(f"task {task!r} declares no distractor_regions; use distractors=0")

    self.point_bounds = geometry.check_bounds(point_bounds, "point_bounds")
    self.mode, self.control = mode, control
    self.image_size, self.num_points, self.camera_names = image_size, num_points, cameras
    self.colours, self.lighting, self.num_distractors = colours, lighting, distractors
    xml = panda.build_scene(task_cls.objects, extra=task_cls.extra,
                            num_distractors=distractors, name=task_cls.name)
    self.xml = xml
    self.mj_model = mujoco.MjModel.from_xml_string(xml)
    self.task = task_cls(self.mj_model)
    self.model = mjx.put_model(self.mj_model)
    self.controller = Controller.from_model(self.mj_model, substeps=substeps,
                                            move_steps=move_steps, hold_steps=hold_steps)
    self.action_dim = 7 if control == "ee" else 8
    # Decisions per episode: keyframes, or control steps with the same time budget.
    self.expert_period = 1 if mode == "keyframe" else self.controller.steps_per_keyframe
    self.horizon = self.task.max_keyframes * self.expert_period

    if cameras:
      self.cameras = tuple(Camera(self.mj_model, camera=c, width=image_size, height=image_size)
                           for c in cameras)
    else:
      self.cameras = ()

    self._recolour = np.array([self.task.geom(g) for g in self.task.recolourable]
                              + [self.mj_model.geom(f"distractor{i}").id
                                 for i in range(distractors)], np.int32)
    self._distractor_body = np.array(
        [self.mj_model.body(f"distractor{i}").id for i in range(distractors)], np.int32)
    self._regions = base.np_region(self.task.distractor_regions)
    self._distractor_half_z = np.array([self._half_height(i) for i in range(distractors)],
                                       np.float32)
    self.privileged_state = bool(privileged_state)
    self._task_bodies = self._find_task_bodies()
    self._data0 = self._home_data()

  def _find_task_bodies(self) -> np.ndarray:
    """Ids of the task's own bodies: neither the world, the robot's tree nor a distractor."""
    m = self.mj_model
    robot_root = m.body_rootid[m.body("link0").id]
    ids = [i for i in range(1, m.nbody) if m.body_rootid[i] != robot_root
           and not m.body(i).name.startswith("distractor")]
    if self.privileged_state and len(ids) != PRIVILEGED_BODIES:
      raise ValueError(f"privileged_state: task {self.task.name!r} has {len(ids)} bodies of its "
                       f"own ({[m.body(i).name for i in ids]}), expected {PRIVILEGED_BODIES}")
    return np.asarray(ids, np.int32)

  def privileged(self, data: mjx.Data) -> jax.Array:
    """``[PRIVILEGED_DIM]`` float32: for each task body (in body order) its world position (m)
    and the first two columns of its world rotation matrix (continuous, unlike a quaternion)."""
    idx = jnp.asarray(self._task_bodies)
    pos = data.xpos[idx]  # [2, 3]
    cols = data.xmat[idx].reshape(-1, 3, 3)[:, :, :2]  # [2, 3, 2]
    cols = jnp.swapaxes(cols, 1, 2).reshape(len(self._task_bodies), 6)  # column 0, column 1
    return jnp.concatenate([pos, cols], axis=1).reshape(-1).astype(jnp.float32)

  def _home_data(self) -> mjx.Data:
    mj_data = mujoco.MjData(self.mj_model)
    arm = np.array(self.controller.arm_qadr)
    mj_data.qpos[arm] = panda.HOME_QPOS
    mj_data.qpos[np.array(self.controller.finger_qadr)] = panda.MAX_OPENING / 2
    mj_data.ctrl[:7] = panda.HOME_QPOS
    mj_data.ctrl[7] = panda.MAX_OPENING / 2
    mujoco.mj_forward(self.mj_model, mj_data)
    return mjx.put_data(self.mj_model, mj_data)

  # --- the API ----------------------------------------------------------------------------------

  def reset(self, rng: jax.Array) -> State:
    """A new episode: random object poses (the task's documented ranges), home robot pose."""
    keys = jax.random.split(rng, 7)
    layout = base.Layout(jnp.asarray(self.mj_model.body_pos, jnp.float32),
                         jnp.asarray(self.mj_model.body_quat, jnp.float32))
    data, layout = self.task.randomise(self._data0, layout, keys[0])
    layout = self._place_distractors(layout, keys[3])
    info = {
        "step": jnp.int32(0), "rng": keys[1],
        "instruction": jax.random.randint(keys[2], (), 0, len(self.task.instructions)),
        "phase": jnp.int32(self.task.waypoint_phases[0]),
        "invalid_action": jnp.bool_(False), "clipped_action": jnp.bool_(False),
        "truncated": jnp.bool_(False),
        "body_pos": layout.body_pos, "body_quat": layout.body_quat,
    }
    if self.colours:
      info["geom_rgba"] = self._random_colours(keys[4])
    if self.lighting:
      info["light_dir"] = self._random_light(keys[5])
    model = self.model_for(info)
    # Positions only (kinematics, centres of mass, cameras and lights): what the observation
    # and the success predicate read, as ``step`` refreshes them after its physics. The first
    # step's dynamics do not depend on the rest (``mjx.step`` runs the whole forward pass from
    # qpos/qvel/ctrl again). A full ``mjx.forward`` here (collisions, constraints, solver) would
    # double the reset's compile time (water_plants: 21 s -> 9 s) for fields nothing reads.
    data = mjx.camlight(model, mjx.com_pos(model, mjx.kinematics(model, data)))
    success = self.task.success(data).astype(jnp.float32)
    return State(data=data, obs=self._observe(model, data, info, keys[6]), reward=jnp.float32(0.0),
                 done=jnp.float32(0.0), metrics={"success": success}, info=info)

  def step(self, state: State, action: jax.Array) -> State:
    """Applies one action (see the class docstring); a done state is returned unchanged."""
    action = jnp.asarray(action)
    if action.shape != (self.action_dim,):
      raise ValueError(f"action must have shape ({self.action_dim},) for control="
                       f"{self.control!r} (one environment; vmap for a batch), got {action.shape}")
    action, invalid, clipped = self._sanitise(state.data, action.astype(jnp.float32))
    model = self.model_for(state.info)
    data = self._apply(model, state.data, action)
    data = mjx.kinematics(model, data)  # poses of the final physics state, for obs/success
    success = self.task.success(data)
    step = state.info["step"] + 1
    done = success | (step >= self.horizon)
    rng, k_obs = jax.random.split(state.info["rng"])
    info = dict(state.info, step=step, rng=rng, invalid_action=invalid, clipped_action=clipped,
                phase=self._phase(step), truncated=done & ~success)
    new = State(data=data, obs=self._observe(model, data, info, k_obs),
                reward=success.astype(jnp.float32), done=done.astype(jnp.float32),
                metrics={"success": success.astype(jnp.float32)}, info=info)
    frozen = state.done > 0
    new = jax.tree.map(lambda old, cur: jnp.where(frozen, old, cur), state, new)
    return new.replace(reward=jnp.where(frozen, 0.0, new.reward))

  def expert(self, state: State) -> tuple[jax.Array, jax.Array]:
    """The scripted expert's next action [7] (float32) and its plan phase (int32).

    Keyframe mode: the delta from the current TCP pose to the next waypoint (recomputed from
    the current state, so errors do not accumulate). Dense mode: a bounded step towards it, each
    waypoint getting the time of one keyframe.
    """
    if self.control != "ee":
      raise NotImplementedError("the scripted experts drive control='ee'")
    k = jnp.minimum(state.info["step"] // self.expert_period, self.task.num_waypoints - 1)
    wp = self.task.waypoints(state.data)
    pos, rot = self.controller.ee_pose(state.data)
    dpos = wp.pos[k] - pos
    rotvec = rotation_error(wp.rot[k], rot)
    if self.mode == "dense":
      max_pos, max_rot = DENSE_EXPERT_STEP
      dpos = dpos * jnp.minimum(1.0, max_pos / jnp.maximum(jnp.linalg.norm(dpos), 1e-9))
      rotvec = rotvec * jnp.minimum(1.0, max_rot / jnp.maximum(jnp.linalg.norm(rotvec), 1e-9))
    drot = mat_to_euler(rotvec_to_mat(rotvec))
    action = jnp.concatenate([dpos, drot, wp.grip[k][None]]).astype(jnp.float32)
    return action, jnp.asarray(self.task.waypoint_phases, jnp.int32)[k]

  def model_for(self, info: dict) -> mjx.Model:
    """The ``mjx.Model`` of one episode: the scene with its fixtures where ``reset`` put them."""
    return self.model.replace(body_pos=info["body_pos"], body_quat=info["body_quat"])

  def instruction(self, state: State) -> str:
    """The episode's language instruction (host side; one unbatched state)."""
    return self.task.instructions[int(state.info["instruction"])]

  # --- inside step ------------------------------------------------------------------------------

  def _phase(self, step: jax.Array) -> jax.Array:
    k = jnp.minimum(step // self.expert_period, self.task.num_waypoints - 1)
    return jnp.asarray(self.task.waypoint_phases, jnp.int32)[k]

  def _limits(self) -> jax.Array:
    if self.control == "ee":
      pos, rot = EE_ACTION_LIMITS[self.mode]
      return jnp.array([pos] * 3 + [rot] * 3)
    return jnp.full((7,), JOINT_ACTION_LIMITS[self.mode])

  def _sanitise(self, data: mjx.Data, action: jax.Array):
    """NaN/inf actions become a hold (no motion, gripper unchanged); the rest is clipped."""
    grip_now = data.ctrl[7] / (panda.MAX_OPENING / 2)
    hold = jnp.concatenate([jnp.zeros(self.action_dim - 1), grip_now[None]])
    invalid = ~jnp.all(jnp.isfinite(action))
    action = jnp.where(invalid, hold, action)
    limits = self._limits()
    clipped_action = jnp.concatenate([jnp.clip(action[:-1], -limits, limits),
                                      jnp.clip(action[-1:], 0.0, 1.0)])
    clipped = jnp.any(clipped_action != action)
    return clipped_action, invalid, clipped

  def _apply(self, model: mjx.Model, data: mjx.Data, action: jax.Array) -> mjx.Data:
    ctl, grip = self.controller, action[-1]
    if self.control == "joint":
      q_target = ctl.arm_qpos(data) + action[:7]
      if self.mode == "keyframe":
        return ctl.move_to_joints(model, data, q_target, grip)
      return ctl.joint_step(model, data, q_target, grip)
    pos, rot = ctl.ee_pose(data)
    pos_target, rot_target = pos + action[:3], euler_to_mat(action[3:6]) @ rot
    if self.mode == "keyframe":
      return ctl.move_to_pose(model, data, pos_target, rot_target, grip)
    return ctl.pose_step(model, data, pos_target, rot_target, grip)

  def _observe(self, model: mjx.Model, data: mjx.Data, info: dict, rng: jax.Array) -> dict:
    state = self.controller.robot_state(data)
    if self.privileged_state:
      state = jnp.concatenate([state, self.privileged(data)])
    obs = {"state": state, "joint_pos": self.controller.joint_pos(data)}
    depth0 = None
    for i, (name, cam) in enumerate(zip(self.camera_names, self.cameras)):
      rgb, depth = cam.render(model, data, geom_rgba=info.get("geom_rgba"),
                              light_dir=info.get("light_dir"))
      obs[geometry.sim_obs_key("image", i, name)] = rgb
      obs[geometry.sim_obs_key("depth", i, name)] = depth
      depth0 = depth if i == 0 else depth0
    if self.cameras:
      obs["point_cloud"] = self.cameras[0].point_cloud(data, depth0, rng, self.num_points,
                                                       frame="world", bounds=self.point_bounds)
    return obs

  # --- domain variation -------------------------------------------------------------------------

  def _random_colours(self, rng: jax.Array) -> jax.Array:
    """[ngeom, 4] colours: the model's, with recolourable geoms and distractors redrawn."""
    rgba = jnp.asarray(self.mj_model.geom_rgba, jnp.float32)
    if not self._recolour.size:
      return rgba
    rgb = jax.random.uniform(rng, (self._recolour.size, 3), minval=0.1, maxval=0.95)
    return rgba.at[self._recolour, :3].set(rgb)

  def _random_light(self, rng: jax.Array) -> jax.Array:
    """[3] unit direction the light travels: from above, elevation 35-85 degrees, any azimuth."""
    k_az, k_el = jax.random.split(rng)
    az = jax.random.uniform(k_az, (), minval=-jnp.pi, maxval=jnp.pi)
    el = jax.random.uniform(k_el, (), minval=np.deg2rad(35), maxval=np.deg2rad(85))
    return -jnp.array([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])

  def _place_distractors(self, layout: base.Layout, rng: jax.Array) -> base.Layout:
    if not self.num_distractors:
      return layout
    k_region, k_xy, k_yaw = jax.random.split(rng, 3)
    n = self.num_distractors
    region = jnp.asarray(self._regions)[jax.random.randint(k_region, (n,), 0, len(self._regions))]
    xy = jax.random.uniform(k_xy, (n, 2), minval=region[:, 0], maxval=region[:, 1])
    # Resting on the table (capsules lie along z, on their end).
    pos = jnp.concatenate([xy, jnp.asarray(self._distractor_half_z)[:, None]], axis=1)
    yaw = jax.random.uniform(k_yaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
    quat = jax.vmap(base.yaw_quat)(yaw)
    idx = jnp.asarray(self._distractor_body)
    return base.Layout(layout.body_pos.at[idx].set(pos), layout.body_quat.at[idx].set(quat))

  def _half_height(self, i: int) -> float:
    """Half extent along z of distractor ``i`` (m)."""
    g = self.mj_model.geom(f"distractor{i}").id
    size, kind = self.mj_model.geom_size[g], self.mj_model.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
      return float(size[2])
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
      return float(size[0] + size[1])
    return float(size[0])


def make(task: str, **options) -> Env:
  """``Env(task, **options)``: see :class:`Env` for the options."""
  return Env(task, **options)


class CountingJit:
  """``jax.jit(fn)`` that counts its traces, so a caller can tell the calls that compiled.

  The jitted function keeps ``fn``'s name: the compiled program is ``jit_<name>``, the same
  whichever module builds it (JAX's persistent compilation cache keys on the program).
  """

  def __init__(self, fn: Callable, **jit_kwargs):
    self.traces = 0

    @functools.wraps(fn)
    def traced(*args):
      self.traces += 1
      return fn(*args)

    self._fn = jax.jit(traced, **jit_kwargs)

  def __call__(self, *args):
    return self._fn(*args)


class Batched(NamedTuple):
  """An env's batched functions, each ``jax.jit(jax.vmap(...))`` (a :class:`CountingJit`).

  Attributes:
    env: the :class:`Env`.
    reset: rngs [B, 2] (or [B] typed keys) -> :class:`State` with a leading axis B.
    step: (State [B], action [B, A]) -> State [B].
    expert: State [B] -> (action [B, 7] float32, plan phase [B] int32).
  """
  env: Env
  reset: CountingJit
  step: CountingJit
  expert: CountingJit


def batched(env: Env) -> Batched:
  """The batched reset, step and expert of ``env``.

  Collection (:mod:`fisjax.datagen.collect`), evaluation (:mod:`fisjax.eval`) and the tests all
  build them here, so that equal envs at equal batch sizes give the same programs: with JAX's
  persistent compilation cache on (``config.train.compilation_cache_dir``, which ``train.py``
  and ``eval.py`` both use), ``eval.py`` loads the env programs that the dataset collection in
  ``train.py`` compiled instead of compiling them again (an MJX step with the camera takes
  30-60 s to compile on a CPU core). The functions are built, not compiled: each compiles on its
  first call.
  """
  return Batched(env, CountingJit(jax.vmap(env.reset)), CountingJit(jax.vmap(env.step)),
                 CountingJit(jax.vmap(env.expert)))


def hold_action(batch: int, action_dim: int = 7) -> jax.Array:
  """[B, A] "do nothing": zero motion, gripper open."""
  return jnp.tile(jnp.concatenate([jnp.zeros(action_dim - 1), jnp.ones(1)]), (batch, 1))


def warm_up(fns: Batched, batch: int) -> None:
  """Compiles (or loads) ``fns``' reset, step and expert at batch size ``batch``, in that order,
  on throwaway inputs.

  Collection and evaluation both call this before their first episode of a task. JAX names a
  program's private functions by the order in which its traces meet them, and those names are
  part of the persistent compilation cache's key: two processes only share an env's programs
  when they trace them in the same order (measured: tracing two tasks' envs in two threads at
  once, or the expert between reset and step, made some programs miss).
  """
  state = fns.reset(jax.random.split(jax.random.PRNGKey(0), batch))
  hold = hold_action(batch, fns.env.action_dim)
  state = fns.step(state, hold)
  jax.block_until_ready(fns.step(state, hold))  # a step's output fed back may compile once more
  if fns.env.control == "ee":
    jax.block_until_ready(fns.expert(state))


def trace_warm_up(fns: Batched, batch: int) -> list[Callable[[], Any]]:
  """What :func:`warm_up` traces, traced and lowered in its order, without compiling: the
  ``compile`` callables of the lowered programs, to call later (in another thread, outside a
  lock that :func:`warm_up` would have to hold while XLA compiles).

  The programs are traced on abstract inputs of the shapes, dtypes and weak types that
  :func:`warm_up`'s calls pass, so the traces (and the names in the programs: see
  :func:`warm_up`) are its own, and the calls that follow the compile load nothing and trace
  nothing: jit's caches hold the traces, the lowerings and, once compiled, the executables.
  """
  def like(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type),
                        tree)

  traced = [fns.reset._fn.trace(jax.random.split(jax.random.PRNGKey(0), batch))]
  hold = hold_action(batch, fns.env.action_dim)
  traced.append(fns.step._fn.trace(like(traced[0].out_avals), hold))
  state = like(traced[1].out_avals)
  if state != like(traced[0].out_avals):  # a step's output fed back: another program
    traced.append(fns.step._fn.trace(state, hold))
  if fns.env.control == "ee":
    traced.append(fns.expert._fn.trace(state))
  return [t.lower().compile for t in traced]
