"""Saving camera images as PNGs and episodes as GIFs (host-side, NumPy + Pillow + matplotlib).

Typical use, for a task's pictures in ``docs/``::

    rgb, depth = cam.render(model, data)
    media.save_png(rgb, "docs/close_box_rgb.png", scale=4)
    media.save_depth_png(depth, "docs/close_box_depth.png", scale=4)
    media.save_png(media.rgbd_strip(rgb, depth), "docs/close_box.png", scale=4)
    media.save_gif([frame_0, frame_1, ...], "docs/close_box.gif", fps=10, scale=4)

Images are ``uint8 [H, W, 3]`` RGB; depth maps are ``float32 [H, W]`` metres with 0 = no surface
(drawn black). ``scale`` enlarges by pixel repetition (nearest neighbour), so 64x64 renders stay
crisp. Parent folders are created.
"""

from __future__ import annotations

import os
from typing import Iterable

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
  from matplotlib import colormaps  # pylint: disable=import-outside-toplevel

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
  from PIL import Image  # pylint: disable=import-outside-toplevel

  _parent(path)
  Image.fromarray(_scaled(_rgb(rgb), scale)).save(path)


def save_depth_png(depth, path, scale: int = 1, vmin: float | None = None,
                   vmax: float | None = None, cmap: str = "viridis") -> None:
  """Writes a depth map [H, W] (metres) as a colour-mapped PNG (see :func:`depth_to_rgb`)."""
  save_png(depth_to_rgb(depth, vmin, vmax, cmap), path, scale)


def save_gif(frames: Iterable, path, fps: float = 10.0, scale: int = 1) -> None:
  """Writes uint8 [H, W, 3] frames (a list, or an array [T, H, W, 3]) as a looping GIF."""
  from PIL import Image  # pylint: disable=import-outside-toplevel

  frames = [_scaled(_rgb(f, "frames"), scale) for f in frames]
  if not frames:
    raise ValueError("frames: expected at least one frame, got none")
  if fps <= 0:
    raise ValueError(f"fps: expected a positive frame rate, got {fps}")
  _parent(path)
  images = [Image.fromarray(f) for f in frames]
  images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)),
                 loop=0)
