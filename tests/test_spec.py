"""The observation contract (fisjax/spec.py): one statement that the loader's batches, the model,
the loss and the policy's own model observations all satisfy."""

from __future__ import annotations

import _policy_fixtures as pfx
import numpy as np
import pytest
from _model_testing import micro_config, random_batch

from fisjax import spec
from fisjax.inference import policy as policy_lib


def identity_stats(dim):
  part = {"q01": -np.ones(dim, np.float32), "q99": np.ones(dim, np.float32),
          "mask": np.ones(dim, bool)}
  return {"action": part, "state": part}


def test_training_batch_and_policy_obs_satisfy_one_spec():
  c = micro_config().model
  batch = random_batch(c, 3)
  assert spec.check_tree(batch, spec.training_batch(c, c.system1_inputs)) == 3
  # What the policy hands the model from a robot's observation has System 1's and System 2's
  # keys with the shapes the loader trains on (the same spec, so they cannot drift apart).
  pf = policy_lib.make_policy_fn(micro_config(), identity_stats(7))
  model_obs = pf.model_obs(pfx.robot_obs(c, 2, instruction="box", policy=pf))
  s2 = {k: v for k, v in spec.training_batch(c, c.system1_inputs)["s2_obs"].items()
        if k != "target_mask"}
  assert spec.check_tree(model_obs, {**s2, **spec.model_obs(c, c.system1_inputs)}, "obs") == 2
  # The robot-side spec is the model's without the view axis, per camera.
  robot = spec.robot_obs(c, ("image", "state"))
  assert robot["images"]["front"].shape == spec.model_obs(c, ("image",))["images"].shape[1:]
  assert robot["tokens"].shape == (c.text.max_len,)


@pytest.mark.parametrize("path,value,pattern", [
    (("s1_obs", "state"), np.zeros((3, 6), np.float32),
     r"batch\['s1_obs'\]\['state'\]: expected shape \[B, 7\] float32, got \[3, 6\] float32"),
    (("s2_obs", "images"), np.zeros((3, 1, 16, 16, 3), np.float32),
     r"batch\['s2_obs'\]\['images'\]: expected shape \[B, 1, 16, 16, 3\] uint8, got "
     r"\[3, 1, 16, 16, 3\] float32"),
    (("actions",), np.zeros((2, 2, 7), np.float32),
     r"batch\['actions'\]: expected shape \[B, 2, 7\] float32 \(batch 3\), got \[2, 2, 7\]"),
    (("s1_obs", "point_cloud"), None,
     r"batch\['s1_obs'\]\['point_cloud'\]: missing; expected \[B, 32, 3\] float32"),
])
def test_check_tree_names_the_key_and_both_shapes(path, value, pattern):
  c = micro_config().model
  batch = random_batch(c, 3)
  node = batch
  for key in path[:-1]:
    node = node[key]
  if value is None:
    del node[path[-1]]
  else:
    node[path[-1]] = value
  with pytest.raises(ValueError, match=pattern):
    spec.check_tree(batch, spec.training_batch(c, c.system1_inputs))
