"""Image resizing and training augmentation, in NumPy (uint8 RGB in, uint8 RGB out).

Resizing happens once per decoded step (``resize``), to the model's square
``config.model.image_size``; a non-square source is squashed, not cropped (as OpenVLA and Octo
do), so that the whole scene stays in view.

Augmentation (``augment``, per training sample, ``config.data.augment``):
- a random shift of up to ``shift`` pixels in each direction (edge-padded, then cropped back
  to size: DrQ's augmentation, cheap and label-preserving for a fixed camera);
- colour jitter: brightness, contrast and saturation factors uniform in ``[1-x, 1+x]``.
One draw per (sample, camera) is applied to both the System 2 and the System 1 image of that
sample, so the stale and the fresh view of a camera stay consistent.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
from PIL import Image


def resize(images: np.ndarray, size: int) -> np.ndarray:
  """[..., h, w, 3] uint8 -> [..., size, size, 3] uint8 (bilinear, antialiased; no-op if equal)."""
  if images.shape[-3:-1] == (size, size):
    return images
  flat = images.reshape(-1, *images.shape[-3:])
  out = np.stack([np.asarray(Image.fromarray(im).resize((size, size), Image.BILINEAR,
                                                        reducing_gap=None))
                  for im in flat])
  return out.reshape(*images.shape[:-3], size, size, images.shape[-1])


def sample_augmentation(rng: np.random.Generator, batch: int, views: int,
                        params: Mapping[str, float]) -> dict[str, np.ndarray]:
  """Draws the augmentation of ``batch`` x ``views`` images.

  Args:
    params: ``shift`` (pixels), ``brightness``, ``contrast``, ``saturation`` (jitter widths).

  Returns:
    ``dy``, ``dx`` [B, V] int shifts in ``[-shift, shift]`` and ``brightness``, ``contrast``,
    ``saturation`` [B, V] float32 factors.
  """
  shift = int(params["shift"])
  out = {"dy": rng.integers(-shift, shift + 1, size=(batch, views)),
         "dx": rng.integers(-shift, shift + 1, size=(batch, views))}
  for key in ("brightness", "contrast", "saturation"):
    width = float(params[key])
    out[key] = rng.uniform(1 - width, 1 + width, size=(batch, views)).astype(np.float32)
  return out


def augment(images: np.ndarray, aug: Mapping[str, np.ndarray]) -> np.ndarray:
  """Applies :func:`sample_augmentation`'s draw to ``images`` [B, V, H, W, 3] uint8."""
  b, v, h, w, _ = images.shape
  pad = int(max(np.abs(aug["dy"]).max(initial=0), np.abs(aug["dx"]).max(initial=0)))
  if pad:
    padded = np.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    rows = (np.arange(h)[None, None, :] + pad + aug["dy"][..., None])  # [B, V, H]
    cols = (np.arange(w)[None, None, :] + pad + aug["dx"][..., None])  # [B, V, W]
    bi = np.arange(b)[:, None, None, None]
    vi = np.arange(v)[None, :, None, None]
    images = padded[bi, vi, rows[..., :, None], cols[..., None, :]]
  x = images.astype(np.float32)
  x = x * aug["brightness"][..., None, None, None]
  gray = x @ np.array([0.299, 0.587, 0.114], np.float32)  # [B, V, H, W]
  mean = gray.mean(axis=(-1, -2), keepdims=True)[..., None]
  x = (x - mean) * aug["contrast"][..., None, None, None] + mean
  gray = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
  x = (x - gray) * aug["saturation"][..., None, None, None] + gray
  return np.clip(np.rint(x), 0, 255).astype(np.uint8)
