"""How far a trained policy's actions are from the expert's, along the expert's own episodes.

    python -m fisjax.eval.imitation --workdir runs/tiny [--tasks all --step 800 --drive policy]

A closed-loop success rate says *that* a policy fails, not why. This diagnostic runs the
scripted expert (teacher forcing: the expert's action is the one executed) and at every decision
also asks the policy what it would do in the same state, then compares the two actions. It does
so on two sets of initial states:

* ``train``: the collection's own reset keys (:func:`fisjax.sim.episodes.episode_keys`, shard 0,
  under the seed and batch the training dataset's ``metadata.json`` records, else the config's:
  :func:`train_split_settings`), so the observations are exactly those of training episodes;
* ``unseen``: the reset keys ``eval.py`` uses (:func:`fisjax.eval.rollout.reset_keys`), which the
  policy never saw.

Small errors on both mean the policy imitates well and fails for closed-loop reasons
(compounding drift, the System 2 latent's age); large errors on both mean it has not fit its
data (more steps or a larger model); small on ``train`` and large on ``unseen`` mean it
memorised (more data). The translation error is the distance between the policy's and the
expert's end-effector displacement (mm); in keyframe mode that is where the next keyframe lands.

``--drive policy`` lets the policy act instead (its first action, System 2 fresh at every
decision) and asks the expert, at each state the policy reached, what it would do from there.
Where the policy's errors on the expert's episodes are small but grow along its own, the
failure is covariate shift: its own misses lead into states it has not learned to correct from.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fisjax import compile_cache, sim
from fisjax.data import rlds
from fisjax.eval import cli
from fisjax.eval import rollout as rollout_lib
from fisjax.eval.evaluate import resolve_tasks, sim_stats_dataset
from fisjax.inference.policy import from_sim_obs
from fisjax.sim import episodes as episodes_lib

#: A decision's translation is "on target" when the policy's lands within this distance (m) of
#: the expert's (the suite's grasps tolerate about a centimetre).
ON_TARGET_M = 0.01


@dataclasses.dataclass
class Gap:
  """Action errors of one task on one set of initial states, over the expert's valid decisions.

  Attributes:
    task, split: the task and ``"train"`` / ``"unseen"``.
    decisions: decisions compared (episodes x their lengths).
    translation_mm: mean |policy dxyz - expert dxyz| (mm).
    on_target: fraction of decisions with that error below :data:`ON_TARGET_M`.
    rotation_deg: mean |policy droll,dpitch,dyaw - expert's| (L2, degrees).
    gripper: fraction of decisions where the binarised gripper commands agree.
    expert_mm: mean |expert dxyz| (mm): the error of a policy that never moves.
    by_decision_mm: the translation error (mm) at each decision index t (the t-th keyframe in
      keyframe mode), averaged over the episodes still running there: where in the task the
      policy is off, which a closed-loop failure at one critical decision needs.
  """
  task: str
  split: str
  decisions: int
  translation_mm: float
  on_target: float
  rotation_deg: float
  gripper: float
  expert_mm: float
  by_decision_mm: tuple[float, ...] = ()


def action_gap(task: str, split: str, policy_actions: np.ndarray, expert_actions: np.ndarray,
               valid: np.ndarray) -> Gap:
  """The :class:`Gap` of ``[B, T, 7]`` policy and expert actions over ``valid`` [B, T] steps
  (robot units: m, rad, gripper 1 open / 0 closed)."""
  p, e = np.asarray(policy_actions, np.float64), np.asarray(expert_actions, np.float64)
  valid = np.asarray(valid, bool)
  if p.shape != e.shape or p.shape[:2] != valid.shape or p.shape[-1] != 7:
    raise ValueError(f"policy_actions {p.shape} and expert_actions {e.shape} must both be "
                     f"[B, T, 7] with valid {valid.shape} = [B, T]")
  if not valid.any():
    raise ValueError(f"{task}/{split}: no valid decision to compare")
  per_step = np.linalg.norm(p[..., :3] - e[..., :3], axis=-1)  # [B, T]
  counts = valid.sum(axis=0)
  by_decision = (np.where(valid, per_step, 0.0).sum(axis=0)[counts > 0]
                 / counts[counts > 0] * 1e3)
  trans = per_step[valid]
  p, e = p[valid], e[valid]
  rot = np.linalg.norm(p[:, 3:6] - e[:, 3:6], axis=-1)
  return Gap(task=task, split=split, decisions=int(valid.sum()),
             translation_mm=float(trans.mean() * 1e3),
             on_target=float((trans < ON_TARGET_M).mean()),
             rotation_deg=float(np.degrees(rot.mean())),
             gripper=float(((p[:, 6] > 0.5) == (e[:, 6] > 0.5)).mean()),
             expert_mm=float(np.linalg.norm(e[:, :3], axis=-1).mean() * 1e3),
             by_decision_mm=tuple(float(x) for x in by_decision))


#: Who acts along the compared episodes: the expert (teacher forcing: the policy is asked, the
#: expert's action is executed) or the policy (its own episodes; the expert is asked what it
#: would do from each state the policy reached, as DAgger labels them).
DRIVERS = ("expert", "policy")


def paired_rollout(fns, act: Callable, keys: jax.Array, drive: str = "expert"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Runs from ``fns.reset(keys)``, asking both the expert and ``act(state) -> [B, 7]`` at each
  decision and executing the action of ``drive`` (:data:`DRIVERS`).

  Args:
    fns: the env's :class:`fisjax.sim.env.Batched` functions.
    act: the policy's batched action in the given state (robot units).
    keys: [B] reset keys.
    drive: ``"expert"`` (teacher forcing) or ``"policy"`` (the policy's own episodes).

  Returns:
    ``(policy [B, T, 7], expert [B, T, 7], valid [B, T])``: ``valid`` marks the decisions taken
    before the episode was done.
  """
  if drive not in DRIVERS:
    raise ValueError(f"drive must be one of {DRIVERS}, got {drive!r}")
  state = fns.reset(keys)
  policy, expert, valid = [], [], []
  for _ in range(fns.env.horizon):
    if np.all(np.asarray(state.done) > 0):
      break
    a_expert, _ = fns.expert(state)
    a_policy = np.asarray(act(state))
    policy.append(a_policy)
    expert.append(np.asarray(a_expert))
    valid.append(np.asarray(state.done) == 0)
    state = fns.step(state, a_expert if drive == "expert" else a_policy)
  return tuple(np.stack(x, axis=1) for x in (policy, expert, valid))


