"""Every ablation and baseline is one config flag that trains a step and acts through policy_fn.

The flags (docs/design.md, "Configs"): ``s1_blocks``, a System 1 input off, ``slow_fast_ratio``,
``action_chunk``, ``loss.use_slow``, the paper's input variants 1-3 (the config string
``tiny:variant<i>``) and the baselines ``variant=autoregressive`` (OpenVLA-like) and
``variant=separate_head`` (CogACT-like). Each case builds the training batch of the data
contract for ITS inputs only (so a system that read a key it was configured without would fail),
takes one gradient step of ``fis_loss`` and checks that it lowers the loss, and samples actions
with ``policy_fn`` from an observation that holds only the keys the config reads.
"""

from __future__ import annotations

import os

import _policy_fixtures as pfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _model_testing import random_obs, random_params

import fisjax
from fisjax import losses
from fisjax.inference import policy as policy_lib
from fisjax.inference.runner import ControlLoop

#: The smallest shapes that keep every structural feature: one 8x8 patch per view, two blocks
#: per tower and in the LLM, three point-tokenizer stages.
NANO = {
    "model.image_size": 8,
    "model.action_chunk": 2,
    "model.s1_blocks": 1,
    "model.vision.patch_size": 8,
    "model.vision.siglip": {"width": 16, "depth": 2, "heads": 2, "mlp_dim": 32},
    "model.vision.dino": {"width": 16, "depth": 2, "heads": 2, "mlp_dim": 32},
    "model.pointcloud.num_points": 16,
    "model.pointcloud.num_groups": (8, 4, 2),
    "model.pointcloud.group_size": (4, 4, 4),
    "model.llm": {"width": 32, "depth": 2, "heads": 2, "kv_heads": 1, "mlp_dim": 48,
                  "max_seq_len": 96},
    "model.text.max_len": 40,
    "model.separate_head": {"width": 16, "depth": 1, "heads": 2, "mlp_dim": 32},
    "model.diffusion.repeated_diffusion_steps": 2,
}

CASES = {
    "paper": ("tiny", {}),
    "s1_blocks_2": ("tiny", {"model.llm.depth": 3, "model.s1_blocks": 2}),
    "s1_no_point_cloud": ("tiny", {"model.system1_inputs": ("image", "state")}),
    "s1_no_image": ("tiny", {"model.system1_inputs": ("point_cloud", "state")}),
    "s1_no_state": ("tiny", {"model.system1_inputs": ("image", "point_cloud")}),
    "slow_fast_ratio_2": ("tiny", {"model.slow_fast_ratio": 2}),
    "action_chunk_4": ("tiny", {"model.action_chunk": 4}),
    "no_l_slow": ("tiny", {"model.loss.use_slow": False}),
    "input_variant_1": ("tiny:variant1", {}),
    "input_variant_2": ("tiny:variant2", {}),
    "input_variant_3": ("tiny:variant3", {}),
    "autoregressive": ("tiny", {"model.variant": "autoregressive"}),
    "separate_head": ("tiny", {"model.variant": "separate_head"}),
}

OBS_KEY = {"image": "images", "point_cloud": "point_cloud", "state": "state"}


