"""The MJX manipulation suite: a Franka Panda, ten RLBench-like tasks and scripted experts.

    env = fisjax.sim.make("close_box", mode="keyframe")
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, action)     # action [7]: dx dy dz droll dpitch dyaw gripper

See ``docs/sim.md`` for the robot, the action space, the two drive modes and how to add a task.
"""

from fisjax.sim.env import Env, State, make
from fisjax.sim.tasks import TASKS

__all__ = ["Env", "State", "TASKS", "make"]
