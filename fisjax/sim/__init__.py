"""The MJX manipulation suite: a Franka Panda, ten RLBench-like tasks and scripted experts.

    env = fisjax.sim.make("close_box", mode="keyframe")
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, action)     # action [7]: dx dy dz droll dpitch dyaw gripper

See ``docs/sim.md`` for the robot, the action space, the two drive modes and how to add a task.
"""

import contextlib
import io

# mujoco.mjx prints "Failed to import warp" (its optional CUDA backend) to stdout on import when
# warp is absent, as it is on every CPU install; fisjax uses MJX's JAX backend, so hide that line.
with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx  # noqa: F401

from fisjax.sim.env import (
  PRIVILEGED_DIM,
  Batched,
  Env,
  State,
  batched,
  make,
  state_dim,
  trace_warm_up,
  warm_up,
)
from fisjax.sim.tasks import TASKS

__all__ = ["PRIVILEGED_DIM", "Batched", "Env", "State", "TASKS", "batched", "make",
           "state_dim", "trace_warm_up", "warm_up"]
