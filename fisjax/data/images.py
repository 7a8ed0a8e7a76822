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

from collections.abc import Mapping

import numpy as np
from PIL import Image

_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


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
  """Applies :func:`sample_augmentation`'s draw to ``images`` [B, V, H, W, 3] uint8.

  Shift: ``out[y, x] = in[clip(y + dy), clip(x + dx)]``. Colour, per image, in this order:
  brightness ``x *= b``; contrast ``x = (x - m) c + m`` with ``m`` the mean grey level;
  saturation ``x = (x - g) s + g`` with ``g`` the pixel's grey level (ITU-R 601 luma). All
  three are affine in ``x`` and its grey level, so they are applied as one
  ``A x + B grey(x) + C``; the result is rounded half up and clipped to [0, 255].
  """
  b, v, h, w, _ = images.shape
  dy, dx = np.asarray(aug["dy"]), np.asarray(aug["dx"])
  pad = int(max(np.abs(dy).max(initial=0), np.abs(dx).max(initial=0)))
  if pad:
    padded = np.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    shifted = np.empty_like(images)
    for i in range(b):  # B x V slices: far cheaper than one fancy-indexed gather
      for c in range(v):
        y0, x0 = pad + dy[i, c], pad + dx[i, c]
        shifted[i, c] = padded[i, c, y0:y0 + h, x0:x0 + w]
    images = shifted
  x = images.astype(np.float32)
  grey = x @ _LUMA  # [B, V, H, W]
  mean = grey.mean(axis=(-1, -2))  # [B, V]
  bright = np.asarray(aug["brightness"], np.float32)
  contrast = np.asarray(aug["contrast"], np.float32)
  saturation = np.asarray(aug["saturation"], np.float32)
  scale = (saturation * contrast * bright)[..., None, None, None]
  grey_weight = ((1 - saturation) * contrast * bright)[..., None, None]
  offset = ((1 - contrast) * bright * mean)[..., None, None]
  x *= scale
  x += (grey * grey_weight + offset)[..., None]
  np.clip(x, 0, 255, out=x)
  x += 0.5
  return x.astype(np.uint8)
