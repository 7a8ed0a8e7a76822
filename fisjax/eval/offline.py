"""How far a trained policy's actions are from its own demonstrations, without the simulator.

    python -m fisjax.eval.offline --workdir runs/tiny [--batches 16 --step 800 --set model.K=V]
    python -m fisjax.eval.offline --workdir runs/tiny --data-dir held_out/  # other episodes

Batches come from the run's own training loader (the same datasets, windows and System 2
offsets ``j`` as training), or with ``--data-dir`` from other episodes of its first dataset
(held-out ones, say), read with the checkpoint's statistics. For every decision in them it
compares two predictions with the demonstrated action, in robot units:

* **System 1**: the chunk sampled by prefix-cached denoising, what the policy executes. System
  2's latent comes from the window's older observation (``j`` control steps back, as in
  training) and System 1 reads the fresh one. Rows per ``j`` show how much the latent's age
  costs.
* **System 2**: its action tokens, greedy under teacher forcing (each token predicted from the
  true tokens before it, exactly what ``L_slow`` trains and ``action_token_accuracy`` counts),
  decoded to bin centres. Compared with its own targets, the demonstration of the window's
  System 2 step.
* **System 2, decoded**: the same tokens decoded greedily from the prompt alone, each from the
  tokens it wrote before (the plan first, where it was trained with one), as the OpenVLA-like
  baseline executes them. Teacher forcing hands each token the true ones before it (dy given
  the true dx), so the decoded row, not the teacher-forced one, is the fair comparison with
  System 1.

The demonstrations compared are the training targets un-normalised, so what the normalisation's
bounds clip away is missing from both sides: a motion the bounds clip (``clip_share`` in the
statistics, ``python -m fisjax.data.stats``) is invisible here.

Errors about as large as a policy that never moves mean the model has not fit its data (more
steps, a larger model); small errors here and failures in closed loop point at the rollout
(compounding drift, the latent's age, observations that differ from the data), which
``python -m fisjax.eval.imitation`` then locates task by task in the simulator. Works on any
dataset the run trained on, real robots' included; the translation / rotation / gripper
columns assume the 7-D end-effector layout ``dx dy dz (m), droll dpitch dyaw (rad), gripper``
of the sim suite (and of OpenVLA's datasets), other action spaces get the per-dimension errors.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fisjax import actions as actions_lib
from fisjax import models
from fisjax.eval import imitation


@dataclasses.dataclass
class Errors:
  """One head's errors over a group of decisions.

  Attributes:
    head: ``"system1"``, ``"system2_tokens"`` or ``"never_moves"`` (a zero action).
    group: ``"all"`` or ``"j=<offset>"`` (System 2's observation that many steps older).
    decisions: (sample, chunk step) pairs compared.
    abs_error: [A] mean |prediction - demonstration| per action dimension (robot units).
    gap: translation / rotation / gripper summary (:class:`fisjax.eval.imitation.Gap`) for
      7-D end-effector actions, else None.
    slope: [A] least-squares slope of the prediction regressed on the demonstration, per
      dimension: 1 when the head follows the demonstrations' variation, 0 when it ignores it
      (a mean-squared-error fit reaches the share of the variation it can explain); NaN where
      the demonstrations do not vary.
  """
  head: str
  group: str
  decisions: int
  abs_error: np.ndarray
  gap: imitation.Gap | None
  slope: np.ndarray


def follow_slope(pred: np.ndarray, demo: np.ndarray) -> np.ndarray:
  """Per dimension, ``cov(pred, demo) / var(demo)`` over the decisions (float64; NaN where
  ``demo`` is constant). Args: ``pred``, ``demo`` [N, A]. Returns: [A]."""
  pred, demo = np.asarray(pred, np.float64), np.asarray(demo, np.float64)
  dp, dd = pred - pred.mean(0), demo - demo.mean(0)
  var = np.mean(dd * dd, axis=0)
  with np.errstate(invalid="ignore", divide="ignore"):
    return np.where(var > 0, np.mean(dp * dd, axis=0) / np.where(var > 0, var, 1.0), np.nan)


def action_token_positions(target_mask: np.ndarray, n: int) -> np.ndarray | None:
  """Where a sequence's ``n`` action tokens are: the last ``n`` targets before the final eos
  (:func:`fisjax.tokenizers.build_prompt` lays out ``prompt, [plan], actions, eos``).

  Args:
    target_mask: [L] bool.
    n: action tokens per sequence (``action_chunk * action_dim``).

  Returns:
    [n] int positions, or None when the sequence has fewer than ``n + 1`` targets (no action
    targets, e.g. a run trained without them).
  """
  targets = np.flatnonzero(np.asarray(target_mask, bool))
  if targets.size < n + 1:
    return None
  return targets[-(n + 1):-1]


def make_predict_fn(model_config, jit=jax.jit):
  """``jit(params, s2_obs, s1_obs, rng) -> (system1 [B, H, A], next_action_id [B, L],
  next_id [B, L], decoded [B, H, A])``: System 1's sampled chunk (normalised), System 2's
  teacher-forced greedy next token at every position, restricted to the action ids and
  unrestricted (position ``i`` predicts token ``i + 1``), and System 2's action tokens decoded
  from the prompt alone (normalised bin centres, :meth:`Variant.decode_actions`)."""
  c = model_config
  model = models.get(c)
  vocab, bins = c.llm.vocab_size, c.action_tokens.n_bins

  def predict(params, s2_obs, s1_obs, rng):
    k2, k1, kd = jax.random.split(rng, 3)
    s2 = model.teacher_forced(params, s2_obs, k2)
    prompt = {k: v for k, v in s2_obs.items() if k != "target_mask"}
    prompt["token_mask"] = s2_obs["token_mask"] & ~s2_obs["target_mask"]
    decoded = model.decode_actions(params, prompt, kd)
    if model.action_spec.has_system1:
      chunk = model.system1(params, s1_obs, model.aux_of(s2), k1)
    else:  # no System 1: its rows are left out
      chunk = jnp.zeros(s2.latent.shape[:1] + (c.action_chunk, c.action_dim), jnp.float32)
    logits = s2.logits.astype(jnp.float32)
    next_action = vocab - bins + jnp.argmax(logits[..., vocab - bins:], axis=-1)
    return (chunk, next_action.astype(jnp.int32), jnp.argmax(logits, axis=-1).astype(jnp.int32),
            decoded)

  return jit(predict)


def _errors(head: str, group: str, pred: np.ndarray, demo: np.ndarray) -> Errors:
  """:class:`Errors` of ``pred`` vs ``demo``, both [N, A] robot units."""
  gap = None
  if pred.shape[-1] == 7:
    gap = imitation.action_gap(group, head, pred[None], demo[None], np.ones((1, len(pred)), bool))
  return Errors(head=head, group=group, decisions=len(pred),
                abs_error=np.mean(np.abs(pred - demo), axis=0), gap=gap,
                slope=follow_slope(pred, demo))


def offline_errors(policy, batches: int = 16, seed: int = 0, log=print,
                   jit=jax.jit, data_dir: str | None = None) -> dict[str, Any]:
  """System 1's and System 2's errors on ``batches`` training batches (module docstring).

  Args:
    policy: a :class:`fisjax.inference.policy.Policy` (``fisjax.load_policy(workdir)``).
    batches: how many of the run's training batches (``config.data.batch_size`` each).
    seed: the diffusion noise.
    log: where progress goes.
    jit: how the prediction is compiled (tests pass a faster-compiling ``jax.jit``).
    data_dir: other episodes instead of the training data (e.g. held-out ones): a tfds
      ``data_dir`` holding a dataset of the run's first dataset's name and format, read alone,
      each window once, normalised with the checkpoint's statistics.

  Returns:
    ``{"errors": [Errors], "token_accuracy": float}``: rows for System 1 (all decisions and
    per ``j``), System 2's decoded tokens, and a zero action; ``token_accuracy`` is the
    fraction of action tokens whose unrestricted greedy prediction is exact (the training
    metric ``action_token_accuracy``), NaN when the data has no action targets.
  """
  from fisjax import tokenizers  # noqa: PLC0415
  from fisjax.data import normalization, pipeline  # noqa: PLC0415

  if batches < 1:
    raise ValueError(f"batches: expected at least 1, got {batches}")
  config = policy.config if data_dir is None else _on_episodes(policy.config, data_dir)
  c = config.model
  names = [d.name for d in config.data.datasets]
  post = [policy.policy_fn(dataset=n) for n in names]  # each dataset's statistics
  # Other episodes are read with the statistics the policy un-normalises with, not their own.
  norm_stats = None if data_dir is None else {n: p.stats for n, p in zip(names, post)}
  _, action_tok = tokenizers.make_tokenizers(c)
  predict = make_predict_fn(c, jit)
  n_tok = c.action_chunk * c.action_dim
  has_s1 = models.get(c).action_spec.has_system1
  s1_pred, s1_demo, s1_j, s2_pred, s2_true, s2_decoded = [], [], [], [], [], []
  exact, counted = 0, 0
  with pipeline.make_train_loader(config, return_info=True, log=lambda _: None,
                                  norm_stats=norm_stats) as loader:
    for i, batch in zip(range(batches), loader):
      chunk, next_action, next_any, decoded = jax.device_get(predict(
          policy.params, batch["s2_obs"], batch["s1_obs"], jax.random.PRNGKey(seed + i)))
      tokens, target = batch["s2_obs"]["tokens"], batch["s2_obs"]["target_mask"]
      where = [action_token_positions(m, n_tok) for m in target]
      has_tok = np.array([w is not None for w in where])
      pos = np.stack([w if w is not None else np.ones(n_tok, int) for w in where])
      idx = np.arange(len(pos))[:, None]
      exact += int(np.sum((next_any[idx, pos - 1] == tokens[idx, pos])[has_tok]))
      counted += int(has_tok.sum()) * n_tok
      chunk_shape = (len(pos), c.action_chunk, c.action_dim)
      tok_pred = action_tok.decode(next_action[idx, pos - 1]).reshape(chunk_shape)
      tok_true = action_tok.decode(tokens[idx, pos]).reshape(chunk_shape)
      for d, p in enumerate(post):  # each dataset's statistics for its samples
        sel = batch["info"]["dataset"] == d
        valid = np.asarray(batch["action_mask"], bool) & sel[:, None]
        # Absolute targets (config.model.action_translation) are compared as offsets from the
        # batch's state, like the robot receives them; None (unused) for the paper's offsets.
        state = _robot_state(batch, p) if p.absolute else None
        if has_s1:
          s1_pred.append(np.asarray(p.postprocess(chunk, state))[valid])
          demo = normalization.unnormalize(batch["actions"], p.stats["action"])
          if state is not None:
            demo = actions_lib.to_relative(np.asarray(demo), state)
          s1_demo.append(np.asarray(demo)[valid])
          s1_j.append(np.broadcast_to(batch["info"]["j"][:, None], valid.shape)[valid])
        tok = sel & has_tok
        s2_pred.append(np.asarray(p.postprocess(tok_pred, state))[tok].reshape(-1, c.action_dim))
        s2_true.append(np.asarray(p.postprocess(tok_true, state))[tok].reshape(-1, c.action_dim))
        s2_decoded.append(np.asarray(p.postprocess(decoded, state))[tok].reshape(-1, c.action_dim))
      log(f"offline: batch {i + 1}/{batches}")
  rows = []
  if has_s1:
    pred, demo, j = np.concatenate(s1_pred), np.concatenate(s1_demo), np.concatenate(s1_j)
    rows.append(_errors("system1", "all", pred, demo))
    rows += [_errors("system1", f"j={v}", pred[j == v], demo[j == v]) for v in np.unique(j)]
  a, b = np.concatenate(s2_pred), np.concatenate(s2_true)
  if len(a):
    rows.append(_errors("system2_tokens", "teacher forced", a, b))
    rows.append(_errors("system2_tokens", "decoded", np.concatenate(s2_decoded), b))
  demo_all = demo if has_s1 else b
  rows.append(_errors("never_moves", "all", _zero_action(demo_all), demo_all))
  return {"errors": rows, "token_accuracy": exact / counted if counted else float("nan")}


def _on_episodes(config, data_dir: str):
  """``config`` reading only its first dataset, from ``data_dir``, each window once."""
  if not os.path.isdir(data_dir):
    raise ValueError(f"data_dir: expected a folder of episodes (a tfds data_dir), got "
                     f"{data_dir!r}, which is not a folder")
  config = config.copy_and_resolve_references()
  with config.unlocked():
    first = config.data.datasets[0].to_dict()
    config.data.datasets = (ml_collections.ConfigDict({**first, "data_dir": data_dir,
                                                       "weight": 1.0}),)
    config.data.repeats_per_metre = 0.0
  return config


def _robot_state(batch, policy_fn) -> np.ndarray:
  """[B, S] robot-unit state of a training batch's samples (from whichever system reads it)."""
  from fisjax.data import normalization  # noqa: PLC0415
  for obs in (batch["s1_obs"], batch["s2_obs"]):
    if "state" in obs:
      return np.asarray(normalization.unnormalize(np.asarray(obs["state"], np.float64),
                                                  policy_fn.stats["state"]), np.float32)
  raise ValueError("eval.offline: absolute action targets need the robot state, which neither "
                   "system reads in this config (config.model.system1_inputs / system2_inputs)")


def _zero_action(demo: np.ndarray) -> np.ndarray:
  """No motion; the gripper as demonstrated (so the row isolates the motion error)."""
  zero = np.zeros_like(demo)
  if demo.shape[-1] == 7:
    zero[:, 6] = demo[:, 6]
  return zero


def table(result: dict[str, Any]) -> str:
  """A Markdown table of :func:`offline_errors`' rows."""
  rows = result["errors"]
  dims = len(rows[0].abs_error)
  head = "| head | decisions | "
  rule = "|---|---|"
  if rows[0].gap is not None:
    head += "translation error (mm) | within 1 cm | rotation error (deg) | gripper agrees | "
    rule += "---|---|---|---|"
  head += " | ".join(f"dim {d}" for d in range(dims)) + " |"
  rule += "---|" * dims
  lines = [head, rule]
  for r in rows:
    line = f"| {r.head}{'' if r.group == 'all' else ', ' + r.group} | {r.decisions} | "
    if r.gap is not None:
      line += (f"{r.gap.translation_mm:.1f} | {r.gap.on_target:.2f} | {r.gap.rotation_deg:.1f} | "
               f"{r.gap.gripper:.2f} | ")
    line += " | ".join(f"{e:.4g}" for e in r.abs_error) + " |"
    lines.append(line)
  with_slope = [r for r in rows if not r.group.startswith("j=")]
  if with_slope:
    lines += ["", "How much of the demonstrations' variation each head follows, per dimension: "
              "the slope of its prediction regressed on the demonstration (1 = all of it, "
              "0 = none; `follow_slope`).", "",
              "| head | " + " | ".join(f"dim {d}" for d in range(dims)) + " |",
              "|---|" + "---|" * dims]
    lines += [f"| {r.head}{'' if r.group == 'all' else ', ' + r.group} | "
              + " | ".join(f"{v:.2f}" for v in r.slope) + " |"
              for r in with_slope]
  return "\n".join(lines)


def main(argv=None) -> int:
  from fisjax.eval import cli  # noqa: PLC0415

  parser = cli.policy_parser("python -m fisjax.eval.offline", __doc__.split("\n\n")[1],
                             "offline.md")
  parser.add_argument("--batches", type=int, default=16, help="training batches compared")
  parser.add_argument("--seed", type=int, default=0, help="diffusion noise seed")
  parser.add_argument("--data-dir", default=None,
                      help="compare on these episodes instead of the training data (a tfds "
                           "data_dir with a dataset of the run's first dataset's name, e.g. "
                           "held-out episodes); normalised with the checkpoint's statistics")
  args = parser.parse_args(argv)

  policy, overrides = cli.load_policy(args, "offline")
  result = offline_errors(policy, args.batches, args.seed, data_dir=args.data_dir)
  where = ("training batches" if args.data_dir is None
           else f"batches of the episodes in {args.data_dir}")
  text = (f"Policy {policy.path} ({cli.describe(policy, overrides)}) on {args.batches} of its "
          f"{where} (`python -m fisjax.eval.offline`); action errors in robot units, "
          f"mean absolute per dimension. System 2's exact action tokens (teacher forced): "
          f"{result['token_accuracy']:.3f}.\n\n" + table(result) + "\n")
  out = cli.out_path(args, "offline.md")
  with open(out, "w") as f:
    f.write(text)
  print(text)
  print(f"offline: wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
