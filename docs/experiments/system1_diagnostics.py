"""Two diagnostics of a trained run on its own training batches (docs/experiments/single_task.md).

    python docs/experiments/system1_diagnostics.py timesteps RUN_DIR   # does System 1 read x_t?
    python docs/experiments/system1_diagnostics.py phase RUN_DIR       # where the errors are
    python docs/experiments/system1_diagnostics.py moves RUN_DIR       # System 1 by sub-task

``timesteps``: L_fast (System 1's training loss, normalised units) with every draw at one
timestep t, for t from 0 (x_t is nearly the clean action: copying it is almost exact) to T-1
(pure noise). A loss that does not fall towards t = 0 means System 1 ignores x_t and regresses
the action from the observation alone.

``phase``: splits the decisions by whether System 2's teacher-forced greedy plan (the sub-task
text before the action tokens, e.g. "grasp the phone") is exact, and gives the translation
error (mm, first action of the chunk) of System 1 and of System 2's tokens decoded from the
prompt (``Variant.decode_actions``) on each part.

``moves``: System 1's translation error on the decisions with ``j = 0`` (System 2's step is
System 1's, so the plan's label is the decision's sub-task), by label and by whether the
demonstrated move is longer than 5 cm.
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from fisjax import models, tokenizers
from fisjax.data import normalization, pipeline
from fisjax.eval.offline import action_token_positions, make_predict_fn
from fisjax.inference import policy as policy_lib

BATCHES = 16
TIMESTEPS = (0, 10, 25, 50, 75, 99)


def timesteps(policy):
  c = policy.config.model
  model = models.get(c)
  r = int(c.diffusion.repeated_diffusion_steps)

  @jax.jit
  def per_t(params, batch, rng):
    k2, k1, kn = jax.random.split(rng, 3)
    s2 = model.teacher_forced(params, batch["s2_obs"], k2)
    b, h, a = batch["actions"].shape
    noise = jax.random.normal(kn, (b, r, h, a))
    return jnp.stack([model.fast_loss(params, s2, batch["s1_obs"], batch["actions"],
                                      batch["action_mask"], jnp.full((b, r), t, jnp.int32),
                                      noise, k1) for t in TIMESTEPS])

  with pipeline.make_train_loader(policy.config, log=lambda _: None) as loader:
    loss = np.mean([per_t(policy.params, batch, jax.random.PRNGKey(i))
                    for i, batch in zip(range(BATCHES), loader)], axis=0)
  print(f"step {policy.step}: L_fast at t = " + ", ".join(
      f"{t}: {v:.4f}" for t, v in zip(TIMESTEPS, loss)))


def phase(policy):
  config = policy.config
  c = config.model
  post = policy.policy_fn()
  _, action_tok = tokenizers.make_tokenizers(c)
  n = c.action_chunk * c.action_dim
  predict = make_predict_fn(c)
  plan_right, s1_mm, decoded_mm = [], [], []
  with pipeline.make_train_loader(config, log=lambda _: None) as loader:
    for i, batch in zip(range(BATCHES), loader):
      chunk, _, next_id, decoded = jax.device_get(predict(
          policy.params, batch["s2_obs"], batch["s1_obs"], jax.random.PRNGKey(i)))
      tokens = np.asarray(batch["s2_obs"]["tokens"])
      targets = np.asarray(batch["s2_obs"]["target_mask"])
      pos = np.stack([action_token_positions(m, n) for m in targets])
      for row, m in enumerate(targets):
        plan = np.flatnonzero(m)
        plan = plan[plan < pos[row, 0]]
        plan_right.append(bool(np.all(next_id[row, plan - 1] == tokens[row, plan])))
      rows = np.arange(len(pos))[:, None]
      tok_true = action_tok.decode(tokens[rows, pos]).reshape(chunk.shape)
      demo = np.asarray(normalization.unnormalize(batch["actions"], post.stats["action"]))
      mm = lambda pred, true: 1e3 * np.linalg.norm(
          (np.asarray(post.postprocess(pred, None)) - true)[:, 0, :3], axis=1)
      s1_mm.append(mm(chunk, demo))
      decoded_mm.append(mm(decoded, np.asarray(post.postprocess(tok_true, None))))
  right = np.array(plan_right)
  s1_mm, decoded_mm = np.concatenate(s1_mm), np.concatenate(decoded_mm)
  print(f"step {policy.step}, {len(right)} decisions")
  for name, sel in (("plan exact", right), ("plan wrong", ~right)):
    print(f"  {name}: {sel.sum()} decisions; System 1 {s1_mm[sel].mean():.1f} mm, "
          f"System 2's tokens decoded {decoded_mm[sel].mean():.1f} mm")


def moves(policy):
  config = policy.config
  c = config.model
  post = policy.policy_fn()
  n = c.action_chunk * c.action_dim
  predict = make_predict_fn(c)
  text_tok, _ = tokenizers.make_tokenizers(c)
  err, length = {}, {}
  with pipeline.make_train_loader(config, return_info=True, log=lambda _: None) as loader:
    for i, batch in zip(range(BATCHES), loader):
      chunk = jax.device_get(predict(policy.params, batch["s2_obs"], batch["s1_obs"],
                                     jax.random.PRNGKey(i)))[0]
      demo = np.asarray(normalization.unnormalize(batch["actions"], post.stats["action"]))
      s1 = np.asarray(post.postprocess(chunk, None))
      targets = np.asarray(batch["s2_obs"]["target_mask"])
      tokens = np.asarray(batch["s2_obs"]["tokens"])
      for row in np.flatnonzero(np.asarray(batch["info"]["j"]) == 0):
        plan = np.flatnonzero(targets[row])
        plan = plan[plan < action_token_positions(targets[row], n)[0]]
        move = 1e3 * np.linalg.norm(demo[row, 0, :3])
        label = text_tok.decode(tokens[row, plan]).strip()
        key = f"{label!r}, move {'>' if move > 50 else '<='} 5 cm"
        err.setdefault(key, []).append(1e3 * np.linalg.norm(s1[row, 0, :3] - demo[row, 0, :3]))
        length.setdefault(key, []).append(move)
  print(f"step {policy.step}")
  for key in sorted(err):
    print(f"  {key}: {len(err[key])} decisions, moves {np.mean(length[key]):.0f} mm on average, "
          f"System 1 {np.mean(err[key]):.1f} mm off")


if __name__ == "__main__":
  which, workdir = sys.argv[1], sys.argv[2]
  {"timesteps": timesteps, "phase": phase, "moves": moves}[which](policy_lib.load_policy(workdir))
