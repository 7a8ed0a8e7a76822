"""Host-side cost of the policy's jitted calls, with fis7b's params tree and tiny leaves (CPU).

The model is ``configs/fis7b.py`` with every width shrunk to a few elements but every depth,
stage and module kept: the params tree has fis7b's leaf count and nesting (~1,200 leaves), so
the kernels take microseconds and what a call costs is what the host does around them (params
tree flattening, argument checks, dispatch, Python). Side by side in one run:

- ``empty``: ``jit(lambda params, x: x)``, the floor of passing the params tree to a call;
- ``system1``, ``refresh``: the policy's calls as the runner makes them;
- ``system1 (params bound)``: the same System 1 with the params closed over (the cost without
  passing the tree, as an upper bound of what binding them once saves);
- ``runner.act``: one synchronous control step of :class:`fisjax.inference.Runner` (1:n).

    python benchmarks/dispatch.py [--iters 200] [--json FILE]

Results in docs/benchmarks.md ("Dispatch").
"""

from __future__ import annotations

import fisjax  # isort: skip  (sets XLA flags before JAX starts)

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from fisjax.inference import Runner, make_policy_fn

#: fis7b with tiny widths (depths, stages and modules as fis7b).
TINY_WIDTHS = {
    "model.image_size": 28, "model.vision.patch_size": 14,
    "model.vision.siglip.width": 16, "model.vision.siglip.heads": 2,
    "model.vision.siglip.mlp_dim": 16,
    "model.vision.dino.width": 16, "model.vision.dino.heads": 2, "model.vision.dino.mlp_dim": 16,
    "model.llm.width": 16, "model.llm.heads": 2, "model.llm.kv_heads": 2,
    "model.llm.mlp_dim": 16, "model.llm.vocab_size": 515, "model.llm.max_seq_len": 256,
    "model.pointcloud.num_points": 64, "model.pointcloud.num_groups": (16, 8, 4),
    "model.pointcloud.group_size": (4, 4, 4), "model.pointcloud.fps": "xla",
    "model.text.tokenizer": "byte", "model.text.max_len": 80, "model.dtype": "float32",
}


def median_ms(fn, *args, iters: int) -> dict:
  jax.block_until_ready(fn(*args))
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(iters):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  times = np.asarray(times) * 1e3
  return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90))}


def identity_stats(dim: int) -> dict:
  part = {"q01": -np.ones(dim, np.float32), "q99": np.ones(dim, np.float32),
          "mask": np.ones(dim, bool)}
  return {"action": part, "state": part}


def main(argv=None) -> dict:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--iters", type=int, default=200)
  p.add_argument("--json", default="")
  args = p.parse_args(argv)

  config = fisjax.load_config("configs/fis7b.py", TINY_WIDTHS)
  mc = config.model
  params = fisjax.init_params(config, jax.random.key(0))
  leaves = len(jax.tree_util.tree_leaves(params))
  pf = make_policy_fn(config, identity_stats(mc.action_dim))
  rng = np.random.default_rng(0)
  s = mc.image_size
  robot = {"images": {cam: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for cam in mc.cameras},
           "point_cloud": rng.normal(size=(mc.pointcloud.num_points, 3)).astype(np.float32),
           "state": np.zeros(mc.state_dim, np.float32)}
  obs = {**robot, **pf.tokenize("close the box")}
  key = jax.random.key(1)
  model_obs = jax.jit(pf.model_obs)(jax.tree.map(lambda x: np.asarray(x)[None], obs), key)
  aux = jax.jit(pf.system2)(params, model_obs, key)

  rows = {}
  x = jnp.zeros(())
  rows["empty"] = median_ms(jax.jit(lambda p_, x_: x_), params, x, iters=args.iters)
  s1 = jax.jit(pf.system1)
  rows["system1"] = median_ms(s1, params, model_obs, aux, key, iters=args.iters)
  bound = jax.jit(lambda o, a, k: pf.system1(params, o, a, k))
  rows["system1 (params bound)"] = median_ms(bound, model_obs, aux, key, iters=args.iters)
  rows["refresh"] = median_ms(jax.jit(pf.refresh), params, model_obs, key, iters=args.iters)

  runner = Runner(pf, params)
  runner.reset("close the box")
  for _ in range(2 * mc.slow_fast_ratio):  # compile every branch of the schedule
    runner.act(robot)
  times = []
  for _ in range(args.iters):
    t0 = time.perf_counter()
    runner.act(robot)
    times.append(time.perf_counter() - t0)
  times = np.asarray(times) * 1e3
  rows["runner.act (1:n)"] = {"median_ms": float(np.median(times)),
                              "p90_ms": float(np.percentile(times, 90))}

  result = {"machine": f"{platform.node()} {platform.machine()}, {jax.device_count()} "
                       f"{jax.devices()[0].platform} device(s)",
            "jax": jax.__version__, "params_leaves": leaves,
            "slow_fast_ratio": int(mc.slow_fast_ratio), "rows": rows}
  print(f"params tree: {leaves} leaves (fis7b's structure, tiny leaves); jax {jax.__version__}")
  for name, r in rows.items():
    print(f"  {name:<26s} {r['median_ms']:8.3f} ms median  ({r['p90_ms']:.3f} p90)")
  if args.json:
    with open(args.json, "w", encoding="utf-8") as f:
      json.dump(result, f, indent=1)
  return result


if __name__ == "__main__":
  main()
