"""The runner's fast path: the params subtrees each system reads, one device call a step.

The model is the micro policy with fis7b's System 1 options (normed latent, the action head's
own norm, k = 2 shared blocks). References: the same passes on the whole params tree, and the
runner's previous path (``fast_path=False``: ``ControlLoop.step`` under ``lax.cond`` over the
whole tree).
"""

from __future__ import annotations

import _policy_fixtures as pfx
import jax
import numpy as np
import pytest
from _model_testing import random_params

from fisjax import models
from fisjax.inference import policy as policy_lib
from fisjax.inference import runner as runner_lib
from fisjax.inference.runner import Runner


@pytest.fixture(scope="module")
def setup():
  config = pfx.policy_config(latent_norm=True, action_head_norm=True, s1_blocks=2)
  pf = policy_lib.make_policy_fn(config, pfx.norm_stats())
  return {"config": config, "pf": pf, "params": random_params(config)}


def _leaf_paths(tree) -> set[str]:
  return {jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_each_system_given_only_its_params_gives_the_same_output(setup):
  c, pf, params = setup["config"].model, setup["pf"], setup["params"]
  obs = pfx.robot_obs(c, 1, policy=pf)
  model_obs = pf.model_obs(obs, jax.random.PRNGKey(0))
  key = jax.random.PRNGKey(1)
  sub = {s: pf.select_params(params, s) for s in ("system1", "system2", "refresh")}
  every = _leaf_paths(params)
  # System 1 reads the last 2 blocks, never block 0 or the LM head; System 2 the reverse.
  s1, s2 = _leaf_paths(sub["system1"]), _leaf_paths(sub["system2"])
  last, first = "['llm']['block_2']", "['llm']['block_0']"
  assert any(last in p for p in s1) and not any(first in p for p in s1)
  assert any(first in p for p in s2) and not any(last in p for p in s2)
  assert not any("lm_head" in p for p in s1 | s2) and s1 | s2 == _leaf_paths(sub["refresh"])
  assert every - _leaf_paths(sub["refresh"]) == {"['llm']['lm_head']['kernel']"}
  # Eager (op by op): the same ops on the same leaves, so bit for bit the same.
  aux = pf.system2(params, model_obs, key)
  for name, got in pf.system2(sub["system2"], model_obs, key).items():
    np.testing.assert_array_equal(np.asarray(got), np.asarray(aux[name]))
  # System 1 and refresh trace on their subtrees (a leaf left out raises); their actions against
  # the whole tree's: the runner's fast path, below.
  chunk = jax.eval_shape(pf.system1, sub["system1"], model_obs, aux, key)
  assert chunk.shape == (1, c.action_chunk, c.action_dim)
  assert jax.eval_shape(pf.refresh, sub["refresh"], model_obs, key)[0].shape == chunk.shape
  with pytest.raises(ValueError, match="params_read: expected one of"):
    pf.params_read("system3")
  with pytest.raises(ValueError, match=r"params: no 'llm/block_9'"):
    models.select_params(params, ("llm/block_9",))


def test_stacked_leaves_give_back_each_leaf():
  rng = np.random.default_rng(0)
  leaves = [rng.normal(size=(3, 2)).astype(np.float32), rng.normal(size=(4,)).astype(np.float32),
            rng.normal(size=(3, 2)).astype(np.float32), np.arange(6, dtype=np.int32).reshape(3, 2),
            rng.normal(size=(3, 2)).astype(np.float32)]
  buffers, index = runner_lib.stack_leaves([jax.numpy.asarray(x) for x in leaves])
  # Grouped by shape and dtype: the three [3, 2] float32 leaves in one buffer, the rest alone.
  assert [b.shape for b in buffers] == [(3, 3, 2), (4,), (3, 2)]
  assert index == ((0, 0), (1, None), (0, 1), (2, None), (0, 2))
  back = jax.jit(runner_lib.unstack_leaves, static_argnums=1)(buffers, index)
  for got, want in zip(back, leaves, strict=True):
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(np.asarray(got), want)
  # The matrices read at offsets passed as arguments: one offset per member of the largest
  # matrix group (three [3, 2] leaves), the same leaves.
  offsets = runner_lib.stack_offsets(buffers, index)
  assert [int(o) for o in offsets] == [0, 1, 2]
  lowered = jax.jit(runner_lib.unstack_leaves, static_argnums=1).lower(buffers, index, offsets)
  assert "dynamic_slice" in lowered.as_text() and "dynamic_slice" not in jax.jit(
      runner_lib.unstack_leaves, static_argnums=1).lower(buffers, index).as_text()
  back = jax.jit(runner_lib.unstack_leaves, static_argnums=1)(buffers, index, offsets)
  for got, want in zip(back, leaves, strict=True):
    np.testing.assert_array_equal(np.asarray(got), want)
  # From shapes alone (a runner's programs compiled ahead, benchmarks/runner_compile.py): the
  # same grouping, abstract buffers.
  shapes = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
  abstract, abstract_index = runner_lib.stack_leaves(shapes)
  assert abstract_index == index
  assert all(isinstance(b, jax.ShapeDtypeStruct) for b in abstract)
  assert [(b.shape, b.dtype) for b in abstract] == [(b.shape, b.dtype) for b in buffers]


@pytest.mark.slow  # ~3 min on 2 CPU cores: five programs (the previous path's, two per fast path)
def test_fast_path_gives_the_previous_paths_actions(setup):
  # 1:2 with H = 2 open loop: steps of every kind (refresh at 0 and 4, System 1 on the cached
  # latent at 2 and 6, the chunk's second action at the odd steps).
  c, pf, params = setup["config"].model, setup["pf"], setup["params"]
  runs = {}
  # "stacked": the stacked matrices read at offsets passed as arguments (static slices are
  # the same code with constant offsets: test_stacked_leaves_give_back_each_leaf).
  for path in ("previous", "fast", "stacked"):
    runner = Runner(pf, params, fast_path=path != "previous",
                    stack_params="offsets" if path == "stacked" else False,
                    slow_fast_ratio=2, rng=jax.random.PRNGKey(7))
    runner.reset("close the box")
    actions = np.stack([runner.act(pfx.robot_obs(c, None, seed=t)) for t in range(8)])
    runs[path] = actions, [(e["system1"], e["latent_step"]) for e in runner.log]
    assert runner.system2_calls == 2
    if path != "previous":  # the fast path donates its carry: each step reuses its buffers
      carry = runner._state
      runner.act(pfx.robot_obs(c, None, seed=8))
      # (A leaf the step does not read, as the latent a refresh replaces, is pruned from its
      # arguments and left alone.)
      assert carry.chunks.is_deleted() and carry.rng.is_deleted() and carry.step.is_deleted()
      # A new episode starts from a fresh carry (init's rng0 and zeros were not donated away).
      runner.reset("close the box")
      np.testing.assert_allclose(runner.act(pfx.robot_obs(c, None, seed=0)), actions[0],
                                 rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(runs["fast"][0], runs["previous"][0], rtol=1e-5, atol=1e-6)
  # Slices of a stacked buffer are the leaves themselves: the same programs' arithmetic.
  np.testing.assert_allclose(runs["stacked"][0], runs["fast"][0], rtol=1e-6, atol=1e-7)
  assert runs["fast"][1] == runs["previous"][1] == runs["stacked"][1] == [
      (True, 0), (False, 0), (True, 0), (False, 0), (True, 4), (False, 4), (True, 4), (False, 4)]
  # Each kind of step is handed the same few stacked buffers and offsets, not a buffer per leaf.
  (_, refresh), (_, system1) = runner._programs["refresh"], runner._programs["system1"]
  buffers, offsets = refresh
  assert refresh is system1 and len(buffers) < len(jax.tree.leaves(params)) / 4
  assert [int(o) for o in offsets] == list(range(len(offsets))) and offsets
  # The observation check is cached by shape, its value checks are not.
  obs = pfx.robot_obs(c, None)
  obs["state"][0] = np.nan
  logged = len(runner.log)
  with pytest.raises(ValueError, match=r"obs\['state'\]: 1 non-finite"):
    runner.act(obs)
  assert len(runner.log) == logged  # no step taken
