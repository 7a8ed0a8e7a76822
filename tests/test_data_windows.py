"""FiS windows at episode starts and ends, against a hand computation."""

import ml_collections
import numpy as np
import pytest
from test_runner import StubPolicy, _run_loop

from fisjax.data.windows import EpisodeBlock, latent_age_stride, sample_offsets, window_steps
from fisjax.inference.runner import ControlLoop


def test_window_steps_by_hand():
  # One episode of T = 5 steps, chunk H = 3.
  t = np.array([0, 0, 1, 2, 3, 4, 4])
  j = np.array([0, 3, 3, 1, 0, 2, 3])
  s2, act, mask, s2_act = window_steps(t, j, np.full(7, 5), 3)
  np.testing.assert_array_equal(s2, [0, 0, 0, 1, 3, 2, 1])  # max(t - j, 0)
  np.testing.assert_array_equal(act, [[0, 1, 2], [0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4],
                                      [4, 4, 4], [4, 4, 4]])
  np.testing.assert_array_equal(mask, [[1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 1, 0],
                                       [1, 0, 0], [1, 0, 0]])
  np.testing.assert_array_equal(s2_act, [[0, 1, 2], [0, 1, 2], [0, 1, 2], [1, 2, 3], [3, 4, 4],
                                         [2, 3, 4], [1, 2, 3]])


def test_window_steps_rejects_steps_outside_episode():
  with pytest.raises(ValueError, match="outside"):
    window_steps(np.array([5]), np.array([0]), np.array([5]), 2)


def _block():
  """Two episodes (T = 2 and 4); action = [step, episode], state = [10 step, episode]."""
  lengths = [2, 4]
  steps = [(e, s) for e, n in enumerate(lengths) for s in range(n)]
  actions = np.array([[s, e] for e, s in steps], np.float32)
  state = np.array([[10 * s, e] for e, s in steps], np.float32)
  image = np.zeros((len(steps), 2, 2, 3), np.uint8)
  image[:, 0, 0, 0] = [10 * e + s for e, s in steps]
  return EpisodeBlock(
      episode_ids=np.array([7, 9]), starts=np.array([0, 2]), lengths=np.array(lengths),
      images={"front": image}, state=state, actions=actions,
      instructions=[f"go {e}" for e, _ in steps], plans=[f"p{e}{s}" for e, s in steps])


def _fake_prompt(instruction, plan, actions):
  # Records what System 2's text was built from: tokens = [ord(plan), actions flattened].
  tokens = np.array([ord(c) for c in instruction + "|" + (plan or "")] +
                    list(actions.reshape(-1).astype(int)) + [0] * 4)[:24]
  tokens = np.pad(tokens, (0, 24 - len(tokens)))
  return {"tokens": tokens, "token_mask": tokens != 0, "target_mask": tokens < 0}


def test_block_windows_by_hand():
  block = _block()
  # Flat ids: episode 0 = steps 0, 1; episode 1 = flat 2..5 = steps 0..3.
  flat = np.array([0, 1, 2, 5, 5, 4])
  j = np.array([2, 3, 1, 0, 3, 1])
  w = block.windows(flat, j, 3, _fake_prompt)
  # Hand: (episode, t) = (0,0) (0,1) (1,0) (1,3) (1,3) (1,2); s2 = max(t - j, 0).
  np.testing.assert_array_equal(w["info"]["episode"], [7, 7, 9, 9, 9, 9])
  np.testing.assert_array_equal(w["info"]["t"], [0, 1, 0, 3, 3, 2])
  np.testing.assert_array_equal(w["info"]["s2_step"], [0, 0, 0, 3, 0, 1])
  want_actions = [[[0, 0], [1, 0], [1, 0]],   # T=2: a0 a1, then a1 repeated
                  [[1, 0], [1, 0], [1, 0]],
                  [[0, 1], [1, 1], [2, 1]],
                  [[3, 1], [3, 1], [3, 1]],
                  [[3, 1], [3, 1], [3, 1]],
                  [[2, 1], [3, 1], [3, 1]]]
  np.testing.assert_array_equal(w["actions"], want_actions)
  np.testing.assert_array_equal(w["action_mask"], [[1, 1, 0], [1, 0, 0], [1, 1, 1], [1, 0, 0],
                                                   [1, 0, 0], [1, 1, 0]])
  np.testing.assert_array_equal(w["s1_images"]["front"][:, 0, 0, 0], [0, 1, 10, 13, 13, 12])
  np.testing.assert_array_equal(w["s2_images"]["front"][:, 0, 0, 0], [0, 0, 10, 13, 10, 11])
  np.testing.assert_array_equal(w["s1_state"][:, 0], [0, 10, 0, 30, 30, 20])
  np.testing.assert_array_equal(w["s2_state"][:, 0], [0, 0, 0, 30, 0, 10])
  # System 2's text: instruction, plan at s2 = t - j, actions a[s2 : s2 + 3] (repeat-last).
  want_text = ["go 0|p00", "go 0|p00", "go 1|p10", "go 1|p13", "go 1|p10", "go 1|p11"]
  want_s2_actions = [[0, 0, 1, 0, 1, 0], [0, 0, 1, 0, 1, 0], [0, 1, 1, 1, 2, 1],
                     [3, 1, 3, 1, 3, 1], [0, 1, 1, 1, 2, 1], [1, 1, 2, 1, 3, 1]]
  for b in range(6):
    assert "".join(chr(c) for c in w["tokens"][b][:8]) == want_text[b]
    np.testing.assert_array_equal(w["tokens"][b][8:14], want_s2_actions[b])  # H=3 x 2 dims


def test_block_windows_without_plan():
  w = _block().windows(np.array([3]), np.array([1]), 3, _fake_prompt, use_plan=False)
  assert "".join(chr(c) for c in w["tokens"][0][:5]) == "go 1|"
  np.testing.assert_array_equal(w["tokens"][0][5:11], [0, 1, 1, 1, 2, 1])


@pytest.mark.parametrize("horizon,ensemble", [(3, False), (3, True), (1, False)])
def test_training_latent_ages_are_the_runners(horizon, ensemble):
  """``data.latent_age="runner"``: the System 2 offsets training draws are distributed as the
  latent ages of the control loop's System 1 calls (open loop: multiples of H; with temporal
  ensembling: every step)."""
  ratio = 4
  loop = ControlLoop(StubPolicy(horizon=horizon, ratio=ratio), temporal_ensemble=ensemble)
  _, infos, _ = _run_loop(loop, ratio * horizon * 6, batch=1)
  runner = [int(i["latent_age"]) for i in infos if bool(i["system1"])]
  config = ml_collections.ConfigDict({
      "model": {"action_chunk": horizon, "slow_fast_ratio": ratio},
      "data": {"latent_age": "runner"}, "eval": {"temporal_ensemble": ensemble}})
  j = sample_offsets(np.random.default_rng(0), ratio, 4000, latent_age_stride(config))
  ages, counts = np.unique(runner, return_counts=True)
  np.testing.assert_array_equal(np.unique(j), ages)
  np.testing.assert_allclose(np.bincount(j)[ages] / len(j), counts / counts.sum(), atol=0.03)
