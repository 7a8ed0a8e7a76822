"""Bicubic resizing of a ViT's learned position embedding, as timm and Hugging Face do it.

A checkpoint trained at one image size can run at another by resampling its patch position
embeddings on their 2-D grid (prefix rows, such as DINOv2's class position, are kept). The
reference implementations resample in one of two ways, so each converter uses its source's:

- ``"antialias"``: ``F.interpolate(mode="bicubic", antialias=True)``, which timm's
  ``resample_abs_pos_embed`` (all timm ViTs) and HF's ``Dinov2WithRegistersModel`` use.
  PyTorch's antialiased path is PIL's: the cubic kernel with ``a = -0.5``, widened by the
  scale when downsampling, truncated at the borders and renormalised.
- ``"plain"``: ``F.interpolate(mode="bicubic", align_corners=False)``, which HF's
  ``SiglipVisionModel`` and ``Dinov2Model`` use: the cubic kernel with ``a = -0.75``, four
  taps, border pixels repeated.

Both are separable, so the resize is ``R_h @ grid @ R_w^T`` per channel with an ``[out, in]``
weight matrix per axis, computed here in float64.
"""

from __future__ import annotations

import math

import numpy as np

METHODS = ("antialias", "plain")


def _cubic(x: np.ndarray, a: float) -> np.ndarray:
  x = np.abs(x)
  near = ((a + 2) * x - (a + 3)) * x * x + 1
  far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
  return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


def bicubic_matrix(n_in: int, n_out: int, method: str) -> np.ndarray:
  """``[n_out, n_in]`` float64 weights of 1-D bicubic resampling (see the module docstring)."""
  if method not in METHODS:
    raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
  scale = n_in / n_out
  w = np.zeros((n_out, n_in))
  if method == "plain":
    for i in range(n_out):
      src = (i + 0.5) * scale - 0.5
      i0 = math.floor(src)
      t = src - i0
      for tap in range(-1, 3):
        j = min(max(i0 + tap, 0), n_in - 1)
        w[i, j] += _cubic(np.asarray(tap - t), -0.75)
    return w
  support = 2.0 * max(scale, 1.0)
  inv = 1.0 / max(scale, 1.0)
  for i in range(n_out):
    centre = scale * (i + 0.5)
    lo = max(int(centre - support + 0.5), 0)
    hi = min(int(centre + support + 0.5), n_in)
    j = np.arange(lo, hi)
    taps = _cubic((j - centre + 0.5) * inv, -0.5)
    w[i, lo:hi] = taps / taps.sum()
  return w


def resize_pos_embed(pos: np.ndarray, num_prefix: int, new_grid: int, method: str) -> np.ndarray:
  """Resamples the patch rows of a position embedding to a ``new_grid x new_grid`` grid.

  Args:
    pos: ``[1, num_prefix + g * g, W]`` (any float dtype); rows after the prefix are a row-major
      ``g x g`` grid.
    num_prefix: leading rows that are not on the grid (kept as they are).
    new_grid: the new side length (``image_size // patch_size`` of the config).
    method: ``"antialias"`` or ``"plain"`` (the module docstring).

  Returns:
    ``[1, num_prefix + new_grid**2, W]`` in the dtype of ``pos`` (computed in float64).
  """
  if pos.ndim != 3 or pos.shape[0] != 1:
    raise ValueError(f"pos: expected [1, T, W], got {list(pos.shape)}")
  n = pos.shape[1] - num_prefix
  g = math.isqrt(n)
  if g * g != n:
    raise ValueError(f"pos: {n} rows after {num_prefix} prefix rows are not a square grid")
  if g == new_grid:
    return pos
  grid = np.asarray(pos[0, num_prefix:], np.float64).reshape(g, g, -1)
  r = bicubic_matrix(g, new_grid, method)
  out = np.einsum("ih,hwc,jw->ijc", r, grid, r).reshape(1, new_grid * new_grid, -1)
  out = np.concatenate([np.asarray(pos[:, :num_prefix], np.float64), out], axis=1)
  return out.astype(pos.dtype)
