"""Peak host memory of a 7B-sized checkpoint conversion (tensor-by-tensor streaming).

Writes a LLaMA-2-7B-shaped checkpoint (width 4096, MLP 11008, vocabulary 32000, 32 heads) with
fewer blocks, sharded as Hugging Face shards it, then runs the real command
(``python -m fisjax.weights.convert``, in-process through ``convert.main``) in a FRESH process
that samples its own resident set size (psutil, every 10 ms) and reads ``ru_maxrss`` at the end.
The checkpoint is generated in another process, so its generation does not count.

The fisjax config is ``configs/fis7b.py`` with ``llm.depth`` set to the checkpoint's and small
vision towers (they are left at init here; their size is not the point), so everything the
command does is measured: the target tree, the init of the left-at-init leaves, the streamed
conversion, the orbax write.

    PYTHONPATH=$PWD python benchmarks/convert_memory.py --layers 3 --dtype bfloat16 \\
        --workdir /tmp/fisjax_convert_bench
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

WIDTH, MLP, VOCAB, HEADS = 4096, 11008, 32000, 32
SMALL_VISION = {f"model.vision.{t}.{k}": v for t in ("siglip", "dino")
                for k, v in (("width", 96), ("depth", 2), ("heads", 4), ("mlp_dim", 384))}


def generate(directory: str, layers: int, dtype: str, shard_bytes: int) -> int:
  """Writes the checkpoint shard by shard (one shard's tensors in memory at a time)."""
  import ml_dtypes
  import numpy as np
  from safetensors.numpy import save_file

  np_dtype = {"bfloat16": ml_dtypes.bfloat16, "float32": np.float32}[dtype]
  shapes = {"model.embed_tokens.weight": (VOCAB, WIDTH)}
  for i in range(layers):
    b = f"model.layers.{i}"
    shapes |= {f"{b}.input_layernorm.weight": (WIDTH,),
               f"{b}.post_attention_layernorm.weight": (WIDTH,),
               **{f"{b}.self_attn.{p}_proj.weight": (WIDTH, WIDTH) for p in "qkvo"},
               f"{b}.mlp.gate_proj.weight": (MLP, WIDTH), f"{b}.mlp.up_proj.weight": (MLP, WIDTH),
               f"{b}.mlp.down_proj.weight": (WIDTH, MLP)}
  shapes |= {"model.norm.weight": (WIDTH,), "lm_head.weight": (VOCAB, WIDTH)}
  itemsize = np.dtype(np_dtype).itemsize
  groups, current, size = [], [], 0
  for k, s in shapes.items():
    n = int(np.prod(s)) * itemsize
    if current and size + n > shard_bytes:
      groups.append(current)
      current, size = [], 0
    current.append(k)
    size += n
  groups.append(current)
  os.makedirs(directory, exist_ok=True)
  rng = np.random.default_rng(0)
  weight_map, total = {}, 0
  for j, keys in enumerate(groups):
    name = f"model-{j + 1:05d}-of-{len(groups):05d}.safetensors"
    tensors = {k: (rng.standard_normal(shapes[k], np.float32) * 0.02).astype(np_dtype)
               for k in keys}
    save_file(tensors, os.path.join(directory, name), metadata={"format": "pt"})
    total += sum(t.nbytes for t in tensors.values())
    weight_map |= {k: name for k in keys}
    del tensors
  with open(os.path.join(directory, "model.safetensors.index.json"), "w") as f:
    json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f)
  with open(os.path.join(directory, "config.json"), "w") as f:
    json.dump({"model_type": "llama", "hidden_size": WIDTH, "intermediate_size": MLP,
               "num_hidden_layers": layers, "num_attention_heads": HEADS,
               "num_key_value_heads": HEADS, "vocab_size": VOCAB, "rms_norm_eps": 1e-5,
               "rope_theta": 10000.0, "tie_word_embeddings": False}, f)
  return total


