"""Does System 1 read its inputs? A batch of 32 equal observations but for one input, whose
demonstrated dy is 0.8 x that input: the real train step, then sampled actions on 9 new values.

    python docs/experiments/state_conditioning.py [STEPS=300] [state|points]

``state``: the input is state[1]; ``points``: the whole cloud shifted by 0.3 m x the input along
y. Micro sizes (tests/_model_testing.py). Prints L_fast while training and the slope of the
sampled dy against the input (0.8: the input is read; 0: ignored).
"""

import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [os.path.join(ROOT, "tests"), ROOT]

import _model_testing as mt  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from fisjax import losses, models, sampling  # noqa: E402
from fisjax.training import optimizer as optimizer_lib  # noqa: E402
from fisjax.training import sharding, train_step  # noqa: E402

BATCH, SLOPE = 32, 0.8


def with_input(obs: dict, u: np.ndarray, which: str) -> dict:
  """The first len(u) of ``obs`` with ``which`` set from ``u`` [n]."""
  out = {k: np.array(v[:len(u)]) for k, v in obs.items()}
  if which == "state":
    out["state"][:, 1] = u
  else:
    out["point_cloud"][..., 1] += 0.3 * u[:, None]
  return out


def main(steps: int, which: str) -> float:
  config = mt.micro_config()
  for k, v in {"steps": steps, "warmup_steps": 10, "learning_rate": 3e-3,
               "ema_decay": 0.0}.items():
    config.train[k] = v
  mc = config.model
  batch = mt.random_batch(mc, BATCH, seed=0)
  u = np.random.default_rng(1).uniform(-1, 1, BATCH).astype(np.float32)
  for part in ("s2_obs", "s1_obs"):  # every example the first's, but for the input
    same = {k: np.repeat(v[:1], BATCH, axis=0) for k, v in batch[part].items()}
    batch[part] = with_input(same, u, which)
  batch["actions"] = np.zeros((BATCH, mc.action_chunk, mc.action_dim), np.float32)
  batch["actions"][..., 1] = SLOPE * u[:, None]
  batch["action_mask"] = np.ones((BATCH, mc.action_chunk), bool)

  mesh = sharding.make_mesh(config.train.mesh)
  optimizer = optimizer_lib.make_optimizer(config.train)
  step = mt.fast_jit(train_step.make_train_step(config, losses.fis_loss, optimizer, mesh))
  state = mt.fast_jit(lambda r: train_step.init_train_state(
      config, models.init_params, optimizer, r))(jax.random.PRNGKey(0))
  t0 = time.time()
  for i in range(steps):
    state, metrics = step(state, batch)
    if i % 50 == 0 or i == steps - 1:
      print(f"step {i}: L_fast {float(metrics['l_fast']):.2e} ({time.time() - t0:.0f} s)")

  test_u = np.linspace(-1, 1, 9).astype(np.float32)
  obs = {**with_input(batch["s2_obs"], test_u, which),
         **with_input(batch["s1_obs"], test_u, which)}
  sample = jax.jit(lambda p, o, r: sampling.sample_actions(p, mc, r, o)[0])
  dy = np.asarray(sample(state["params"], obs, jax.random.PRNGKey(5)))[:, 0, 1]
  slope = float(np.polyfit(test_u, dy, 1)[0])
  print(f"sampled dy at {test_u.round(2).tolist()}: {dy.round(3).tolist()}; slope {slope:.3f} "
        f"(demonstrated {SLOPE})")
  return slope


if __name__ == "__main__":
  main(int(sys.argv[1]) if len(sys.argv) > 1 else 300, sys.argv[2] if len(sys.argv) > 2 else
       "state")
