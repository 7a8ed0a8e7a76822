"""Saving camera images as PNGs and episodes as GIFs (host-side, NumPy + Pillow + matplotlib).

Typical use, for a task's pictures in ``docs/``::

    rgb, depth = cam.render(model, data)
    media.save_png(rgb, "docs/close_box_rgb.png", scale=4)
    media.save_depth_png(depth, "docs/close_box_depth.png", scale=4)
    media.save_png(media.rgbd_strip(rgb, depth), "docs/close_box.png", scale=4)
    media.save_gif([frame_0, frame_1, ...], "docs/close_box.gif", fps=10, scale=4)
    frames = media.expert_frames(env, jax.random.key(0))   # an expert episode, [N, H, W, 3]

and from the command line, a task's RGB | depth picture or an expert episode's GIF::

    python -m fisjax.sim.media --task close_box --out docs            # docs/close_box_front.png
    python -m fisjax.sim.media --task all --gif --out docs/tasks      # docs/tasks/<task>.gif

Images are ``uint8 [H, W, 3]`` RGB; depth maps are ``float32 [H, W]`` metres with 0 = no surface
(drawn black). ``scale`` enlarges by pixel repetition (nearest neighbour), so 64x64 renders stay
crisp. Parent folders are created.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

import numpy as np


def _rgb(image, name="rgb"):
  image = np.asarray(image)
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"{name}: expected [H, W, 3], got shape {image.shape}")
  if image.dtype != np.uint8:
    raise ValueError(f"{name}: expected uint8, got {image.dtype}")
  return image


def _scaled(image, scale):
  if int(scale) < 1:
    raise ValueError(f"scale: expected an integer >= 1, got {scale}")
  return np.repeat(np.repeat(image, int(scale), axis=0), int(scale), axis=1)


def _parent(path):
  folder = os.path.dirname(os.fspath(path))
  if folder:
    os.makedirs(folder, exist_ok=True)


def depth_to_rgb(depth, vmin: float | None = None, vmax: float | None = None,
                 cmap: str = "viridis") -> np.ndarray:
  """Colour-maps a depth map [H, W] (metres, 0 = no surface) to uint8 [H, W, 3].

  Near is dark, far is bright (``viridis``); pixels without a surface are black. ``vmin``/``vmax``
  default to the range of the valid depths (pass fixed values to compare frames of a video).
  """
  from matplotlib import colormaps  # noqa: PLC0415

  depth = np.asarray(depth, np.float32)
  if depth.ndim != 2:
    raise ValueError(f"depth: expected [H, W], got shape {depth.shape}")
  valid = np.isfinite(depth) & (depth > 0)
  if not valid.any():
    return np.zeros((*depth.shape, 3), np.uint8)
  lo = float(depth[valid].min()) if vmin is None else float(vmin)
  hi = float(depth[valid].max()) if vmax is None else float(vmax)
  norm = np.clip((depth - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
  colour = (colormaps[cmap](norm)[..., :3] * 255).round().astype(np.uint8)
  return np.where(valid[..., None], colour, 0).astype(np.uint8)


def rgbd_strip(rgb, depth, **depth_kwargs) -> np.ndarray:
  """RGB and colour-mapped depth side by side: uint8 [H, 2W, 3]."""
  rgb = _rgb(rgb)
  return np.concatenate([rgb, depth_to_rgb(depth, **depth_kwargs)], axis=1)


def save_png(rgb, path, scale: int = 1) -> None:
  """Writes a uint8 [H, W, 3] image as a PNG."""
  from PIL import Image  # noqa: PLC0415

  _parent(path)
  Image.fromarray(_scaled(_rgb(rgb), scale)).save(path)


def save_depth_png(depth, path, scale: int = 1, vmin: float | None = None,
                   vmax: float | None = None, cmap: str = "viridis") -> None:
  """Writes a depth map [H, W] (metres) as a colour-mapped PNG (see :func:`depth_to_rgb`)."""
  save_png(depth_to_rgb(depth, vmin, vmax, cmap), path, scale)


def save_gif(frames: Iterable, path, fps: float = 10.0, scale: int = 1) -> None:
  """Writes uint8 [H, W, 3] frames (a list, or an array [T, H, W, 3]) as a looping GIF."""
  from PIL import Image  # noqa: PLC0415

  frames = [_scaled(_rgb(f, "frames"), scale) for f in frames]
  if not frames:
    raise ValueError("frames: expected at least one frame, got none")
  if fps <= 0:
    raise ValueError(f"fps: expected a positive frame rate, got {fps}")
  _parent(path)
  images = [Image.fromarray(f) for f in frames]
  images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)),
                 loop=0)


def keyframe_snapshots(env, state, action, num_frames: int):
  """``num_frames`` ``mjx.Data`` snapshots (stacked) along the motion that
  ``env.step(state, action)`` makes in keyframe mode with ``control="ee"``: the same controller
  call as the env's, on the same sanitised action; the last one is the step's end state."""
  from fisjax.sim.controller import euler_to_mat  # noqa: PLC0415

  action, _, _ = env._sanitise(state.data, action)
  pos, rot = env.controller.ee_pose(state.data)
  _, snapshots = env.controller.move_to_pose_frames(
      env.model_for(state.info), state.data, pos + action[:3], euler_to_mat(action[3:6]) @ rot,
      action[-1], num_frames)
  return snapshots


def expert_frames(env, rng, frames_per_keyframe: int = 4, hold_last: int = 4,
                  max_keyframes: int | None = None) -> np.ndarray:
  """Front-camera frames of the scripted expert's episode from ``env.reset(rng)``.

  Args:
    env: a keyframe-mode, ``control="ee"`` :class:`fisjax.sim.Env` with a camera (its first
      camera and ``image_size`` are the frames').
    rng: the reset key.
    frames_per_keyframe: frames rendered along each keyframe's motion (evenly spaced control
      steps; the last is the keyframe's end state).
    hold_last: extra copies of the final frame (a pause before the GIF loops).
    max_keyframes: stop after this many keyframes (default: the episode's end, success or
      horizon).

  Returns:
    uint8 [1 + K * frames_per_keyframe + hold_last, H, W, 3] for an episode of K keyframes.
  """
  import jax  # noqa: PLC0415
  from mujoco import mjx  # noqa: PLC0415

  if env.mode != "keyframe" or env.control != "ee" or not env.cameras:
    raise ValueError(f"env: expected a keyframe-mode, control='ee' env with a camera, got "
                     f"mode={env.mode!r}, control={env.control!r}, cameras={env.camera_names}")
  camera = env.cameras[0]

  def render(model, data, info):
    return camera.render(model, mjx.kinematics(model, data), geom_rgba=info.get("geom_rgba"),
                         light_dir=info.get("light_dir"))[0]

  def keyframe(state):
    action, _ = env.expert(state)
    snapshots = keyframe_snapshots(env, state, action, frames_per_keyframe)
    model = env.model_for(state.info)
    return env.step(state, action), jax.vmap(lambda d: render(model, d, state.info))(snapshots)

  state = jax.jit(env.reset)(rng)
  frames = [np.asarray(state.obs["image"])[None]]
  step = jax.jit(keyframe)
  for _ in range(env.horizon if max_keyframes is None else min(max_keyframes, env.horizon)):
    if float(state.done) > 0:
      break
    state, images = step(state)
    frames.append(np.asarray(images))
  frames.append(np.repeat(frames[-1][-1:], hold_last, axis=0))
  return np.concatenate(frames)


def main(argv=None):
  """``python -m fisjax.sim.media --task close_box --out docs``: a task's front RGB | depth PNG;
  with ``--gif``, a GIF of its scripted expert's episode (``<out>/<task>.gif``)."""
  import argparse  # noqa: PLC0415

  parser = argparse.ArgumentParser(description=main.__doc__)
  parser.add_argument("--task", required=True,
                      help="a name of fisjax.sim.TASKS, or 'all' (the implemented tasks)")
  parser.add_argument("--out", default=None,
                      help="folder for <task>_<camera>.png (default docs) or <task>.gif "
                           "(default docs/tasks)")
  parser.add_argument("--gif", action="store_true", help="an expert episode's GIF instead")
  parser.add_argument("--size", type=int, default=None,
                      help="image side, pixels (default 64 for the PNG, 112 for the GIF)")
  parser.add_argument("--scale", type=int, default=None,
                      help="pixel repetition (default 4 for the PNG, 1 for the GIF)")
  parser.add_argument("--frames-per-keyframe", type=int, default=4, help="GIF frames per keyframe")
  parser.add_argument("--fps", type=float, default=8.0, help="GIF frame rate")
  parser.add_argument("--camera", default="front")
  parser.add_argument("--seed", type=int, default=0, help="reset rng seed")
  args = parser.parse_args(argv)

  import jax  # noqa: PLC0415

  import fisjax  # noqa: F401, PLC0415
  from fisjax import sim  # noqa: PLC0415
  from fisjax.sim import tasks  # noqa: PLC0415

  names = tasks.implemented() if args.task == "all" else (args.task,)
  for name in names:
    if args.gif:
      env = sim.make(name, image_size=args.size or 112, cameras=(args.camera,))
      frames = expert_frames(env, jax.random.key(args.seed), args.frames_per_keyframe)
      path = os.path.join(args.out or os.path.join("docs", "tasks"), f"{name}.gif")
      save_gif(frames, path, fps=args.fps, scale=args.scale or 1)
      print(f"{path}: {len(frames)} frames, {os.path.getsize(path) / 1e3:.0f} kB")
      continue
    env = sim.make(name, image_size=args.size or 64, cameras=(args.camera,))
    state = jax.jit(env.reset)(jax.random.key(args.seed))
    path = os.path.join(args.out or "docs", f"{name}_{args.camera}.png")
    save_png(rgbd_strip(np.asarray(state.obs["image"]), np.asarray(state.obs["depth"])), path,
             scale=args.scale or 4)
    print(path)


if __name__ == "__main__":
  main()