def measure(src: str, out: str, layers: int, dtype: str) -> dict:
  """Runs the convert command here (call in a fresh process) and returns memory figures."""
  import resource
  import threading

  import psutil

  proc = psutil.Process()
  peak = {"rss": 0}
  done = threading.Event()

  def sample():
    while not done.is_set():
      peak["rss"] = max(peak["rss"], proc.memory_info().rss)
      time.sleep(0.01)

  import jax  # noqa: F401

  from fisjax.weights import convert

  baseline = proc.memory_info().rss  # after importing jax and fisjax
  thread = threading.Thread(target=sample, daemon=True)
  thread.start()
  t0 = time.perf_counter()
  overrides = {"model.llm.depth": layers, **SMALL_VISION}
  fis7b = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs", "fis7b.py")
  argv = ["--config", fis7b, "--from", src, "--out", out, "--dtype", dtype]
  for k, v in overrides.items():
    argv += ["--set", f"{k}={v}"]
  rc = convert.main(argv)
  seconds = time.perf_counter() - t0
  done.set()
  thread.join()
  return {"rc": rc, "seconds": seconds, "baseline_rss": baseline, "peak_rss_sampled": peak["rss"],
          "ru_maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--layers", type=int, default=3, help="LLM blocks (> s1_blocks = 2)")
  parser.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"),
                      help="dtype of the generated checkpoint and of the conversion")
  parser.add_argument("--shard-mb", type=int, default=500)
  parser.add_argument("--workdir", default="/tmp/fisjax_convert_bench")
  parser.add_argument("--keep", action="store_true", help="keep the generated files")
  parser.add_argument("--_measure", nargs=2, metavar=("SRC", "OUT"), help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args._measure:
    print("RESULT " + json.dumps(measure(*args._measure, args.layers, args.dtype)))
    return
  src, out = os.path.join(args.workdir, "ckpt"), os.path.join(args.workdir, "out")
  shutil.rmtree(args.workdir, ignore_errors=True)
  gen = subprocess.run([sys.executable, "-c", (
      f"import sys; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); "
      "import convert_memory as c; "
      f"print(c.generate({src!r}, {args.layers}, {args.dtype!r}, {args.shard_mb} << 20))")],
      check=True, capture_output=True, text=True)
  total = int(gen.stdout.strip().splitlines()[-1])
  on_disk = sum(os.path.getsize(os.path.join(src, f)) for f in os.listdir(src))
  run = subprocess.run([sys.executable, __file__, "--layers", str(args.layers), "--dtype",
                        args.dtype, "--_measure", src, out], capture_output=True, text=True)
  if run.returncode != 0:
    sys.exit(run.stdout[-3000:] + run.stderr[-3000:])
  line = next(ln for ln in run.stdout.splitlines() if ln.startswith("RESULT "))
  r = json.loads(line[len("RESULT "):])
  gib = 1 << 30
  shards = len([f for f in os.listdir(src) if f.endswith(".safetensors")])
  print(f"checkpoint: LLaMA-2-7B-shaped, {args.layers} blocks, {args.dtype}, {shards} shards, "
        f"{total / gib:.2f} GiB of tensors ({on_disk / gib:.2f} GiB on disk)")
  print(f"convert ({args.dtype} out): {r['seconds']:.1f} s, rc {r['rc']}")
  print(f"  RSS after importing jax + fisjax: {r['baseline_rss'] / gib:.2f} GiB")
  print(f"  peak RSS (psutil, 10 ms samples): {r['peak_rss_sampled'] / gib:.2f} GiB = "
        f"{r['peak_rss_sampled'] / total:.2f} x checkpoint")
  print(f"  ru_maxrss: {r['ru_maxrss'] / gib:.2f} GiB = {r['ru_maxrss'] / total:.2f} x checkpoint")
  print(f"  bound 2 x checkpoint = {2 * total / gib:.2f} GiB: "
        f"{'OK' if r['ru_maxrss'] < 2 * total else 'EXCEEDED'}")
  if not args.keep:
    shutil.rmtree(args.workdir, ignore_errors=True)


if __name__ == "__main__":
  main()
