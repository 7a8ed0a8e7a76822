"""Throughput of the training loader: sim-like data, and RLDS / LeRobot at 224 px.

    PYTHONPATH=$PWD python benchmarks/data_loader.py --episodes 1000 --steps 8
    PYTHONPATH=$PWD python benchmarks/data_loader.py --format all --size 224

``--format array_record|tfrecord|lerobot|all``: windows/s of the whole loader (decoding PNG
frames from RLDS, or mp4 video written by LeRobot's own writer, resizing nothing: stored at
``--size``), over whole epochs of a dataset larger than one block (``cache_episodes``), so the
next block decodes on a background thread while the caller builds batches; no prefetch thread.
One camera, System 1 on image + state (no point clouds, which LeRobot data has not).

The default (no ``--format``):
Writes a sim-layout dataset (64x64 images, 256-point clouds, 7-D state/action, plans) with
fisjax.data.write_rlds_dataset into a temporary folder (or --data-dir), then times
`make_train_loader` (statistics + decoding the whole dataset into memory) and the batches it
yields, with and without augmentation: samples/s made in the caller, and the time `next()` waits
when a prefetch thread works beside a train step that releases the GIL (as a jitted one does).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

import fisjax
from fisjax import geometry
from fisjax.data import make_train_loader, sim_features, write_rlds_dataset


def sim_like_episode(i: int, steps: int, size: int, num_points: int) -> dict:
  rng = np.random.default_rng(i)
  y, x = np.mgrid[0:size, 0:size]
  base = np.stack([x * 255 // size, y * 255 // size, np.full_like(x, 90)], -1)
  images = np.stack([np.roll(base, 3 * t, axis=1) for t in range(steps)]).astype(np.uint8)
  return {
      "steps": {
          "observation": {
              "image": images,
              "depth": np.full((steps, size, size), 1.0, np.float32),
              "point_cloud": rng.normal(size=(steps, num_points, 3)).astype(np.float32),
              "state": rng.normal(size=(steps, 7)).astype(np.float32),
              "joint_pos": rng.normal(size=(steps, 9)).astype(np.float32),
          },
          "action": rng.normal(size=(steps, 7)).astype(np.float32),
          "language_instruction": f"task number {i % 10}",
          "plan": [f"sub-task {t}" for t in range(steps)],
      },
      "episode_metadata": {"task": f"task{i % 10}",
                           "intrinsics": geometry.intrinsics_from_fovy(45, size, size),
                           "extrinsics": np.eye(4, dtype=np.float32)},
  }


def camera_like_frames(i: int, steps: int, size: int) -> np.ndarray:
  """[steps, size, size, 3] uint8 that code like a camera's: a smooth random scene panning
  2 px a step, plus sensor noise (std 3 levels), so that PNG and video sizes are realistic."""
  from PIL import Image
  rng = np.random.default_rng(i)
  coarse = rng.integers(0, 256, (size // 8, size // 8 + steps, 3), dtype=np.uint8)
  scene = np.asarray(Image.fromarray(coarse).resize((size + steps * 2, size), Image.BILINEAR))
  noise = rng.normal(0, 3, (steps, size, size, 3))
  frames = np.stack([scene[:, 2 * t:2 * t + size] for t in range(steps)]).astype(np.float64)
  return np.clip(frames + noise, 0, 255).astype(np.uint8)


def _episode_224(i, steps, size):
  ep = sim_like_episode(i, steps, 8, 8)
  ep["steps"]["observation"]["image"] = camera_like_frames(i, steps, size)
  ep["steps"]["observation"]["depth"] = np.ones((steps, size, size), np.float32)
  return ep


def _write_rlds(data_dir, file_format, episodes, steps, size):
  from fisjax.data import rlds_writer
  features = rlds_writer.sim_features(size, 8)
  write_rlds_dataset(data_dir, "fisjax_sim", (_episode_224(i, steps, size)
                                             for i in range(episodes)), features,
                     file_format=file_format)


def _write_lerobot(root, episodes, steps, size):
  sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
  import conftest  # noqa: F401  (torchvision beside the CPU torch, for lerobot)
  from lerobot.datasets.lerobot_dataset import LeRobotDataset
  features = {"observation.images.front": {"dtype": "video", "shape": (size, size, 3),
                                           "names": ["height", "width", "channels"]},
              "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
              "action": {"dtype": "float32", "shape": (7,), "names": None}}
  ds = LeRobotDataset.create("bench/sim_like", fps=10, features=features, root=root,
                             use_videos=True)
  for i in range(episodes):
    ep = _episode_224(i, steps, size)["steps"]
    for t in range(steps):
      ds.add_frame({"observation.images.front": ep["observation"]["image"][t],
                    "observation.state": ep["observation"]["state"][t],
                    "action": ep["action"][t], "task": ep["language_instruction"]})
    ds.save_episode()
  ds.finalize()


def windows_per_second(args) -> None:
  """The 224-px benchmark of the module docstring."""
  formats = ["array_record", "tfrecord", "lerobot"] if args.format == "all" else [args.format]
  root = args.data_dir or tempfile.mkdtemp(prefix="fisjax_bench_")
  for fmt in formats:
    config = fisjax.load_config("tiny")
    config.model.image_size = args.size
    config.model.system1_inputs = ("image", "state")
    config.data.prefetch = 0
    config.data.cache_episodes = args.cache_episodes
    folder = os.path.join(root, fmt)
    t0 = time.perf_counter()
    if fmt == "lerobot":
      if not os.path.exists(folder):
        _write_lerobot(folder, args.episodes, args.steps, args.size)
      entry = dict(name="sim_like", format="lerobot", root=folder, mapping="", weight=1.0,
                   image_size=None)
    else:
      if not os.path.exists(folder):
        _write_rlds(folder, fmt, args.episodes, args.steps, args.size)
      entry = dict(name="fisjax_sim", data_dir=folder, mapping="fisjax_sim", version="",
                   split="train", weight=1.0, image_size=None)
    write = time.perf_counter() - t0
    import ml_collections
    config.data.datasets = (ml_collections.ConfigDict(entry),)
    loader = make_train_loader(config, log=lambda _: None)
    total = args.episodes * args.steps
    batches = max(1, args.epochs * total // config.data.batch_size)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(batches):
      next(loader)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    loader.close()
    windows = batches * config.data.batch_size
    # Per core: windows per CPU-second of this process (all its threads), which a machine
    # shared with other work does not distort the way wall time is.
    print(f"{fmt:12}: {windows / dt:7.0f} windows/s wall, {windows / cpu:5.0f} per core "
          f"(CPU {cpu:.1f} s in {dt:.1f} s), {args.size} px, {args.episodes} episodes x "
          f"{args.steps} steps, blocks of {args.cache_episodes} episodes, {batches} batches of "
          f"{config.data.batch_size}; written in {write:.0f} s")


def decode_speed(args) -> None:
  """``--format decode``: frames/s of PyAV decoding one camera's mp4, as LeRobot writes it
  (AV1 through libsvtav1, crf 30, a keyframe every 2 frames, yuv420p; and H.264), whole
  episodes in order (the loader's access) with FFmpeg's threads on and off."""
  import av
  root = args.data_dir or tempfile.mkdtemp(prefix="fisjax_bench_")
  frames = camera_like_frames(0, 200, args.size)
  for codec, options in (("libsvtav1", {"g": "2", "crf": "30", "preset": "12"}),
                         ("h264", {"g": "2", "crf": "30"})):
    path = os.path.join(root, f"{codec}.mp4")
    with av.open(path, "w") as out:
      stream = out.add_stream(codec, 10, options=options)
      stream.pix_fmt, stream.width, stream.height = "yuv420p", args.size, args.size
      for image in frames:
        for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
          out.mux(packet)
      for packet in stream.encode():
        out.mux(packet)
    for threads in ("AUTO", "SLICE", None):
      with av.open(path) as container:
        stream = container.streams.video[0]
        if threads:
          stream.thread_type = threads
        t0 = time.perf_counter()
        n = sum(1 for frame in container.decode(stream) if frame.to_ndarray(format="rgb24")
                is not None)
        dt = time.perf_counter() - t0
      print(f"{codec:9} threads={threads!s:5}: {n / dt:6.0f} frames/s ({args.size} px, "
            f"{os.path.getsize(path) / n / 1e3:.1f} kB/frame)")


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--episodes", type=int, default=1000)
  parser.add_argument("--steps", type=int, default=8)
  parser.add_argument("--batches", type=int, default=300)
  parser.add_argument("--data-dir", default="")
  parser.add_argument("--step-ms", type=float, default=100.0,
                      help="simulated train step (the tiny config: a few steps/s)")
  parser.add_argument("--format", default="",
                      choices=["", "array_record", "tfrecord", "lerobot", "all", "decode"])
  parser.add_argument("--size", type=int, default=224)
  parser.add_argument("--epochs", type=int, default=2)
  parser.add_argument("--cache-episodes", type=int, default=20)
  args = parser.parse_args()
  if args.format == "decode":
    return decode_speed(args)
  if args.format:
    return windows_per_second(args)
  config = fisjax.load_config("tiny")
  size, num_points = config.model.image_size, config.model.pointcloud.num_points
  data_dir = args.data_dir or tempfile.mkdtemp(prefix="fisjax_bench_")
  if not os.path.exists(os.path.join(data_dir, "fisjax_sim")):
    t0 = time.perf_counter()
    write_rlds_dataset(data_dir, "fisjax_sim",
                       (sim_like_episode(i, args.steps, size, num_points)
                        for i in range(args.episodes)),
                       sim_features(size, num_points))
    print(f"write {args.episodes} episodes x {args.steps} steps: "
          f"{time.perf_counter() - t0:.1f} s")
  config.data.datasets[0].data_dir = data_dir
  print(f"batch {config.data.batch_size}, image {size}px, {num_points} points, "
        f"chunk {config.model.action_chunk}, ratio {config.model.slow_fast_ratio}")
  for augment in (False, True):
    config.data.augment = augment
    # Production speed: no prefetch thread, batches made in the caller.
    config.data.prefetch = 0
    t0 = time.perf_counter()
    loader = make_train_loader(config, log=lambda _: None)
    build = time.perf_counter() - t0
    next(loader)
    t0 = time.perf_counter()
    for _ in range(args.batches):
      next(loader)
    dt = time.perf_counter() - t0
    loader.close()
    print(f"augment={augment!s:5}: build {build:4.1f} s (stats cached after the first), "
          f"{args.batches * config.data.batch_size / dt:7.0f} samples/s "
          f"({dt / args.batches * 1e3:.2f} ms per batch)")
    # Training-like: prefetch thread, a step that releases the GIL (as a jitted step does).
    config.data.prefetch = 2
    loader = make_train_loader(config, log=lambda _: None)
    next(loader)
    waits = []
    for _ in range(args.batches // 3):
      time.sleep(args.step_ms / 1e3)
      t0 = time.perf_counter()
      next(loader)
      waits.append(time.perf_counter() - t0)
    loader.close()
    print(f"  with prefetch=2 and a {args.step_ms:.0f} ms train step: next() waits "
          f"{np.mean(waits) * 1e3:.2f} ms on average, {np.max(waits) * 1e3:.2f} ms at most")


if __name__ == "__main__":
  main()
