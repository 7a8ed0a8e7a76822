"""System 1's action errors on held-out expert episodes, task by task (gpu_scaling.md).

    for t in wine_at_rack phone_on_base water_plants take_umbrella_out; do
      python -m fisjax.datagen.collect --tasks $t --episodes 16 --out /tmp/heldout/$t \
          --config configs/tiny.py --seed 123 --batch 16
    done
    python docs/experiments/heldout_offline.py RUN_DIR /tmp/heldout wine_at_rack,phone_on_base,...

``fisjax.eval.offline`` on each task's held-out episodes (collected with another seed than the
training data's; its ``data_dir``, so normalised with the run's statistics), 6 batches of 32
decisions: the
mean absolute error per action dimension of System 1's first action (robot units: m, rad),
that of a policy that never moves, and System 1's follow slope. Writes RUN_DIR/heldout.json.
"""
import json
import os
import sys

import fisjax
from fisjax.eval import offline


def main(run: str, data_root: str, tasks: str) -> dict:
  out = {}
  for task in tasks.split(","):
    policy = fisjax.load_policy(run)
    with policy.config.unlocked():
      policy.config.data.batch_size = 32
    errors = offline.offline_errors(policy, batches=6, log=lambda _: None,
                                    data_dir=os.path.join(data_root, task))["errors"]
    rows = {f"{e.head}/{e.group}": e for e in errors}
    s1, zero = rows["system1/all"], rows["never_moves/all"]
    out[task] = {"decisions": s1.decisions, "system1_abs": s1.abs_error.tolist(),
                 "never_moves_abs": zero.abs_error.tolist(), "system1_slope": s1.slope.tolist()}
    mm = [round(1e3 * float(x), 1) for x in s1.abs_error[:3]]
    print(f"{task}: translation error {mm} mm, yaw {s1.abs_error[5]:.3f} rad (never moves: "
          f"{zero.abs_error[5]:.3f}), yaw slope {s1.slope[5]:.2f}, {s1.decisions} decisions",
          flush=True)
  with open(os.path.join(run, "heldout.json"), "w") as f:
    json.dump(out, f, indent=1)
  return out


if __name__ == "__main__":
  main(*sys.argv[1:4])