def first_action_fn(policy_fn) -> Callable:
  """``jit(params, sim_obs, prompt, cameras) -> [B, 7]``: the first action of the policy's chunk
  for a batch of sim observations, System 2 run fresh, a fixed noise key (so both splits see
  the same noise). One function for every task: tasks that give it the same shapes share its
  compiled program."""
  def fn(params, sim_obs, prompt, cameras):
    actions, _ = policy_fn(params, from_sim_obs(sim_obs, prompt, cameras), jax.random.PRNGKey(0))
    return actions[:, 0]

  return jax.jit(fn, static_argnums=3)


def policy_act_for(policy) -> Callable:
  """``act_for(env) -> act``, ``act(state) -> [B, 7]`` for :func:`paired_rollout` (and a DAgger
  driver): a loaded policy's :func:`first_action_fn`, with the sim dataset's statistics, on each
  env's own instruction. One compiled first-action function serves every env."""
  policy_fn = policy.policy_fn(dataset=sim_stats_dataset(policy))
  first_action = first_action_fn(policy_fn)

  def act_for(env):
    prompts = policy_fn.tokenize(list(env.task.instructions))
    cameras = tuple(env.camera_names)

    def act(state):
      which = np.asarray(state.info["instruction"])
      prompt = {k: jnp.asarray(v[which]) for k, v in prompts.items()}
      return first_action(policy.params, state.obs, prompt, cameras)

    return act

  return act_for


def train_split_settings(config, data_dir: str | None = None, log=print
                         ) -> episodes_lib.Settings:
  """The collection settings whose :func:`~fisjax.sim.episodes.episode_keys` are the training
  data's layouts: the seed and batch recorded in the metadata.json of the run's first dataset
  (under ``data_dir`` if given, else its config's ``data_dir``), or, where none is found, the
  config's (what train.py collects with). A run trained with another ``config.seed`` than its
  data's collection would otherwise be compared on layouts it never saw."""
  settings = episodes_lib.settings_from_config(config)
  ds = config.data.datasets[0]
  where = data_dir or ds.data_dir
  meta = rlds.read_metadata(where, ds.name, rlds.entry_version(ds))
  recorded = (meta or {}).get("settings")
  if not isinstance(recorded, dict) or not {"seed", "batch"} <= set(recorded):
    log(f"imitation: no collection settings found for {ds.name!r} under {where!r}; the train "
        f"split uses config.seed={settings.seed}'s reset keys (--data-dir: the training data)")
    return settings
  return dataclasses.replace(settings, seed=int(recorded["seed"]), batch=int(recorded["batch"]))


