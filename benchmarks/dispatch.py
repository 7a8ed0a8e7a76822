"""Host-side cost of the policy's jitted calls, with fis7b's params tree and tiny leaves (CPU).

The model is ``configs/fis7b.py`` with every width shrunk to a few elements but every depth,
stage and module kept: the params tree has fis7b's leaf count and nesting (1,176 leaves), so
the kernels take microseconds and what a call costs is what the host does around them (params
tree flattening, argument checks, dispatch, Python). Side by side in one run, "before" (the
whole tree, as the runner passed it until issue 31) and "after":

- ``empty``: ``jit(lambda params, x: x + 1, keep_unused=True)``: the floor of passing leaves to
  a call, as the whole nested tree, as System 1's subtree (``PolicyFn.select_params``), and as
  that subtree's leaves in one flat tuple (flattened once);
- ``system1``, ``refresh``: the policy's calls on the whole tree; System 1 on its subtree's
  flat leaves, by ``jax.jit`` and by the AOT-compiled executable;
- ``check_obs``: the observation check in full and cached by shape signature;
- ``host_share``: ``Runner.act`` with programs that compute nothing: the host's share of a
  step alone (the issue-31 goal: <= 0.1 ms), before and after the carry was donated;
- ``runner.act``: one synchronous control step of :class:`fisjax.inference.Runner` at 1:n,
  ``fast_path=False`` (``ControlLoop.step`` on the whole tree, schedule read back) and the fast
  path (one call a step, the schedule on the host, each kind of step handed its leaves) and the
  fast path with ``stack_params=True`` (the leaves in a few stacked buffers), the runners in
  lockstep, per kind of step (refresh, System 1 on the cached latent), and each fast path's
  program alone on the same arguments (``act`` minus it is the runner's Python).

The calls of a group are timed in turn every iteration, so that the load of the shared machine
falls on each alike.

    python benchmarks/dispatch.py [--iters 200] [--json FILE] [--cache DIR] [--host-share-only]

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

from fisjax import compile_cache
from fisjax.inference import Runner, make_policy_fn
from fisjax.inference.runner import stack_leaves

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


def stats_ms(times) -> dict:
  times = np.asarray(times) * 1e3
  return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90))}


def paired_ms(fns: dict, iters: int) -> dict:
  """``{name: stats}`` of the no-argument calls ``fns``, called in turn every iteration (so a
  load that comes and goes on the shared machine falls on all of them alike)."""
  for fn in fns.values():
    jax.block_until_ready(fn())
    jax.block_until_ready(fn())
  times = {name: [] for name in fns}
  for _ in range(iters):
    for name, fn in fns.items():
      t0 = time.perf_counter()
      jax.block_until_ready(fn())
      times[name].append(time.perf_counter() - t0)
  return {name: stats_ms(t) for name, t in times.items()}


def identity_stats(dim: int) -> dict:
  part = {"q01": -np.ones(dim, np.float32), "q99": np.ones(dim, np.float32),
          "mask": np.ones(dim, bool)}
  return {"action": part, "state": part}


def host_share(pf, params, robot, iters: int) -> dict:
  """``Runner.act``'s host time alone: the stacked runner with every program replaced by one of
  the same arguments that computes nothing (returns the carry and a zero action), so what is
  left is the runner's Python, the arguments' passing and the action's read. "before": the
  carry copied from input to output and the prompt passed from the host every step, as until
  the carry was donated; "after": the runner's own way (donated carry, prompt placed once);
  "after, offsets": the same with ``stack_params="offsets"`` (the matrices' offsets passed too)."""
  zeros = jnp.zeros(pf.model_config.action_dim, jnp.float32)
  copied = jax.jit(lambda leaves, state, obs: (state, zeros), keep_unused=True)
  donated = jax.jit(lambda leaves, state, obs, prompt: (state, zeros), keep_unused=True,
                    donate_argnums=1)
  runners = {}
  for name in ("before", "after", "after, offsets"):
    r = runners[name] = Runner(pf, params,
                               stack_params="offsets" if name.endswith("offsets") else True)
    r.reset("close the box")
    r.act(robot)  # compiles the real programs and makes the carry
    for kind, (_, leaves) in r._programs.items():
      noop = donated if name.startswith("after") else (
          lambda leaves, state, obs, prompt, r=r: copied(leaves, state, {**obs, **r._prompt}))
      r._programs[kind] = (noop, leaves)
  return {f"{name}: runner.act, programs that compute nothing (the host's share)": stats
          for name, stats in paired_ms({name: (lambda r=r: r.act(robot))
                                        for name, r in runners.items()}, iters * 10).items()}


def main(argv=None) -> dict:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--iters", type=int, default=200)
  p.add_argument("--json", default="")
  p.add_argument("--cache", default="", help="a persistent compilation cache directory")
  p.add_argument("--host-share-only", action="store_true", help="only the host_share rows")
  args = p.parse_args(argv)
  if args.cache:
    compile_cache.use_compilation_cache(args.cache)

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
  s1_tree = pf.select_params(params, "system1")
  s1_flat, s1_def = jax.tree_util.tree_flatten(s1_tree)
  s1_flat = tuple(s1_flat)
  counts = {"whole": leaves, "system1": len(s1_flat),
            "system2": len(jax.tree.leaves(pf.select_params(params, "system2"))),
            "refresh": len(jax.tree.leaves(pf.select_params(params, "refresh")))}

  if args.host_share_only:
    return report(counts, mc, host_share(pf, params, robot, args.iters), args.json)

  x = jnp.zeros(())
  empty = jax.jit(lambda p_, x_: x_ + 1, keep_unused=True)
  # System 1's leaves grouped by shape and dtype into stacked buffers (Runner(stack_params=True)).
  s1_stacked, _ = stack_leaves(list(s1_flat))
  counts["system1, stacked buffers"] = len(s1_stacked)
  rows = paired_ms({
      "before: empty, whole tree": lambda: empty(params, x),
      "after: empty, System 1's subtree": lambda: empty(s1_tree, x),
      "after: empty, its leaves as a flat tuple": lambda: empty(s1_flat, x),
      f"after: empty, its {len(s1_stacked)} stacked buffers": lambda: empty(s1_stacked, x),
      "empty, no params": lambda: empty(None, x)}, args.iters)

  def system1_flat(flat, o, a, k):
    return pf.system1(jax.tree_util.tree_unflatten(s1_def, flat), o, a, k)
  s1_jit = jax.jit(system1_flat)
  s1_aot = s1_jit.lower(s1_flat, model_obs, aux, key).compile()
  s1_tree_jit = jax.jit(pf.system1)
  rows.update(paired_ms({
      "before: system1, whole tree": lambda: s1_tree_jit(params, model_obs, aux, key),
      "after: system1, its leaves (flat tuple), jit": lambda: s1_jit(s1_flat, model_obs, aux,
                                                                      key),
      "after: system1, its leaves, AOT executable": lambda: s1_aot(s1_flat, model_obs, aux,
                                                                    key)}, args.iters))
  refresh = jax.jit(pf.refresh)
  rows.update(paired_ms({"before: refresh, whole tree": lambda: refresh(params, model_obs, key)},
                        args.iters))
  pf.check_obs(obs)
  rows.update(paired_ms({"before: check_obs in full": lambda: pf._check_obs(obs),
                         "after: check_obs, shapes cached": lambda: pf.check_obs(obs)},
                        args.iters))

  # The two runners in lockstep (the same schedule), each step timed per kind; after the fast
  # step its program alone on the same arguments (a copy of the carry, which it donates): the
  # rest of act is the runner's Python.
  old, new = Runner(pf, params, fast_path=False), Runner(pf, params)
  stacked = Runner(pf, params, stack_params=True)
  counts["runner, stacked buffers"] = len(stacked._programs["refresh"][1])
  for r in (old, new, stacked):
    r.reset("close the box")
    for _ in range(2 * mc.slow_fast_ratio):  # compile every branch of the schedule
      r.act(robot)

  def program_alone(runner, kind):
    program, leaves = runner._programs[kind]
    carry = jax.block_until_ready(jax.tree.map(jnp.copy, runner._state))
    t = time.perf_counter()
    jax.block_until_ready(program(leaves, carry, robot, runner._prompt_placed))
    return time.perf_counter() - t

  times: dict = {}
  for _ in range(args.iters):
    t0 = time.perf_counter()
    old.act(robot)
    t1 = time.perf_counter()
    new.act(robot)
    t2 = time.perf_counter()
    e = new.log[-1]
    kind = "refresh" if e["latent_step"] == e["step"] else "system1"
    alone = program_alone(new, kind)
    t3 = time.perf_counter()
    stacked.act(robot)
    t4 = time.perf_counter()
    alone_stacked = program_alone(stacked, kind)
    for name, t in ((f"before: runner.act, {kind} steps, fast_path=False", t1 - t0),
                    (f"after: runner.act, {kind} steps, fast path", t2 - t1),
                    (f"after: its program alone, {kind} steps", alone),
                    (f"after: act minus its program, {kind} steps", (t2 - t1) - alone),
                    (f"stacked: runner.act, {kind} steps", t4 - t3),
                    (f"stacked: its program alone, {kind} steps", alone_stacked),
                    (f"stacked: act minus its program, {kind} steps",
                     (t4 - t3) - alone_stacked),
                    ("before: runner.act (1:n), fast_path=False", t1 - t0),
                    ("after: runner.act (1:n), fast path", t2 - t1),
                    ("stacked: runner.act (1:n), stack_params=True", t4 - t3)):
      times.setdefault(name, []).append(t)
  rows.update({name: stats_ms(t) for name, t in sorted(times.items())})
  rows.update(host_share(pf, params, robot, args.iters))
  return report(counts, mc, rows, args.json)


def report(counts: dict, mc, rows: dict, json_path: str) -> dict:
  """Prints ``rows`` and writes them, with the leaf counts and machine, to ``json_path``."""
  result = {"machine": f"{platform.node()} {platform.machine()}, {jax.device_count()} "
                       f"{jax.devices()[0].platform} device(s)",
            "jax": jax.__version__, "params_leaves": counts,
            "slow_fast_ratio": int(mc.slow_fast_ratio), "rows": rows}
  print(f"params leaves (fis7b's structure, tiny leaves): {counts}; jax {jax.__version__}")
  for name, r in rows.items():
    print(f"  {name:<48s} {r['median_ms']:8.3f} ms median  ({r['p90_ms']:.3f} p90)")
  if json_path:
    with open(json_path, "w", encoding="utf-8") as f:
      json.dump(result, f, indent=1)
  return result


if __name__ == "__main__":
  main()
