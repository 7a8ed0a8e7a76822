"""Does stacking repeated weights into one buffer cost kernel time? (issue 31, host dispatch)

A jitted call costs the host ~1 µs per array argument, so passing fewer, stacked buffers would
cut System 1's ~900 leaves to ~40. That only pays if reading a weight back out of the stack is
free. Side by side, a chain of ``n`` [d, d] matmuls at batch 1 (a decoder's weights, bandwidth
bound) with its weights as:

- ``separate``: ``n`` arguments, the layout fisjax uses;
- ``static slices``: one [n, d, d] argument, ``W[i]`` per layer;
- ``dynamic index``: one argument, ``lax.dynamic_index_in_dim`` per layer;
- ``runtime offsets``: one argument, ``lax.dynamic_index_in_dim`` at ``n`` int32 scalars
  passed as arguments (placed once), so the compiler sees the same slice-and-matmul per layer;
- ``scan``: one argument, ``lax.scan`` over it (the layout of a scanned decoder).

Each case's compile time and XLA's temp memory are reported beside its call: on a GPU the
stacked fis7b runner compiled 3.4x longer than the plain one (a static offset per layer may make
every layer's kernel unique), and with offsets its refresh held 7.8 GiB of temp, as if the
sliced weights were copied out, not read in place (docs/benchmarks.md). A temp of about ``n``
weights' bytes says the case copies.

    python benchmarks/stacked_weights.py [--n 8] [--d 1024] [--dtype bfloat16] [--iters 200] \
        [--json FILE]

Results in docs/benchmarks.md ("Dispatch").
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np


def chain(weights, x):
  for w in weights:
    x = jnp.tanh(x @ w)
  return x


def main(argv=None) -> dict:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--n", type=int, default=8, help="layers")
  p.add_argument("--d", type=int, default=1024, help="width")
  p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                 help="weights and activations (fis7b serves bf16 params)")
  p.add_argument("--iters", type=int, default=200)
  p.add_argument("--json", default="")
  args = p.parse_args(argv)
  n, d, dtype = args.n, args.d, jnp.dtype(args.dtype)
  # Full f32 matmuls: a GPU's default TF32 rounds differently per layout (the check's 1e-4 fails).
  jax.config.update("jax_default_matmul_precision", "highest")
  rng = np.random.default_rng(0)
  separate = tuple(jnp.asarray(rng.normal(size=(d, d)) / np.sqrt(d), dtype) for _ in range(n))
  stacked = jnp.stack(separate)
  offsets = tuple(jnp.asarray(i, jnp.int32) for i in range(n))
  x = jnp.ones((1, d), dtype)
  weight_mib = n * d * d * dtype.itemsize / 2**20

  def scan(w, x):
    return jax.lax.scan(lambda h, wi: (jnp.tanh(h @ wi), None), x, w)[0]

  cases = {
      "separate": (jax.jit(chain), separate),
      "static slices": (jax.jit(lambda w, x: chain([w[i] for i in range(n)], x)), stacked),
      "dynamic index": (jax.jit(lambda w, x: chain(
          [jax.lax.dynamic_index_in_dim(w, i, keepdims=False) for i in range(n)], x)), stacked),
      "runtime offsets": (jax.jit(lambda w, x: chain(
          [jax.lax.dynamic_index_in_dim(w[0], i, keepdims=False) for i in w[1]], x)),
          (stacked, offsets)),
      "scan": (jax.jit(scan), stacked),
  }
  compile_s, temp_mib = {}, {}
  for name, (fn, w) in cases.items():
    t0 = time.perf_counter()
    compiled = fn.lower(w, x).compile()
    compile_s[name] = round(time.perf_counter() - t0, 3)
    memory = compiled.memory_analysis()
    temp_mib[name] = None if memory is None else round(memory.temp_size_in_bytes / 2**20, 2)
  reference = np.asarray(cases["separate"][0](separate, x), np.float32)
  times = {name: [] for name in cases}
  tol = {"rtol": 1e-4, "atol": 1e-5} if dtype == jnp.float32 else {"rtol": 0.05, "atol": 0.02}
  for name, (fn, w) in cases.items():
    np.testing.assert_allclose(np.asarray(fn(w, x), np.float32), reference, err_msg=name, **tol)
  for _ in range(args.iters):  # in turn, so that the shared machine's load falls on all alike
    for name, (fn, w) in cases.items():
      t0 = time.perf_counter()
      jax.block_until_ready(fn(w, x))
      times[name].append(time.perf_counter() - t0)
  rows = {name: float(np.median(t) * 1e3) for name, t in times.items()}
  base = rows["separate"]
  print(f"{n} matmuls [1, {d}] x [{d}, {d}] {dtype.name} ({weight_mib:.0f} MiB of weights), "
        f"{jax.devices()[0].platform}, jax {jax.__version__}, median of {args.iters}")
  for name, ms in rows.items():
    print(f"  {name:<15s} {ms:8.3f} ms  {ms / base:5.2f}x separate   compile "
          f"{compile_s[name]:6.2f} s   temp {temp_mib[name]} MiB")
  result = {"machine": f"{platform.node()} {platform.machine()}, {jax.devices()[0].platform}",
            "jax": jax.__version__, "n": n, "d": d, "dtype": dtype.name,
            "weight_mib": weight_mib, "median_ms": rows, "compile_s": compile_s,
            "temp_mib": temp_mib}
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
  return result


if __name__ == "__main__":
  main()
