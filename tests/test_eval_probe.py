"""The observation probe (fisjax.eval.probe) on synthetic inputs with known answers."""

import os

import numpy as np
import pytest

from fisjax import geometry
from fisjax.eval import probe

CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


def test_blind_and_errors_are_the_closed_forms():
  target = np.array([[0.0, 0, 0], [0.2, 0, 0], [1.0, 1, 1], [0.0, 0, 0]], np.float32)
  task_id, train = np.array([0, 0, 1, 1]), np.array([True, True, True, False])
  pred = probe.blind(target, task_id, train)
  np.testing.assert_allclose(pred, [[0.1, 0, 0], [0.1, 0, 0], [1, 1, 1], [1, 1, 1]], atol=1e-6)
  e = probe.errors_cm(pred, target, np.array([True, True, False, True]))
  np.testing.assert_allclose([e["mean"], e["median"]], [(10 + 10 + 100 * 3 ** 0.5) / 3, 10],
                             rtol=1e-5)


def test_point_probe_learns_a_target_its_max_pool_can_read():
  rng = np.random.default_rng(0)
  n = 256
  target = rng.uniform([0.2, -0.4, 0.0], [0.9, 0.4, 0.5], (n, 3)).astype(np.float32)
  # An object of 4 cm around the target: its points' max is the target + 2 cm, for max-pooling.
  points = (target[:, None] + rng.uniform(-0.02, 0.02, (n, 32, 3))).astype(np.float32)
  task = np.ones((n, 1), np.float32)
  train = np.arange(n) >= 64
  pred = probe.fit(probe.PointProbe(), points, task, target, train, steps=200)
  test = ~train
  blind = probe.errors_cm(probe.blind(target, np.zeros(n, int), train), target, test)["mean"]
  assert probe.errors_cm(pred, target, test)["mean"] < 0.25 * blind


def test_clouds_crop_to_the_workspace_box():
  k = geometry.intrinsics_from_fovy(90.0, 32, 32)
  obs = {"depth": np.full((1, 32, 32), 0.3, np.float32), "intrinsics": k,
         "extrinsics": np.eye(4, dtype=np.float32)[None]}  # world = camera frame: z = depth
  full = probe.clouds(obs, 200, cropped=False)[0]
  crop = probe.clouds(obs, 200, cropped=True)[0]
  low, high = np.asarray(probe.CROP)
  assert full.shape == crop.shape == (200, 3)
  assert np.all((crop >= low) & (crop <= high))
  assert np.any(full[:, 0] < low[0])  # the uncropped view reaches outside the box


def test_correction_study_reads_the_view_that_holds_the_correction(monkeypatch):
  # Synthetic states: the wrist view's colour planes are the correction (a move from the
  # gripper), the front view's the grasp's world position (the correction + the gripper's).
  # Each view is read best in its own frame, and the world rows must take the gripper off.
  def missed(task, image_size, samples, miss, seed=0):
    rng = np.random.default_rng(seed)
    target = rng.uniform(-miss, miss, (samples, 3)).astype(np.float32)
    state = np.zeros((samples, 7), np.float32)
    state[:, :3] = rng.uniform(0.3, 0.6, (samples, 3))
    def planes(v, low, high):
      return np.broadcast_to((255 * (v - low) / (high - low))[:, None, None, :],
                             (samples, image_size, image_size, 3)).astype(np.uint8)
    return {"image": planes(target + state[:, :3], 0.25, 0.65),
            "image_wrist": planes(target, -miss, miss), "state": state, "target": target}

  monkeypatch.setattr(probe, "missed_observations", missed)
  rows = probe.correction_study(["close_box"], [8], samples=probe.TEST + 192, steps=150,
                                miss=0.04, log=lambda _: None)
  error = {r["input"]: r["all"]["mean"] for r in rows}
  assert list(error) == ["blind", "state", "front", "wrist", "front+wrist",
                         "state (world target)", "front (world target)", "wrist (world target)"]
  assert error["wrist"] < 0.3 * error["blind"] and error["front+wrist"] < 0.5 * error["blind"]
  assert error["front (world target)"] < 0.3 * error["blind"]
  assert error["state"] > 0.7 * error["blind"]  # the state alone: the gripper, not the object


def test_study_probes_the_policys_towers_at_each_patch_size(monkeypatch):
  # Synthetic renders whose colour planes are the target: readable by any image probe.
  def rendered(task, image_size, samples, seed=0):
    rng = np.random.default_rng(seed)
    target = rng.uniform([0.2, -0.4, 0.0], [0.9, 0.4, 0.5], (samples, 3)).astype(np.float32)
    scaled = 255 * (target - [0.2, -0.4, 0.0]) / [0.7, 0.8, 0.5]
    image = np.broadcast_to(scaled[:, None, None, :], (samples, image_size, image_size, 3))
    return {"image": image.astype(np.uint8), "target": target}

  monkeypatch.setattr(probe, "observations", rendered)
  rows = probe.study(["close_box"], [16], [], samples=probe.TEST + 192, steps=150,
                     log=lambda _: None, towers=os.path.join(CONFIGS, "tiny.py"),
                     patch_sizes=(8, 4), tower_lr=1e-3)
  assert [(r["input"], r.get("patch_size")) for r in rows] == [
      ("blind", None), ("image", None), ("towers", 8), ("towers", 4)]
  error = {(r["input"], r.get("patch_size")): r["all"]["mean"] for r in rows}
  for key in [("towers", 8), ("towers", 4)]:
    assert error[key] < 0.3 * error[("blind", None)], (key, error)
  assert "| towers | 16 | 4 |" in probe.table(rows)


def test_tower_config_takes_the_probes_sizes_and_refuses_a_patch_that_does_not_divide(
    monkeypatch):
  model = probe.tower_config(os.path.join(CONFIGS, "sim_gpu.py"), 64, 4)
  assert (model.image_size, model.vision.patch_size, model.vision.siglip.width) == (64, 4, 128)
  with pytest.raises(ValueError, match="--patch-sizes: 5 px does not divide the 64 px image"):
    probe.tower_config(os.path.join(CONFIGS, "sim_gpu.py"), 64, 5)
  # In a study, before any rendering.
  monkeypatch.setattr(probe, "observations", lambda *a, **k: pytest.fail("rendered"))
  with pytest.raises(ValueError, match="--patch-sizes: 5 px"):
    probe.study(["close_box"], [64], [], samples=probe.TEST + 1, steps=1,
                towers=os.path.join(CONFIGS, "sim_gpu.py"), patch_sizes=(8, 5))
