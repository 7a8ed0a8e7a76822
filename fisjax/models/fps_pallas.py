"""Farthest point sampling as one Pallas kernel: one program per cloud, the whole loop inside it.

XLA runs :func:`fisjax.models.pointcloud.farthest_point_sample` as a while loop of ``M - 1``
iterations of a few small kernels each; at batch 1 on the GPU that is launch overhead, not
arithmetic. Here each cloud's loop runs inside one program (Triton on the GPU), the running
distances in registers: on an H200 this took 2.5 ms off a 12.7 ms 7B System 1 call, whose
tokenizer runs 255 + 127 + 63 FPS iterations (docs/benchmarks.md).

Chosen by ``config.model.pointcloud.fps`` ("pallas", or "auto" on the GPU) through
``pointcloud.farthest_point_sample(..., impl=...)``, which imports this module only then, so
that ``import fisjax`` does not import ``jax.experimental.pallas``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl


def farthest_point_sample(points: jax.Array, num_samples: int, valid: jax.Array | None = None,
                          start: int = 0, interpret: bool = False) -> jax.Array:
  """The same indices as :func:`fisjax.models.pointcloud.farthest_point_sample`, in one kernel.

  Same contract, distances in float32 by the same formula: the first sample is ``start`` (the
  first valid point if ``start`` is invalid), each next one the point with the largest squared
  distance to the samples so far, lowest index on ties. Invalid points are never chosen while
  the cloud has a valid point; a cloud with fewer valid points than ``num_samples`` repeats its
  lowest-index valid point once all are taken, and a cloud with no valid point gives index 0
  everywhere.

  Args:
    points: ``[B, N, 3]`` (cast to float32), metres.
    num_samples: M, static.
    valid: optional ``[B, N]`` bool.
    start: index of the first sample, static.
    interpret: run the kernel in Pallas' interpreter (any backend; slow, for tests on the CPU).

  Returns:
    int32 ``[B, M]`` indices into axis 1 of ``points``.
  """
  b, n, _ = points.shape
  if valid is None:
    valid = jnp.ones((b, n), bool)
  # The indices are piecewise constant in the points: stop the gradient here rather than have
  # autodiff trace into the kernel (pallas_call would differentiate its body).
  points = jax.lax.stop_gradient(points.astype(jnp.float32))
  # Triton blocks are powers of 2: pad points (as invalid, so never chosen) and samples.
  n_pad = max(16, 1 << (n - 1).bit_length())
  m_pad = max(16, 1 << (num_samples - 1).bit_length())
  xyz = jnp.moveaxis(jnp.pad(points, ((0, 0), (0, n_pad - n), (0, 1))), 2, 1)  # [B, 4, Np]
  val = jnp.pad(valid, ((0, 0), (0, n_pad - n))).astype(jnp.int32)
  # pointcloud.first_sample, written out (pointcloud imports this module; tests/test_pointcloud.py
  # checks both against one reference): start if valid, else the first valid point.
  first = jnp.where(valid[:, start], start, jnp.argmax(valid, axis=1)).astype(jnp.int32)

  def kernel(xyz_ref, val_ref, first_ref, out_ref):
    x = xyz_ref[0, 0, :]
    y = xyz_ref[0, 1, :]
    z = xyz_ref[0, 2, :]
    v = val_ref[0, :] > 0
    lanes = jax.lax.broadcasted_iota(jnp.int32, (n_pad,), 0)
    slots = jax.lax.broadcasted_iota(jnp.int32, (m_pad,), 0)
    f = first_ref[0]
    # As the XLA version: -1 keeps invalid points below every valid one.
    dist = jnp.where(v, jnp.inf, -1.0).astype(jnp.float32)
    out = jnp.where(slots == 0, f, 0)

    def body(i, carry):
      dist, out, last = carry
      # The last sample's xyz by a masked sum (exact: one non-zero term), not a dynamic index.
      sel = lanes == last
      lx = jnp.sum(jnp.where(sel, x, 0.0))
      ly = jnp.sum(jnp.where(sel, y, 0.0))
      lz = jnp.sum(jnp.where(sel, z, 0.0))
      d = (x - lx) ** 2 + (y - ly) ** 2 + (z - lz) ** 2
      dist = jnp.where(v, jnp.minimum(dist, d), dist)
      best = jnp.max(dist)
      nxt = jnp.min(jnp.where(dist == best, lanes, n_pad))  # argmax, lowest index on ties
      out = jnp.where(slots == i, nxt, out)
      return dist, out, nxt

    _, out, _ = jax.lax.fori_loop(1, num_samples, body, (dist, out, f))
    out_ref[0, :] = out

  out = pl.pallas_call(
      kernel, grid=(b,),
      in_specs=[pl.BlockSpec((1, 4, n_pad), lambda i: (i, 0, 0)),
                pl.BlockSpec((1, n_pad), lambda i: (i, 0)),
                pl.BlockSpec((1,), lambda i: (i,))],
      out_specs=pl.BlockSpec((1, m_pad), lambda i: (i, 0)),
      out_shape=jax.ShapeDtypeStruct((b, m_pad), jnp.int32), interpret=interpret)(xyz, val, first)
  return out[:, :num_samples]
