"""After how many of the policy's decisions can the expert still finish an episode?

    python docs/experiments/recovery_by_decision.py --workdir RUN \
        --tasks phone_on_base,wine_at_rack --rollouts 200 [--json out.json]

The DAgger round's rollouts (fisjax.datagen.dagger: the policy leads each episode's first K
decisions, K uniform in 1 .. the task's decisions, then the scripted expert finishes it),
grouped by K: the expert's success after K policy-led decisions. A K where it falls is the
decision after which the policy has left the scene beyond the expert's repair (the object
pushed away or dropped), as opposed to a miss the expert corrects, which DAgger could teach.
The episodes are the round's own (the same reset keys), so K=1's row is the policy's first move.
"""
import fisjax  # isort: skip  (sets the MJX XLA flag before JAX starts)

import argparse
import dataclasses
import json

import numpy as np

from fisjax import compile_cache
from fisjax.datagen import dagger
from fisjax.sim import episodes


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--workdir", required=True, help="a run or policy export")
  parser.add_argument("--tasks", default="phone_on_base,wine_at_rack,sweep_to_dustpan")
  parser.add_argument("--rollouts", type=int, default=200, help="per task, in whole batches")
  parser.add_argument("--json", default=None)
  args = parser.parse_args()
  if args.rollouts < 1:
    parser.error(f"--rollouts must be >= 1, got {args.rollouts}")
  policy = fisjax.load_policy(args.workdir)
  compile_cache.use_run_compilation_cache(policy.config, args.workdir)
  driver = dagger.policy_driver(policy)
  settings = episodes.settings_from_config(policy.config)
  settings = dataclasses.replace(settings, driver=driver.name)  # the round's reset keys
  report = {}
  for task in episodes.resolve_tasks(args.tasks):
    env = episodes.make_env(task, settings)
    act = driver.act_for(task, env)
    leads, wins = [], []
    for shard in range(-(-args.rollouts // settings.batch)):
      rngs = episodes.episode_keys(task, shard, settings)
      leads.append(episodes.lead_decisions(env, rngs))
      wins.append(episodes.rollout(task, settings, rngs, act)["success"])
    leads, wins = np.concatenate(leads), np.concatenate(wins)
    rows = {int(k): (int((leads == k).sum()), float(wins[leads == k].mean()))
            for k in np.unique(leads)}
    report[task] = {"success": float(wins.mean()), "by_decisions": rows}
    print(f"{task}: expert success after K policy-led decisions (K: episodes, success)")
    print("  " + "  ".join(f"K={k}: {n}, {s:.2f}" for k, (n, s) in rows.items()))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(report, f, indent=1)


if __name__ == "__main__":
  main()