def contract_batch(c, batch: int = 2) -> dict:
  """The training batch of docs/design.md for ``c``'s inputs: exactly the keys it names."""
  s2 = random_obs(c, batch, seed=0)
  s1 = random_obs(c, batch, seed=1)
  s2_keys = ["tokens", "token_mask", "target_mask"] + [
      OBS_KEY[i] for i in c.system2_inputs if i in OBS_KEY]
  s1_keys = [OBS_KEY[i] for i in c.system1_inputs] if c.variant == "fis" else []
  rng = np.random.default_rng(2)
  return {
      "s2_obs": {k: np.asarray(s2[k]) for k in s2_keys},
      "s1_obs": {k: np.asarray(s1[k]) for k in s1_keys},
      "actions": rng.uniform(-1, 1, (batch, c.action_chunk, c.action_dim)).astype(np.float32),
      "action_mask": np.ones((batch, c.action_chunk), bool),
  }


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_variant_trains_a_step_and_acts(case):
  name, overrides = CASES[case]
  config = fisjax.load_config(name, {**NANO, **overrides})
  c = config.model
  params = random_params(config)
  batch = contract_batch(c)
  rng = jax.random.PRNGKey(0)
  losses.validate_batch(batch, c)

  grad_fn = pfx.fast_jit(jax.value_and_grad(
      lambda p, b: losses.fis_loss(p, c, b, rng), has_aux=True))
  (loss, metrics), grads = grad_fn(params, batch)
  assert np.isfinite(float(loss)), metrics
  if not c.loss.use_slow:
    np.testing.assert_allclose(float(loss), float(metrics["l_fast"]), rtol=1e-6)
  if c.variant == "autoregressive":
    assert float(metrics["l_fast"]) == 0.0 and "action_head" not in params
  else:
    assert float(metrics["l_fast"]) > 0.0
  if c.variant == "separate_head":
    assert "diffusion_head" in params
  # One normalised gradient step lowers the loss on the same batch and noise.
  norm = jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads)))
  assert float(norm) > 0.0
  stepped = jax.tree.map(lambda p, g: p - 1e-3 * g / norm, params, grads)
  (loss_after, _), _ = grad_fn(stepped, batch)
  assert float(loss_after) < float(loss)

  # policy_fn on an observation with only the keys this config reads.
  pf = policy_lib.make_policy_fn(config, pfx.norm_stats())
  obs = pfx.robot_obs(c, 2, policy=pf)
  for key, obs_key in OBS_KEY.items():
    if key not in pf.inputs:
      del obs[obs_key]
  actions, _ = pfx.fast_jit(pf)(params, obs, jax.random.PRNGKey(1))
  assert actions.shape == (2, c.action_chunk, c.action_dim)
  assert np.all(np.isfinite(np.asarray(actions)))
  assert set(np.unique(np.asarray(actions)[..., -1])) <= {0.0, 1.0}
  assert ControlLoop(pf).n == c.slow_fast_ratio  # the runner's System 2 period


def test_input_variants_are_the_papers():
  """Appendix, "input variants of FiS-VLA": (System 1 inputs, System 2 inputs)."""
  expected = {
      "": ({"image", "point_cloud", "state"}, {"language", "image"}),
      ":variant1": ({"image", "state"}, {"language", "image", "point_cloud"}),
      ":variant2": ({"image"}, {"language", "image", "point_cloud", "state"}),
      ":variant3": ({"image", "point_cloud", "state"}, {"language", "image", "point_cloud"}),
  }
  for suffix, (s1, s2) in expected.items():
    for name in ("tiny", "fis7b"):
      c = fisjax.load_config(name + suffix).model
      assert (set(c.system1_inputs), set(c.system2_inputs)) == (s1, s2), name + suffix
  path = os.path.join(pfx.root(), "configs", "tiny.py")
  assert fisjax.load_config(path + ":variant1").model.system1_inputs == ("image", "state")
  with pytest.raises(ValueError, match=r"unknown input variant; expected one of \['paper', "
                                       r"'variant1', 'variant2', 'variant3'\]"):
    fisjax.load_config("tiny:variant4")
  # "dagger" adds the DAgger round (normalised with the demonstrations' statistics) to any
  # variant; two variants at once are refused.
  c = fisjax.load_config("tiny:variant1,dagger")
  assert c.model.system1_inputs == ("image", "state")
  assert [(d.name, d.stats_from) for d in c.data.datasets] == [
      ("fisjax_sim", ""), ("fisjax_sim_dagger", "fisjax_sim")]
  assert len(fisjax.load_config("tiny").data.datasets) == 1
  with pytest.raises(ValueError, match="unknown input variant"):
    fisjax.load_config("tiny:variant1,variant2")
