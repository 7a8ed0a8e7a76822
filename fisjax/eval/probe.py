"""Can the observation carry the precision the tasks need? A probe regresses the approach target
from the observation alone.

    python -m fisjax.eval.probe [--tasks all --image-sizes 64,96,128 --points 256,512,1024 \
        --samples 320 --out docs/experiments/results/probe.json]

The policy's first move goes to the expert's first keyframe (``task.waypoints(data).pos[0]``,
the approach target, m, world frame), which the objects' placement decides. For each image size
the suite's initial states are rendered; a small probe network per input, trained on
``samples - 64`` initial states per task (one network for all tasks, the task as a one-hot),
predicts that target for 64 held-out states per task. Its error (cm) says whether the input holds
the position at the precision the tasks tolerate (``python -m fisjax.eval.tolerance``: a mean
translation error of 16 mm leaves the expert 0.88, 32 mm 0.64); the "blind" row predicts each
task's mean target, the error of a policy that ignores the observation.

Inputs: ``image`` (the front camera's RGB, a 4-layer stride-2 CNN) and ``points`` (a PointNet:
per-point MLP, max-pool) from the same render's depth: ``N`` points of every seen surface or,
``cropped``, of those inside the workspace box :data:`CROP`. ``--towers CONFIG`` adds the
policy's own vision towers (``config.model``'s DINOv2 + SigLIP pair, from scratch, at each of
``--patch-sizes``) under the same head: told the target directly, do they read it as the CNN
does? A diagnostic: slow on a CPU (one reset program per task and image size), minutes on a GPU.

``--after-miss CM`` asks the question of the next decision instead: the approach is executed with
an error drawn uniformly within +-CM per axis (the size of a trained policy's miss), and the probe
predicts the expert's next translation from that state (the move that corrects the miss, m),
reading the robot state beside the front view, the wrist view, or both (channels stacked).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from fisjax import config as config_lib
from fisjax import sim
from fisjax.data import transforms
from fisjax.eval.evaluate import resolve_tasks
from fisjax.models import vit

#: The workspace box of ``--config.model.pointcloud.bounds`` (docs/experiments/point_cloud_crop.md).
CROP = ((0.2, -0.45, 0.005), (0.9, 0.45, 0.6))
#: Held-out initial states per task.
TEST = 64


def observations(task: str, image_size: int, samples: int, seed: int = 0) -> dict:
  """``samples`` initial states of ``task`` rendered at ``image_size``.

  Returns:
    ``image`` uint8 [n, S, S, 3], ``depth`` float32 [n, S, S] (m), ``extrinsics`` [n, 4, 4],
    ``intrinsics`` [3, 3], ``target`` float32 [n, 3] (the approach target, m, world frame).
  """
  env = sim.make(task, image_size=image_size, num_points=1)

  def one(rng):
    state = env.reset(rng)
    return {"image": state.obs["image"], "depth": state.obs["depth"],
            "extrinsics": env.cameras[0].extrinsics(state.data),
            "target": env.task.waypoints(state.data).pos[0]}

  keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), image_size), samples)
  out = jax.device_get(jax.jit(jax.vmap(one))(keys))
  return {**{k: np.asarray(v) for k, v in out.items()},
          "intrinsics": np.asarray(env.cameras[0].intrinsics)}


def missed_observations(task: str, image_size: int, samples: int, miss: float,
                        seed: int = 0) -> dict:
  """``samples`` states of ``task`` after an approach that missed the expert's by an offset
  uniform in ``[-miss, miss]`` m per axis, seen by the front and the wrist camera.

  Returns:
    ``image``, ``image_wrist`` uint8 [n, S, S, 3], ``state`` float32 [n, 7] (the robot's), and
    ``target`` float32 [n, 3]: the expert's next translation from that state (m), which
    corrects the miss.
  """
  env = sim.make(task, image_size=image_size, num_points=1, cameras=("front", "wrist"))

  def one(rng):
    reset_key, miss_key = jax.random.split(rng)
    state = env.reset(reset_key)
    approach, _ = env.expert(state)
    offset = jax.random.uniform(miss_key, (3,), minval=-miss, maxval=miss)
    state = env.step(state, approach.at[:3].add(offset))
    correction, _ = env.expert(state)
    return {"image": state.obs["image"], "image_wrist": state.obs["image_wrist"],
            "state": state.obs["state"], "target": correction[:3]}

  keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), image_size), samples)
  # In batches of 32: one program over hundreds of env steps at once stalled XLA:CPU (no load).
  run = jax.jit(jax.vmap(one))
  keys = np.concatenate([keys, np.repeat(keys[-1:], -samples % 32, 0)])
  out = [jax.device_get(run(keys[i:i + 32])) for i in range(0, len(keys), 32)]
  return {k: np.concatenate([o[k] for o in out])[:samples] for k in out[0]}


def clouds(obs: dict, num: int, cropped: bool, seed: int = 0) -> np.ndarray:
  """``[n, num, 3]`` float32 world points from ``obs``' depth (:func:`observations`)."""
  rng = np.random.default_rng(seed)
  n = obs["depth"].shape[0]
  return np.stack([transforms.cloud_from_depth(rng, [obs["depth"][i]], [obs["intrinsics"]],
                                               [obs["extrinsics"][i]], num,
                                               np.asarray(CROP) if cropped else None)
                   for i in range(n)])


class ImageProbe(nn.Module):
  """uint8 [B, S, S, 3] + task one-hot [B, T] -> [B, 3]."""

  @nn.compact
  def __call__(self, image, task):
    x = image.astype(jnp.float32) / 127.5 - 1.0
    for width in (16, 32, 64, 64):
      x = nn.relu(nn.Conv(width, (3, 3), strides=2)(x))
    x = jnp.concatenate([x.reshape(x.shape[0], -1), task], axis=-1)
    return nn.Dense(3)(nn.relu(nn.Dense(256)(x)))


class TowerProbe(nn.Module):
  """The policy's vision towers (:class:`fisjax.models.vit.DinoSigLIP` of ``model_config``):
  uint8 [B, S, S, 3] + task one-hot [B, T] -> [B, 3]; every patch token projected to 16
  channels and flattened, as :class:`ImageProbe` flattens its last feature map."""
  model_config: object

  @nn.compact
  def __call__(self, image, task):
    tokens = vit.DinoSigLIP(self.model_config)(image[:, None])  # [B, P, Wd + Ws]
    x = nn.Dense(16)(tokens).reshape(image.shape[0], -1)
    x = jnp.concatenate([x, task], axis=-1)
    return nn.Dense(3)(nn.relu(nn.Dense(256)(x)))


def tower_config(path: str, image_size: int, patch_size: int):
  """``path``'s ``config.model`` with the probe's image and patch size."""
  model = config_lib.load_config(path).model
  if image_size % patch_size:
    raise ValueError(f"--patch-sizes: {patch_size} px does not divide the {image_size} px image")
  model.image_size, model.vision.patch_size = image_size, patch_size
  return model


class PointProbe(nn.Module):
  """float32 [B, N, 3] (m, world) + task one-hot [B, T] -> [B, 3]."""

  @nn.compact
  def __call__(self, points, task):
    x = points - jnp.asarray([0.5, 0.0, 0.1])  # about the table's centre
    for width in (64, 128, 256):
      x = nn.relu(nn.Dense(width)(x))
    x = jnp.concatenate([x.max(axis=1), task], axis=-1)
    return nn.Dense(3)(nn.relu(nn.Dense(256)(x)))


def fit(module: nn.Module, inputs: np.ndarray, task: np.ndarray, target: np.ndarray,
        train: np.ndarray, steps: int = 1500, batch: int = 64, lr: float = 1e-3,
        seed: int = 0) -> np.ndarray:
  """Trains ``module`` to predict ``target`` [n, 3] on the rows ``train`` (bool [n]); returns
  its predictions [n, 3] for every row (m). Targets are standardised over the training rows."""
  mean, std = target[train].mean(0), target[train].std(0) + 1e-6
  y = (target - mean) / std
  params = module.init(jax.random.PRNGKey(seed), inputs[:1], task[:1])
  opt = optax.adam(optax.cosine_decay_schedule(lr, steps))
  opt_state = opt.init(params)

  @jax.jit
  def step(params, opt_state, x, t, y):
    loss, grads = jax.value_and_grad(
        lambda p: jnp.mean((module.apply(p, x, t) - y) ** 2))(params)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  rows = np.flatnonzero(train)
  rng = np.random.default_rng(seed)
  for _ in range(steps):
    pick = rng.choice(rows, size=min(batch, rows.size), replace=False)
    params, opt_state, _ = step(params, opt_state, inputs[pick], task[pick], y[pick])
  predict = jax.jit(module.apply)
  pred = np.concatenate([np.asarray(predict(params, inputs[i:i + 256], task[i:i + 256]))
                         for i in range(0, len(inputs), 256)])
  return pred * std + mean


def errors_cm(pred: np.ndarray, target: np.ndarray, rows: np.ndarray) -> dict:
  """Euclidean error (cm) on ``rows``: mean, median, p90."""
  e = 100.0 * np.linalg.norm(pred[rows] - target[rows], axis=-1)
  return {"mean": float(e.mean()), "median": float(np.median(e)), "p90": float(np.quantile(e, 0.9))}


def blind(target: np.ndarray, task_id: np.ndarray, train: np.ndarray) -> np.ndarray:
  """Each row's task's mean training target: the prediction of a probe that sees nothing."""
  pred = np.zeros_like(target)
  for t in np.unique(task_id):
    pred[task_id == t] = target[train & (task_id == t)].mean(0)
  return pred


def _row(tasks, task_id, target, test, pred, **keys) -> dict:
  return {**keys, "all": errors_cm(pred, target, test),
          "per_task": {t: errors_cm(pred, target, test & (task_id == i))
                       for i, t in enumerate(tasks)}}


def _check_samples(samples: int) -> None:
  if samples <= TEST:
    raise ValueError(f"--samples: expected more than the {TEST} held-out states per task, got "
                     f"{samples}")


def study(tasks: Sequence[str], image_sizes: Sequence[int], points: Sequence[int],
          samples: int, steps: int, seed: int = 0, log=print, towers: str = "",
          patch_sizes: Sequence[int] = (8,), tower_lr: float = 3e-4) -> list[dict]:
  """The probe's held-out errors for each input; rows ``{"input", "image_size", "points",
  "cropped", "patch_size", "all": {...}, "per_task": {task: {...}}}`` (cm). ``towers``: a
  config file whose vision towers are probed too (:class:`TowerProbe`), at each of
  ``patch_sizes`` and peak learning rate ``tower_lr``."""
  _check_samples(samples)
  # Before any rendering: a wrong config or patch size fails at once, not after minutes.
  tower_models = {(size, patch): tower_config(towers, size, patch)
                  for size in image_sizes for patch in patch_sizes} if towers else {}
  rows = []
  for size in image_sizes:
    t0 = time.perf_counter()
    per_task = [observations(t, size, samples, seed) for t in tasks]
    log(f"probe: {len(tasks)} tasks x {samples} initial states at {size} px in "
        f"{time.perf_counter() - t0:.0f} s")
    task_id = np.repeat(np.arange(len(tasks)), samples)
    onehot = np.eye(len(tasks), dtype=np.float32)[task_id]
    target = np.concatenate([o["target"] for o in per_task]).astype(np.float32)
    train = np.tile(np.arange(samples) >= TEST, len(tasks))
    test = ~train

    def row(kind, pred, size=size, target=target, test=test, task_id=task_id, **extra):
      r = _row(tasks, task_id, target, test, pred, input=kind, image_size=size, **extra)
      log(f"probe: {kind:6s} {size:3d} px {extra}: mean {r['all']['mean']:.2f} cm, "
          f"p90 {r['all']['p90']:.2f} cm")
      rows.append(r)

    if size == image_sizes[0]:
      row("blind", blind(target, task_id, train))
    images = np.concatenate([o["image"] for o in per_task])
    row("image", fit(ImageProbe(), images, onehot, target, train, steps, seed=seed))
    for (tower_size, patch), model_config in tower_models.items():
      if tower_size == size:
        row("towers", fit(TowerProbe(model_config), images, onehot, target, train, steps,
                          lr=tower_lr, seed=seed), patch_size=patch)
    for n in points:
      for cropped in (False, True):
        cloud = np.concatenate([clouds(o, n, cropped, seed) for o in per_task])
        row("points", fit(PointProbe(), cloud, onehot, target, train, steps, seed=seed),
            points=n, cropped=cropped)
  return rows


def correction_study(tasks: Sequence[str], image_sizes: Sequence[int], samples: int,
                     steps: int, miss: float, seed: int = 0, log=print) -> list[dict]:
  """The probe's held-out errors (cm) predicting the correction after a missed approach
  (:func:`missed_observations`) from the robot state beside each view; rows as :func:`study`'s,
  ``input`` one of ``blind``, ``state``, ``front``, ``wrist``, ``front+wrist`` and the first
  three with ``(world target)``."""
  _check_samples(samples)
  rows = []
  for size in image_sizes:
    t0 = time.perf_counter()
    per_task = [missed_observations(t, size, samples, miss, seed) for t in tasks]
    log(f"probe: {len(tasks)} tasks x {samples} missed approaches (+-{100 * miss:.1f} cm) at "
        f"{size} px in {time.perf_counter() - t0:.0f} s")
    task_id = np.repeat(np.arange(len(tasks)), samples)
    # The robot state rides beside the task one-hot: the front view needs it to turn the
    # object's place into a move from the gripper.
    state = np.concatenate([o["state"] for o in per_task]).astype(np.float32)
    known = np.concatenate([np.eye(len(tasks), dtype=np.float32)[task_id], state], axis=-1)
    target = np.concatenate([o["target"] for o in per_task]).astype(np.float32)
    train = np.tile(np.arange(samples) >= TEST, len(tasks))
    front = np.concatenate([o["image"] for o in per_task])
    wrist = np.concatenate([o["image_wrist"] for o in per_task])
    views = {"state": np.zeros_like(front[:, :4, :4]),  # no pixels: the state alone
             "front": front, "wrist": wrist, "front+wrist": np.concatenate([front, wrist], -1)}
    # "(world target)": the probe predicts the grasp's world position and the gripper's is
    # subtracted after, so a view is not also asked to learn that subtraction.
    tcp = state[:, :3]
    inputs = [("blind", None, False)] + [(v, v, False) for v in views] + [
        (f"{v} (world target)", v, True) for v in ("state", "front", "wrist")]
    for kind, view, world in inputs:
      if view is None:
        pred = blind(target, task_id, train)
      elif world:
        pred = fit(ImageProbe(), views[view], known, target + tcp, train, steps, seed=seed) - tcp
      else:
        pred = fit(ImageProbe(), views[view], known, target, train, steps, seed=seed)
      r = _row(tasks, task_id, target, ~train, pred, input=kind, image_size=size,
               miss_cm=100 * miss)
      log(f"probe: {kind:20s} {size:3d} px: mean {r['all']['mean']:.2f} cm, "
          f"p90 {r['all']['p90']:.2f} cm")
      rows.append(r)
  return rows


def table(rows: Sequence[dict]) -> str:
  """Markdown: one row per input, mean / p90 error (cm) over all tasks' held-out states."""
  lines = ["| input | image px | patch px | points | cropped | mean error (cm) | p90 (cm) |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
  for r in rows:
    lines.append(f"| {r['input']} | {r['image_size']} | {r.get('patch_size', '-')} | "
                 f"{r.get('points', '-')} | {r.get('cropped', '-')} | {r['all']['mean']:.2f} | "
                 f"{r['all']['p90']:.2f} |")
  return "\n".join(lines)


def _ints(text: str, flag: str) -> list[int]:
  try:
    values = [int(v) for v in text.split(",") if v.strip()]
  except ValueError:
    raise SystemExit(f"{flag}: expected comma-separated integers, got {text!r}") from None
  if not values or min(values) < 1:
    raise SystemExit(f"{flag}: expected integers >= 1, got {text!r}")
  return values


def main(argv=None) -> int:
  parser = argparse.ArgumentParser("python -m fisjax.eval.probe", description=__doc__.split(
      "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
  parser.add_argument("--image-sizes", default="64,96,128", help="rendered image sides (px)")
  parser.add_argument("--points", default="256,512,1024", help="points per cloud ('' = none)")
  parser.add_argument("--samples", type=int, default=320,
                      help=f"initial states per task ({TEST} of them held out)")
  parser.add_argument("--steps", type=int, default=1500, help="training steps of each probe")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--after-miss", type=float, default=0.0, metavar="CM",
                      help="probe the correction after an approach missed by up to CM per axis "
                           "(front, wrist, both views) instead of the approach target")
  parser.add_argument("--towers", default="", metavar="CONFIG",
                      help="also probe this config's vision towers (e.g. configs/sim_gpu.py)")
  parser.add_argument("--patch-sizes", default="8", help="the towers' patch sides (px)")
  parser.add_argument("--tower-lr", type=float, default=3e-4,
                      help="the towers' peak learning rate (the CNN's: 1e-3)")
  parser.add_argument("--out", default="", help="also write the rows as JSON to this file")
  args = parser.parse_args(argv)
  if args.after_miss < 0:
    parser.error(f"--after-miss: expected a miss >= 0 cm, got {args.after_miss}")
  tasks, _ = resolve_tasks(args.tasks)
  sizes = _ints(args.image_sizes, "--image-sizes")
  if args.after_miss:
    rows = correction_study(tasks, sizes, args.samples, args.steps, args.after_miss / 100,
                            args.seed)
  else:
    rows = study(tasks, sizes, _ints(args.points, "--points") if args.points else [],
                 args.samples, args.steps, args.seed, towers=args.towers,
                 patch_sizes=_ints(args.patch_sizes, "--patch-sizes"), tower_lr=args.tower_lr)
  print(table(rows))
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
      json.dump({"tasks": list(tasks), "samples": args.samples, "steps": args.steps,
                 "after_miss_cm": args.after_miss, "towers": args.towers, "rows": rows}, f,
                indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