def imitation_gaps(policy, config, tasks: Sequence[str], episodes: int, log=print,
                   drive: str = "expert", data_dir: str | None = None) -> list[Gap]:
  """:class:`Gap` of every task on its ``train`` and ``unseen`` initial states (module doc),
  along the episodes of ``drive`` (:data:`DRIVERS`).

  ``episodes`` per split, at most the collection's batch (``config.eval.episodes``); equal to
  it, the env programs are the collection's and load from the compilation cache.
  """
  settings = episodes_lib.settings_from_config(config)
  train_settings = train_split_settings(config, data_dir, log)
  if not 1 <= episodes <= settings.batch:
    raise ValueError(f"episodes must be in [1, {settings.batch}] (the collection's batch, "
                     f"config.eval.episodes), got {episodes}")
  if episodes > train_settings.batch:  # its keys: a batch of the collection's shard 0
    raise ValueError(f"episodes must be at most the training data's collection batch, "
                     f"{train_settings.batch} (its metadata.json), for the train split; got "
                     f"{episodes}")
  act_for = policy_act_for(policy)
  gaps = []
  for task in tasks:
    env = rollout_lib.make_env(task, config)
    fns = sim.batched(env)
    sim.warm_up(fns, episodes)  # the collection's trace order: its cached programs load
    act = act_for(env)
    splits = {"train": episodes_lib.episode_keys(task, 0, train_settings)[:episodes],
              "unseen": rollout_lib.reset_keys(0, 0, task, episodes)}
    for split, keys in splits.items():
      gap = action_gap(task, split, *paired_rollout(fns, act, keys, drive))
      gaps.append(gap)
      log(f"{task:>20s} {split:>6s}: {gap.translation_mm:6.1f} mm off "
          f"({100 * gap.on_target:3.0f}% within {ON_TARGET_M * 1e3:.0f} mm), "
          f"{gap.rotation_deg:5.1f} deg, gripper {100 * gap.gripper:3.0f}%, "
          f"expert moves {gap.expert_mm:5.1f} mm")
  return gaps


def _by_task(gaps: Sequence[Gap]) -> dict[str, dict[str, Gap]]:
  """``{task: {split: gap}}``, tasks in their first appearance's order."""
  by_task: dict[str, dict[str, Gap]] = {}
  for g in gaps:
    by_task.setdefault(g.task, {})[g.split] = g
  return by_task


def table(gaps: Sequence[Gap]) -> str:
  """A Markdown table of the gaps, train and unseen side by side per task."""
  rows = ["| task | decisions | translation error (mm) train / unseen | within 1 cm train / "
          "unseen | rotation error (deg) train / unseen | gripper agrees train / unseen | "
          "expert move (mm) |", "|---|---|---|---|---|---|---|"]
  for task, s in _by_task(gaps).items():
    tr, un = s["train"], s["unseen"]
    rows.append(f"| {task} | {tr.decisions} / {un.decisions} | {tr.translation_mm:.1f} / "
                f"{un.translation_mm:.1f} | {tr.on_target:.2f} / {un.on_target:.2f} | "
                f"{tr.rotation_deg:.1f} / {un.rotation_deg:.1f} | {tr.gripper:.2f} / "
                f"{un.gripper:.2f} | {tr.expert_mm:.0f} |")
  return "\n".join(rows) + "\n\n" + decision_table(gaps)


def decision_table(gaps: Sequence[Gap]) -> str:
  """A Markdown table of each task's translation error (mm) per decision index, train / unseen
  (a decision no episode of a split reached: "-")."""
  width = max((len(g.by_decision_mm) for g in gaps), default=0)
  rows = ["Translation error (mm) at each decision t, train / unseen:", "",
          "| task | " + " | ".join(f"t={t}" for t in range(width)) + " |",
          "|---|" + "---|" * width]
  cell = lambda v, t: f"{v[t]:.1f}" if t < len(v) else "-"
  for task, s in _by_task(gaps).items():
    tr, un = s["train"].by_decision_mm, s["unseen"].by_decision_mm
    rows.append(f"| {task} | " + " | ".join(f"{cell(tr, t)} / {cell(un, t)}"
                                            for t in range(width)) + " |")
  return "\n".join(rows)


def main(argv=None) -> int:
  parser = cli.policy_parser("python -m fisjax.eval.imitation", __doc__.split("\n\n")[1],
                             "imitation.md")
  parser.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
  parser.add_argument("--drive", choices=DRIVERS, default="expert",
                      help="who acts: the expert (teacher forcing, the default) or the policy "
                           "(its own episodes, each decision compared with the expert's from "
                           "the state the policy reached; its table defaults to "
                           "<workdir>/imitation_policy.md)")
  parser.add_argument("--data-dir", default=None,
                      help="the training data's tfds data_dir, whose metadata.json gives the "
                           "train split's collection seed (default: the run's config's)")
  args = parser.parse_args(argv)

  policy, overrides = cli.load_policy(args, "imitation")
  config = policy.config  # the run's sim section made its data: the same envs
  compile_cache.use_run_compilation_cache(config, args.workdir)  # the collection's programs load
  tasks, skipped = resolve_tasks(args.tasks)
  for t, why in skipped.items():
    print(f"imitation: skipping {t!r}: {why}")
  episodes = int(config.eval.episodes)
  gaps = imitation_gaps(policy, config, tasks, episodes, drive=args.drive,
                        data_dir=args.data_dir)
  along = "the expert's episodes" if args.drive == "expert" else "the policy's own episodes"
  text = (f"Policy {policy.path} ({cli.describe(policy, overrides)}) against the scripted "
          f"expert along {along}, {episodes} per split "
          f"(`python -m fisjax.eval.imitation --drive {args.drive}`).\n\n"
          + table(gaps) + "\n")
  # Each driver its own default file: a policy-driven run does not overwrite the teacher-forced one.
  out = cli.out_path(args, "imitation.md" if args.drive == "expert" else "imitation_policy.md")
  with open(out, "w") as f:
    f.write(text)
  print(table(gaps))
  print(f"imitation: wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
