"""How an action's translation is expressed to the model: offsets (the paper) or target positions.

``config.model.action_translation``:

- ``"relative"`` (the paper, section 3.1): ``action[:3] = [dx, dy, dz]``, the offset (m, world
  frame) from the current end-effector position. What the robot, the sim and the datasets use.
- ``"absolute"`` (beyond the paper): the model predicts the target position itself,
  ``state[:3] + [dx, dy, dz]``. The data pipeline converts every stored offset with the state of
  its own step, before the normalisation statistics are computed; the policy converts its
  targets back into offsets from the observed state before they leave ``policy_fn`` or the
  runner, so robots and the sim still receive offsets. Rotation and gripper are unchanged.

Why an option: with offsets, a policy that misses the approach repeats the demonstration's next
move from wherever it ended up (docs/experiments/long_moves.md);
a target position tied to the objects does not depend on where the arm is, which is how the
scripted expert (and the tolerance table's perturbed expert) recovers.

Both conversions assume that ``state[:3]`` is the end-effector position in the frame of the
action's translation (true of the built-in suite: ``config.model.state_dim``'s docs). Every
function works on NumPy arrays with NumPy and on JAX arrays under ``jit``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

TRANSLATIONS = ("relative", "absolute")
#: Action dimensions of the translation, and the state dimensions of the end-effector position.
POSITION = slice(0, 3)


def translation(model_config) -> str:
  """``config.model.action_translation`` ("relative" when absent: configs older than the option),
  checked: ValueError naming the field."""
  value = model_config.get("action_translation", "relative")
  if value not in TRANSLATIONS:
    raise ValueError(f"config.model.action_translation: expected one of {TRANSLATIONS}, got "
                     f"{value!r}")
  if value == "absolute" and min(model_config.action_dim, model_config.state_dim) < 3:
    raise ValueError("config.model.action_translation='absolute' needs action_dim and "
                     f"state_dim >= 3 (xyz first), got {model_config.action_dim} and "
                     f"{model_config.state_dim}")
  return value


def _xp(x):
  return np if isinstance(x, np.ndarray) else jnp


def to_absolute(action, state):
  """Offsets -> targets, step by step: ``action [T, A]``, ``state [T, S]`` (the state each action
  was taken from) -> ``[T, A]`` with ``[:, :3] = state[:, :3] + action[:, :3]``."""
  xp = _xp(action)
  return xp.concatenate([state[..., POSITION] + action[..., POSITION], action[..., 3:]], axis=-1)


def to_relative(actions, state):
  """Targets -> offsets from the observed ``state [..., S]``.

  ``actions`` is one action ``[..., A]`` (offset from ``state``) or a chunk ``[..., H, A]``
  executed open loop: its first target is taken from ``state``, each later one from the target
  before it (the pose the arm reaches when it follows the chunk). Rotation and gripper pass
  through.
  """
  xp = _xp(actions)
  pos = actions[..., POSITION]
  here = state[..., POSITION]
  if actions.ndim == state.ndim:
    prev = here
  elif actions.ndim == state.ndim + 1:
    prev = xp.concatenate([here[..., None, :], pos[..., :-1, :]], axis=-2)
  else:
    raise ValueError(f"to_relative: actions of shape {tuple(actions.shape)} and state of shape "
                     f"{tuple(state.shape)}; expected [..., A] or [..., H, A] beside [..., S]")
  return xp.concatenate([pos - prev, actions[..., 3:]], axis=-1)
