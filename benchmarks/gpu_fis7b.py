"""FiS-VLA 7B on one GPU: control frequency of fisjax beside a PyTorch reference, and the train
step.

    python benchmarks/gpu_fis7b.py                 # on an H100: everything, table last
    python benchmarks/gpu_fis7b.py --tiny          # on the CPU: tiny shapes, checks the script

One run measures, on the same device:

1. fisjax inference (``configs/fis7b.py``, random bf16 weights made on the device, batch 1):
   System 2 refresh (``sampling.system2_fn``: vision towers + the LLM blocks before System 1's
   over ``[vision tokens | prompt]``), System 1 call (``sampling.system1_fn``: fresh vision of
   the newest image with the point tokens packed beside it in the towers, the prefix through the
   last ``s1_blocks`` blocks into a KV cache, then 4 DDIM steps on the ``1 + H`` changing
   tokens), a refreshing step (``sampling.refresh_fn``: both on one obs, vision once), their
   pieces, and the control loop as a robot runs it (a refreshing step every ``slow_fast_ratio``
   steps, System 1 alone at the others, each step waiting for its actions; also with System 2
   and System 1 as separate calls), for action chunks 1 and 8. ``--variants`` adds runs with
   other options (cuDNN attention, the Pallas FPS, points in their own tower pass), each against
   the first in the same process; ``--profile`` adds where the time goes.
2. The reference built as the official code builds it (CloudEngineHub/Fast-in-Slow,
   ``FiSvla.predict_action`` / ``PrismaticVLM``): PyTorch eager, bf16, timm
   ``vit_large_patch14_reg4_dinov2`` and ``vit_so400m_patch14_siglip_224`` (features of the
   second-to-last block, as Prismatic's ``get_intermediate_layers``), Prismatic's fused-GELU
   projector, transformers ``LlamaDecoderLayer`` x 32 (System 2 runs blocks 0..29 and hands the
   hidden states entering block 30 to System 1; System 1 runs blocks 30, 31 over
   ``[latent | image | points | state]`` once into a KV cache, then 4 DDIM steps on the
   ``1 + H`` new tokens). Point tokens enter the towers as random tokens: the reference leaves
   out the point tokenizer (FPS / kNN / MLP), which fisjax's System 1 call does include, so the
   ratio is if anything in the reference's favour.
3. The fisjax train step (``fisjax/training/train_step.py``: forward + backward of
   ``L_fast + L_slow``, clipping, AdamW; float32 master weights, bf16 compute) for fis7b with
   ``--train-depth`` LLM blocks (the whole 32 do not fit one GPU with AdamW state), at the largest
   batch of ``--train-batches`` that fits: tokens/s, model FLOPs utilisation, peak memory.

Timing: every call is followed by ``block_until_ready`` (``torch.cuda.synchronize`` for the
reference) and timed with the host clock; medians over ``--iters`` calls after ``--warmup``
calls. jitted functions are checked not to recompile while timed. Random inputs (never zeros).

MFU: model FLOPs / step time / peak. Forward FLOPs = sum over every matrix product of 2 x (its
weight's size) x (tokens through it) + attention 4 x T_q x T_k x width per block (QK^T and PV;
causal attention counted in full, as XLA computes it); embeddings, norms, activations, LoRA's
adapters and the point tokenizer are left out. Model FLOPs count what the training needs
(:func:`train_model_flops`): a weight product's backward is 1 x its forward for the activations'
gradient (where a trained part lies below it) plus 1 x for the weight's own (where it trains);
attention's is 2 x. Full fine-tuning is 3 x forward; frozen towers under LoRA far less.
Rematerialisation's recomputed forward is not counted (hardware FLOPs exceed model FLOPs);
XLA's own count (``cost_analysis``, which counts a scanned block once) is printed beside it.
Peak: 989 TFLOP/s (H100 / H200 SXM dense bf16, datasheet).

Nothing is installed at run time: missing packages are reported at the start, with the fix.
"""

from __future__ import annotations

import os
import sys

# JAX must not take 75% of the GPU up front: the PyTorch reference shares the card.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.94")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import argparse  # noqa: E402
import ast  # noqa: E402
import functools  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402

REQUIRED = ("numpy", "jax", "flax", "optax", "ml_collections")
REFERENCE = ("torch", "transformers", "timm")
H100_PEAK_TFLOPS = 989.0  # dense bf16, H100 SXM datasheet


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--tiny", action="store_true", help="tiny shapes (configs/tiny.py), for CPU")
  p.add_argument("--iters", type=int, default=50, help="timed calls per measurement")
  p.add_argument("--warmup", type=int, default=5, help="untimed calls before timing")
  p.add_argument("--prompt-len", type=int, default=24,
                 help="prompt tokens (OpenVLA's prompt for a short instruction: ~24)")
  p.add_argument("--chunks", default="1,8", help="action chunks to measure")
  p.add_argument("--loop-steps", type=int, default=40, help="control steps per loop timing")
  p.add_argument("--no-reference", action="store_true", help="skip the PyTorch reference")
  p.add_argument("--reference", default="eager",
                 help="PyTorch references, comma-separated: 'eager' and/or 'compiled' "
                      "(torch.compile(mode='reduce-overhead'): Inductor kernels + CUDA graphs, "
                      "System 2 and System 1 each one compiled function; chunks of "
                      "--compiled-chunks only, since each chunk is another compile)")
  p.add_argument("--compiled-chunks", default="1", help="chunks the compiled reference runs")
  p.add_argument("--no-train", action="store_true", help="skip the training benchmark")
  p.add_argument("--no-inference", action="store_true", help="skip fisjax inference")
  p.add_argument("--no-pieces", action="store_true",
                 help="skip timing System 1's and System 2's pieces alone (saves ~1 min of "
                      "compiles)")
  p.add_argument("--variants", default="xla",
                 help="fisjax inference variants, comma-separated, each '+'-joined options: "
                      "attention 'xla' or 'cudnn' (jax.nn.dot_product_attention), 'pallas' "
                      "(config.model.pointcloud.fps='pallas': the one-kernel FPS; else 'xla'), "
                      "'nopack' (point tokens through the towers in their own pass); e.g. "
                      "xla,xla+pallas,cudnn+pallas. The first runs every chunk, its pieces and "
                      "--profile; the others chunk 1 only")
  p.add_argument("--train-depth", type=int, default=8, help="LLM blocks of the trained variant")
  p.add_argument("--train-batches", default="16,12,8,4",
                 help="batch sizes to try, largest first; the first that fits is timed")
  p.add_argument("--train-steps", type=int, default=6, help="timed train steps")
  p.add_argument("--train-config", default="",
                 help="config of the trained model (default: configs/fis7b.py), e.g. "
                      "configs/fis7b.py:finetune")
  p.add_argument("--train-set", action="append", default=[], metavar="KEY=VALUE",
                 help="a config override of the trained model (Python literal), repeatable: "
                      "--train-set model.lora.rank=32 --train-set 'train.freeze=(\"^vision/\",)'")
  p.add_argument("--profile", default="",
                 help="directory: also measure the per-call dispatch cost and trace System 1 / "
                      "System 2 calls with jax.profiler, printing the busiest GPU kernels")
  p.add_argument("--json", default="", help="write all results to this file")
  return p.parse_args(argv)


def check_packages(args) -> None:
  need = list(REQUIRED) + ([] if args.no_reference else list(REFERENCE))
  missing = [m for m in need if importlib.util.find_spec(m) is None]
  if missing:
    sys.exit(f"gpu_fis7b: missing Python packages {missing}. Nothing is installed at run time: "
             "carry their wheels (pip download --no-deps ... -d .whl) and pip install them "
             "before this script, or pass --no-reference to skip the PyTorch reference.")


ARGS = parse_args()
check_packages(ARGS)
REFERENCES = set(ARGS.reference.split(","))
if REFERENCES - {"eager", "compiled"}:
  sys.exit(f"gpu_fis7b: --reference takes 'eager' and/or 'compiled', got {ARGS.reference!r}")

import fisjax  # noqa: E402  isort: skip  (XLA flags before JAX starts)

if not ARGS.tiny:
  # fisjax adds --xla_cpu_use_fusion_emitters=false (for MJX on the CPU); the XLA of jax 0.11.2
  # on the GPU machine does not know that flag and aborts at backend start. Unneeded here.
  os.environ["XLA_FLAGS"] = " ".join(
      f for f in os.environ.get("XLA_FLAGS", "").split()
      if not f.startswith("--xla_cpu_use_fusion_emitters"))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fisjax import diffusion, models, sampling  # noqa: E402
from fisjax.models import init_rng, layers, pointcloud  # noqa: E402
from fisjax.models.fis import FiSVLA  # noqa: E402

RESULTS: dict = {}
PIECES: dict = {}  # jitted pieces kept for the profile (no second compile)


def log(*a):
  print(*a, flush=True)


# --------------------------------------------------------------------------------------------
# Timing.


def timed(fn, sync, warmup: int, iters: int) -> dict:
  """Median / p10 / p90 milliseconds of ``sync(fn())`` over ``iters`` calls after ``warmup``."""
  for _ in range(warmup):
    sync(fn())
  ts = []
  for _ in range(iters):
    t0 = time.perf_counter()
    sync(fn())
    ts.append((time.perf_counter() - t0) * 1e3)
  ts = np.asarray(ts)
  return {"ms": float(np.median(ts)), "p10": float(np.percentile(ts, 10)),
          "p90": float(np.percentile(ts, 90)), "n": int(iters)}


def jax_timed(name, fn, *args, warmup=None, iters=None):
  warmup = ARGS.warmup if warmup is None else warmup
  iters = ARGS.iters if iters is None else iters
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))  # compile
  compile_s = time.perf_counter() - t0
  before = fn._cache_size() if hasattr(fn, "_cache_size") else None
  r = timed(lambda: fn(*args), jax.block_until_ready, warmup, iters)
  if before is not None and fn._cache_size() != before:
    raise RuntimeError(f"{name}: recompiled while timed ({before} -> {fn._cache_size()})")
  r["compile_s"] = round(compile_s, 2)
  log(f"  {name:<44s} {r['ms']:8.3f} ms  (p10 {r['p10']:.3f}, p90 {r['p90']:.3f}; "
      f"first call {compile_s:.1f} s)")
  return r


# --------------------------------------------------------------------------------------------
# Config, params, observations.


def model_config(chunk: int):
  if ARGS.tiny:
    config = fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py"))
    config.model.dtype = "bfloat16"
  else:
    config = fisjax.load_config(os.path.join(ROOT, "configs", "fis7b.py"))
  config.model.action_chunk = chunk
  return config


def random_bf16_params(config, seed: int = 0):
  """Random params of ``config.model`` in bf16, drawn directly on the device (no fp32 copy).

  Shapes come from ``jax.eval_shape`` of the model's init; values: norm scales 1 + N(0, 0.02^2),
  everything else N(0, 0.02^2) (no zeros: they can time faster than real data).
  """
  abstract = jax.eval_shape(lambda k: models.init_params(config, k), jax.random.PRNGKey(0))
  flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
  names = [jax.tree_util.keystr(path) for path, _ in flat]
  shapes = [leaf.shape for _, leaf in flat]

  device = jax.devices()[0]
  sharding = jax.sharding.SingleDeviceSharding(device)

  # One small jitted draw per distinct (shape, kind), not one program over all ~700 leaves:
  # that program took 112 s to compile on the H100 machine. The cheap init PRNG compiles fast
  # (fisjax/models/init_rng.py).
  @functools.partial(jax.jit, static_argnums=(1, 2), out_shardings=sharding)
  def draw(key, shape, is_scale):
    x = 0.02 * jax.random.normal(key, shape, jnp.bfloat16)
    return (x + 1 if is_scale else x).astype(jnp.bfloat16)

  base = init_rng.init_key(jax.random.PRNGKey(seed))
  out = [draw(jax.random.fold_in(base, i), tuple(shape),
              "norm" in name and name.endswith("['scale']"))
         for i, (name, shape) in enumerate(zip(names, shapes))]
  params = jax.tree_util.tree_unflatten(treedef, out)
  return jax.block_until_ready(params)


def random_obs(mc, seed: int, prompt_len: int):
  rng = np.random.default_rng(seed)
  s = mc.image_size
  pts = rng.uniform(-0.5, 0.5, (1, mc.pointcloud.num_points, 3)).astype(np.float32)
  obs = {
      "images": rng.integers(0, 256, (1, len(mc.cameras), s, s, 3), dtype=np.uint8),
      "point_cloud": pts,
      "state": rng.uniform(-1, 1, (1, mc.state_dim)).astype(np.float32),
      "tokens": rng.integers(3, mc.llm.vocab_size, (1, prompt_len), dtype=np.int32),
      "token_mask": np.ones((1, prompt_len), bool),
  }
  return jax.device_put(obs)


def num_vision_tokens(mc) -> int:
  return len(mc.cameras) * (mc.image_size // mc.vision.patch_size) ** 2


# --------------------------------------------------------------------------------------------
# 1. fisjax inference.


def use_attention(impl: str):
  """Points fisjax's one attention core (fisjax.models.layers.attention) at ``impl``."""
  original = use_attention.original

  def attention(q, k, v, mask):
    if impl == "xla":
      return original(q, k, v, mask)
    m = None if mask is None else mask[:, None, :, :]
    return jax.nn.dot_product_attention(q, k, v, mask=m, implementation=impl)

  layers.attention = attention


use_attention.original = layers.attention


def parse_variant(text: str) -> dict:
  opts = set(text.split("+"))
  unknown = opts - {"xla", "cudnn", "pallas", "nopack"}
  if unknown or len(opts & {"xla", "cudnn"}) > 1:
    sys.exit(f"gpu_fis7b: --variants entry {text!r}: expected '+'-joined options from xla|cudnn, "
             "pallas, nopack")
  return {"name": text, "attention": "cudnn" if "cudnn" in opts else "xla",
          "fps": "pallas" if "pallas" in opts else "xla", "pack": "nopack" not in opts}


def check_pallas_fps(mc) -> None:
  """Checks, once per process, that the Pallas FPS (``config.model.pointcloud.fps="pallas"``)
  gives the XLA loop's indices on random clouds of the tokenizer's stage sizes, with and without
  invalid points; RuntimeError if not."""
  if check_pallas_fps.done:
    return
  fps = jax.jit(pointcloud.farthest_point_sample, static_argnums=1, static_argnames="impl")
  sizes = (mc.pointcloud.num_points,) + tuple(mc.pointcloud.num_groups)
  rng = np.random.default_rng(0)
  for n, m in zip(sizes[:-1], sizes[1:]):
    pts = jnp.asarray(rng.uniform(-0.5, 0.5, (2, n, 3)).astype(np.float32))
    valid = jnp.asarray(rng.uniform(size=(2, n)) > 0.1)
    for v in (None, valid):
      if not bool(jnp.all(fps(pts, m, v, impl="xla") == fps(pts, m, v, impl="pallas"))):
        raise RuntimeError(f"Pallas FPS disagrees with the XLA one (N={n}, M={m}, "
                           f"valid mask: {v is not None})")
  check_pallas_fps.done = True
  log("FPS: the Pallas kernel, checked equal to the XLA loop on random clouds")


check_pallas_fps.done = False


def fisjax_inference(params, chunk: int, variant: dict, pieces: bool = True,
                     profile: bool = False) -> dict:
  config = model_config(chunk)
  config.model.vision.pack_points = variant["pack"]
  config.model.pointcloud.fps = variant["fps"]  # explicit: fis7b.py says "auto"
  mc = config.model
  model = FiSVLA(mc)
  attn = variant["attention"]
  log(f"\nfisjax inference (chunk {chunk}, variant {variant['name']}: {attn} attention, "
      f"{variant['fps']} FPS, points {'packed beside the image' if variant['pack'] else 'apart'}"
      f"): {ARGS.prompt_len} prompt tokens, {num_vision_tokens(mc)} vision tokens, "
      f"{mc.pointcloud.num_groups[-1]} point tokens")
  use_attention(attn)
  if variant["fps"] == "pallas":
    check_pallas_fps(mc)
  obs = [random_obs(mc, seed, ARGS.prompt_len) for seed in range(2)]
  key = jax.random.PRNGKey(1)
  s2 = jax.jit(lambda p, o: sampling.system2_fn(p, mc, o))
  s1 = jax.jit(lambda p, k, o, aux: sampling.system1_fn(p, mc, k, o, aux))
  both = jax.jit(lambda p, k, o: sampling.refresh_fn(p, mc, k, o))
  r = {"variant": variant}
  r["system2"] = jax_timed("System 2 refresh (latent: blocks 0..L-k)", s2, params, obs[0])
  aux = s2(params, obs[0])
  r["system1"] = jax_timed("System 1 call (vision+points+prefix+4 DDIM)", s1, params, key,
                           obs[1], aux)
  r["refresh"] = jax_timed("refreshing step: S2 + S1 on one obs, vision once", both, params,
                           key, obs[0])
  actions = s1(params, key, obs[1], aux)
  if not bool(jnp.all(jnp.isfinite(actions))):
    raise RuntimeError("fisjax System 1 gave non-finite actions")

  if pieces:
    r.update(fisjax_pieces(params, model, mc, chunk, obs, aux, key))
  if profile and ARGS.profile:
    r["dispatch"] = dispatch_cost(params)
    calls = {"system2": lambda: s2(params, obs[0]),
             "system1": lambda: s1(params, key, obs[1], aux),
             "refresh": lambda: both(params, key, obs[0])}
    if pieces:
      denoise, prefix, t, x_t = PIECES["denoise"]
      calls["denoise_step"] = lambda: denoise(params, prefix, t, x_t)
      vision, images = PIECES["vision"]
      calls["vision"] = lambda: vision(params, images)  # the towers' kernel count (issue 31)
    r["profile"] = profile_calls(calls, os.path.join(ARGS.profile,
                                                     f"{variant['name']}_chunk{chunk}"))
  return fisjax_loop(r, params, s1, s2, both, mc, chunk, obs, key)


def fisjax_pieces(params, model, mc, chunk, obs, aux, key) -> dict:
  """The parts of System 1 and System 2, each jitted and timed alone."""
  c = mc
  r = {}
  apply = lambda p, *a, method: model.apply({"params": p}, *a, method=method)
  vision = jax.jit(lambda p, im: apply(p, im, method=FiSVLA.encode_images))
  r["vision"] = jax_timed("  vision towers + projector (1 image)", vision, params,
                          obs[1]["images"])
  PIECES["vision"] = (vision, obs[1]["images"])
  points = jax.jit(lambda p, x: apply(p, x, method=FiSVLA.encode_points))
  r["points"] = jax_timed("  point tokens (tokenizer + both towers)", points, params,
                          obs[1]["point_cloud"])
  packed = jax.jit(lambda p, im, x: apply(p, im, x, method=FiSVLA.encode_images_and_points))
  r["packed"] = jax_timed("  image + point tokens packed in one tower pass", packed, params,
                          obs[1]["images"], obs[1]["point_cloud"])
  tokenizer = jax.jit(lambda p, x: apply(p, x, None, method=lambda m, x, k: m.point_tokenizer(
      x, k)))
  r["point_tokenizer"] = jax_timed("    of which the point tokenizer (FPS/kNN)", tokenizer,
                                   params, obs[1]["point_cloud"])
  prefix_fn = jax.jit(lambda p, aux, o: apply(p, aux["latent"], aux["latent_mask"], o, 1 + chunk,
                                              method=FiSVLA.system1_prefix))
  r["s1_prefix"] = jax_timed("  System 1 prefix (incl. vision + points)", prefix_fn, params, aux,
                             obs[1])
  prefix = prefix_fn(params, aux, obs[1])
  t = jnp.full((1,), 75, jnp.int32)
  x_t = jax.random.normal(key, (1, chunk, c.action_dim), jnp.float32)
  denoise = jax.jit(lambda p, pre, t, x: apply(p, pre, t, x, method=FiSVLA.system1_denoise))
  r["denoise_step"] = jax_timed("  one denoising step (cached prefix)", denoise, params, prefix,
                                t, x_t)
  PIECES["denoise"] = (denoise, prefix, t, x_t)
  schedule = sampling.sampling_schedule(c)

  def sample(p, pre, k):
    eps_fn = lambda x, mt: apply(p, pre, mt, x, method=FiSVLA.system1_denoise)
    return diffusion.sample(schedule, eps_fn, k, (1, chunk, c.action_dim), sampler="ddim",
                            unroll=True)

  r["denoise_all"] = jax_timed(f"  {schedule.num_timesteps} DDIM steps in one call",
                               jax.jit(sample), params, prefix, key)
  # System 2's LLM alone (vision excluded): all blocks over the S2 sequence.
  depth = c.llm.depth

  def s2_llm(p, x, upto):
    b, t_len = x.shape[:2]
    pos = jnp.broadcast_to(jnp.arange(t_len, dtype=jnp.int32), (b, t_len))
    mask = layers.causal_mask(jnp.ones((b, t_len), bool))
    return apply(p, x, pos, mask, method=lambda m, x, pos, mask: m.llm.run_blocks(
        x, pos, mask, 0, upto)[0])

  t2 = num_vision_tokens(c) + ARGS.prompt_len
  x2 = (0.5 * jax.random.normal(key, (1, t2, c.llm.width))).astype(jnp.bfloat16)
  r["s2_llm"] = jax_timed(f"  System 2 LLM, {depth} blocks on {t2} tokens",
                          jax.jit(lambda p, x: s2_llm(p, x, depth)), params, x2)
  r["s2_llm_latent_only"] = jax_timed(
      f"  System 2 LLM, {depth - c.s1_blocks} blocks (latent only)",
      jax.jit(lambda p, x: s2_llm(p, x, depth - c.s1_blocks)), params, x2)

  return r


# --------------------------------------------------------------------------------------------
# Where the time goes: dispatch cost and a profiler trace.


def dispatch_cost(params) -> dict:
  """The host cost of one jitted call: a trivial function of one leaf, given the whole params
  tree (System 1's jit takes the whole tree) or only that leaf."""
  leaf = params["llm"]["final_norm"]["scale"]
  r = {"params_leaves": len(jax.tree_util.tree_leaves(params))}
  r["call_one_leaf"] = jax_timed("jit call: one leaf in, scalar out", jax.jit(lambda x: x[0] + 1),
                                 leaf)
  r["call_full_tree"] = jax_timed(f"jit call: all {r['params_leaves']} leaves in, scalar out",
                                  jax.jit(lambda p: p["llm"]["final_norm"]["scale"][0] + 1),
                                  params)
  return r


def trace_kernels(log_dir: str) -> dict:
  """GPU kernels of the newest perfetto trace under ``log_dir`` (:func:`jax.profiler.trace`
  with ``create_perfetto_trace=True``): ``{name: [total ms, calls]}``."""
  import glob
  import gzip

  files = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
  if not files:
    return {}
  with gzip.open(files[-1]) as f:
    data = json.load(f)
  events = data["traceEvents"] if isinstance(data, dict) else data
  procs = {e["pid"]: e.get("args", {}).get("name", "") for e in events
           if e.get("ph") == "M" and e.get("name") == "process_name"}
  totals: dict = {}
  if not any("GPU" in n for n in procs.values()):
    log(f"  (no GPU process in the trace; processes: {sorted(set(procs.values()))})")
  for e in events:
    if e.get("ph") == "X" and "GPU" in procs.get(e["pid"], "") and e.get("dur", 0) > 0:
      t = totals.setdefault(e["name"], [0.0, 0])
      t[0] += e["dur"] / 1e3
      t[1] += 1
  return totals


def profile_calls(calls: dict, log_dir: str, reps: int = 5, top: int = 12) -> dict:
  """For each ``name -> thunk``: ``reps`` synced calls under :func:`jax.profiler.trace` (one
  trace per name), then per call the host wall time, the summed GPU kernel time and the number
  of kernels, and the ``top`` kernels. Wall >> kernel time means the GPU waits on the host
  (dispatch, launches); kernel time near wall means the kernels themselves are slow."""
  out = {}
  for name, fn in calls.items():
    jax.block_until_ready(fn())
    d = os.path.join(log_dir, name)
    with jax.profiler.trace(d, create_perfetto_trace=True):
      t0 = time.perf_counter()
      for _ in range(reps):
        jax.block_until_ready(fn())
      wall = (time.perf_counter() - t0) * 1e3 / reps
    kernels = trace_kernels(d)
    gpu_ms = sum(v[0] for v in kernels.values()) / reps
    count = sum(v[1] for v in kernels.values()) / reps
    log(f"  profile {name:<12s}: wall {wall:7.3f} ms/call (traced), GPU kernels {gpu_ms:7.3f} "
        f"ms in {count:.0f} kernels/call")
    ranked = sorted(kernels.items(), key=lambda kv: -kv[1][0])[:top]
    for k, (ms, n) in ranked:
      log(f"      {ms / reps:8.3f} ms {n / reps:6.1f}x  {k[:100]}")
    out[name] = {"wall_ms": wall, "gpu_ms": gpu_ms, "kernels_per_call": count,
                 "top": [{"name": k, "ms": ms / reps, "calls": n / reps} for k, (ms, n) in ranked]}
  return out


def fisjax_loop(r, params, s1, s2, both, mc, chunk, obs, key) -> dict:
  """The control loop as deployed: every n-th step refreshes (System 2 and System 1 on the
  newest obs, vision once: ``both``), the others run System 1 on the cached latent; each step
  waits for its actions. Also the loop with System 2 and System 1 as separate calls."""
  n = mc.slow_fast_ratio
  steps = max(n, ARGS.loop_steps - ARGS.loop_steps % n)

  # The keys made before the loop, for the variant that leaves out the per-step fold_in.
  keys = jax.block_until_ready([jax.random.fold_in(key, i) for i in range(steps)])

  def loop(fused: bool, fixed: bool = False, same: bool = False):
    """``fixed``: the keys made beforehand and one observation throughout, to tell what of the
    loop's cost beyond its calls is the per-step key and the alternating observations.
    ``same``: also one key buffer every step, so each step's arguments live at the addresses of
    the step before (as in the calls timed alone); a gap to ``fixed`` would point at work done
    per new argument address (e.g. updating a recorded command buffer)."""
    aux_ = None
    out = None
    for i in range(steps):
      k = key if same else keys[i] if fixed else jax.random.fold_in(key, i)
      o = obs[0] if fixed or same else obs[i % 2]
      if i % n == 0 and fused:
        out, aux_ = both(params, k, o)
      else:
        if i % n == 0:
          aux_ = s2(params, o)
        out = s1(params, k, o, aux_)
      jax.block_until_ready(out)
    return out

  fns = (s1, s2, both)
  sizes = [f._cache_size() for f in fns]
  per = lambda lr: {k: (v / steps if k != "n" else v) for k, v in lr.items()}
  r["loop_step"] = per(timed(lambda: loop(True), jax.block_until_ready, 1,
                             max(3, ARGS.iters // 10)))
  r["loop_step_separate"] = per(timed(lambda: loop(False), jax.block_until_ready, 1,
                                      max(3, ARGS.iters // 10)))
  r["loop_step_fixed"] = per(timed(lambda: loop(True, fixed=True), jax.block_until_ready, 1,
                                   max(3, ARGS.iters // 10)))
  r["loop_step_same"] = per(timed(lambda: loop(True, same=True), jax.block_until_ready, 1,
                                  max(3, ARGS.iters // 10)))
  if [f._cache_size() for f in fns] != sizes:
    raise RuntimeError("control loop recompiled System 1 or System 2")
  r["step_amortised_ms"] = (r["refresh"]["ms"] + (n - 1) * r["system1"]["ms"]) / n
  r["hz"] = 1e3 / r["loop_step"]["ms"]
  r["actions_per_s"] = chunk * r["hz"]
  log(f"  control step, measured loop (1:{n}, fused refresh)   {r['loop_step']['ms']:8.3f} ms "
      f"= {r['hz']:.1f} Hz, {r['actions_per_s']:.0f} actions/s")
  log(f"  control step, measured loop (S2, S1 apart)      {r['loop_step_separate']['ms']:8.3f} ms")
  log(f"  control step, loop with keys made before, one obs {r['loop_step_fixed']['ms']:8.3f} ms")
  log(f"  control step, loop with one key, one obs buffer {r['loop_step_same']['ms']:8.3f} ms")
  log(f"  control step, (refresh + {n - 1} x S1) / {n} from the medians  "
      f"{r['step_amortised_ms']:8.3f} ms")
  use_attention("xla")
  return r


def save():
  if ARGS.json:
    with open(ARGS.json, "w") as f:
      json.dump(RESULTS, f, indent=1, default=str)


# --------------------------------------------------------------------------------------------
# 2. The PyTorch reference (official code's structure).


def _torch_imports():
  # The dev machine's CPU torch sits beside a CUDA torchvision whose operators do not load;
  # tests/conftest.py declares their schemas so that timm / transformers import (no-op else).
  spec = importlib.util.spec_from_file_location("_fisjax_tests_conftest",
                                                os.path.join(ROOT, "tests", "conftest.py"))
  module = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = module  # kept alive: its finder and schemas live in its globals
  spec.loader.exec_module(module)
  import timm
  import torch
  import transformers
  from transformers.models.llama import modeling_llama
  return torch, timm, transformers, modeling_llama


class PrefixCache:
  """A KV cache of System 1's prefix for HF attention layers: ``update`` records the prefix's
  keys/values once (``record=True``), then returns ``prefix + new`` without keeping the new
  tokens, so that every denoising step attends to the same prefix (no crop needed)."""

  def __init__(self, torch):
    self.torch = torch
    self.kv = {}
    self.record = True

  def update(self, key, value, layer_idx, *args, **kwargs):
    if self.record:
      self.kv[layer_idx] = (key, value)
      return key, value
    k, v = self.kv[layer_idx]
    return self.torch.cat([k, key], dim=-2), self.torch.cat([v, value], dim=-2)


def build_reference(mc, device):
  torch, timm, transformers, ml = _torch_imports()
  dtype = torch.bfloat16
  torch.manual_seed(0)
  nn = torch.nn
  d = mc.llm.width

  def tower(kind):
    v = mc.vision.dino if kind == "dino" else mc.vision.siglip
    if not ARGS.tiny:
      name = ("vit_large_patch14_reg4_dinov2" if kind == "dino"
              else "vit_so400m_patch14_siglip_224")
      kw = {"img_size": 224} if kind == "dino" else {}
      return timm.create_model(name, pretrained=False, num_classes=0, **kw)
    from timm.models.vision_transformer import VisionTransformer
    extra = (dict(reg_tokens=v.num_registers, no_embed_class=True, init_values=1.0)
             if kind == "dino" else dict(class_token=False, global_pool="avg"))
    return VisionTransformer(img_size=mc.image_size, patch_size=mc.vision.patch_size,
                             embed_dim=v.width, depth=v.depth, num_heads=v.heads,
                             mlp_ratio=v.mlp_dim / v.width, num_classes=0, **extra)

  with torch.device(device):
    dino, siglip = tower("dino").to(dtype).eval(), tower("siglip").to(dtype).eval()
    vis = mc.vision.dino.width + mc.vision.siglip.width
    projector = nn.Sequential(nn.Linear(vis, 4 * vis), nn.GELU(), nn.Linear(4 * vis, d),
                              nn.GELU(), nn.Linear(d, d)).to(dtype)
    cfg = transformers.LlamaConfig(
        vocab_size=mc.llm.vocab_size, hidden_size=d, intermediate_size=mc.llm.mlp_dim,
        num_hidden_layers=mc.llm.depth, num_attention_heads=mc.llm.heads,
        num_key_value_heads=mc.llm.kv_heads, max_position_embeddings=mc.llm.max_seq_len,
        rms_norm_eps=mc.llm.norm_eps, rope_theta=mc.llm.rope_theta)
    cfg._attn_implementation = "sdpa"  # what the official code's HF LLaMA-2 runs on torch 2
    blocks = nn.ModuleList([ml.LlamaDecoderLayer(cfg, i) for i in range(cfg.num_hidden_layers)])
    blocks = blocks.to(dtype).eval()
    rotary = ml.LlamaRotaryEmbedding(cfg)
    embed = nn.Embedding(cfg.vocab_size, d).to(dtype)
    final_norm = ml.LlamaRMSNorm(d, eps=cfg.rms_norm_eps).to(dtype)
    # FiS-VLA's small System 1 modules (official: proprio_embedder, t_embedder, x_embedder,
    # final_layer), as two-layer MLPs at LLM width.
    mlp = lambda i, o: nn.Sequential(nn.Linear(i, d), nn.GELU(), nn.Linear(d, o)).to(dtype)
    state_enc, t_mlp = mlp(mc.state_dim, d), mlp(256, d)
    x_embed, head = mlp(mc.action_dim, d), mlp(d, mc.action_dim)

  import inspect
  cache_kw = next(n for n in ("past_key_values", "past_key_value", "cache")
                  if n in inspect.signature(ml.LlamaDecoderLayer.forward).parameters)
  k = mc.s1_blocks
  depth = cfg.num_hidden_layers
  schedule = sampling.sampling_schedule(mc)
  # Python numbers, not NumPy arrays: torch.compile traces the loop over them.
  abar = [float(a) for a in np.asarray(schedule.alphas_cumprod)]
  abar_prev = [float(a) for a in np.asarray(schedule.alphas_cumprod_prev)]
  tmap = [int(t) for t in np.asarray(schedule.timestep_map)]

  def image_tokens(pixels):
    out = []
    for m in (dino, siglip):
      x = m.norm_pre(m.patch_drop(m._pos_embed(m.patch_embed(pixels))))
      for blk in m.blocks[:-1]:
        x = blk(x)
      out.append(x[:, m.num_prefix_tokens:])
    return projector(torch.cat(out, dim=-1))

  def point_tokens(pts_dino, pts_siglip):
    out = []
    for m, x in ((dino, pts_dino), (siglip, pts_siglip)):
      for blk in m.blocks[:-1]:
        x = blk(x)
      out.append(x)
    return projector(torch.cat(out, dim=-1))

  def run_blocks(x, start, end, mask=None, cache=None, pos0=0):
    pos = torch.arange(pos0, pos0 + x.shape[1], device=device)[None]
    pe = rotary(x, pos)
    for blk in blocks[start:end]:
      kwargs = {cache_kw: cache} if cache is not None else {}
      out = blk(x, attention_mask=mask, position_ids=pos, position_embeddings=pe, **kwargs)
      x = out[0] if isinstance(out, tuple) else out
    return x

  def system2(pixels, tokens):
    x = torch.cat([image_tokens(pixels), embed(tokens)], dim=1)
    return run_blocks(x, 0, depth - k)  # the hidden states entering block L-k

  def timestep_features(t):
    half = 128
    freqs = torch.exp(-np.log(10000.0) * torch.arange(half, device=device) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=-1).to(dtype)

  def system1(latent, pixels, pts_dino, pts_siglip, state, chunk):
    prefix = torch.cat([latent, image_tokens(pixels), point_tokens(pts_dino, pts_siglip),
                        state_enc(state)[:, None]], dim=1)
    p = prefix.shape[1]
    cache = PrefixCache(torch)
    run_blocks(prefix, depth - k, depth, cache=cache)
    cache.record = False
    n_new = 1 + chunk
    # New tokens see the whole prefix and each other causally.
    mask = torch.ones(1, 1, n_new, p + n_new, dtype=torch.bool, device=device)
    mask[0, 0, :, p:] = torch.tril(torch.ones(n_new, n_new, dtype=torch.bool, device=device))
    x = torch.randn(1, chunk, mc.action_dim, device=device)
    for i in range(len(tmap) - 1, -1, -1):
      t = torch.full((1,), int(tmap[i]), device=device)
      suffix = torch.cat([t_mlp(timestep_features(t))[:, None], x_embed(x.to(dtype))], dim=1)
      h = run_blocks(suffix, depth - k, depth, mask=mask, cache=cache, pos0=p)
      eps = head(final_norm(h[:, 1:])).float()
      x0 = (x - math.sqrt(1 - abar[i]) * eps) / math.sqrt(abar[i])  # DDIM, eta = 0
      x = math.sqrt(abar_prev[i]) * x0 + math.sqrt(1 - abar_prev[i]) * eps
    return x

  # Eager calls run in inference mode; torch.compile traces the plain functions (under
  # no_grad: Inductor cannot trace inference-mode tensors).
  return dict(torch=torch, system2=torch.inference_mode()(system2),
              system1=torch.inference_mode()(system1), plain=dict(system2=system2,
                                                                  system1=system1),
              image_tokens=image_tokens,
              point_tokens=point_tokens, run_blocks=run_blocks, embed=embed, depth=depth, k=k,
              versions=dict(torch=torch.__version__, transformers=transformers.__version__,
                            timm=timm.__version__))


def compile_reference(ref: dict) -> dict:
  """``ref`` with System 2 and System 1 under ``torch.compile(mode="reduce-overhead")``: each
  call marks a new CUDA-graph step and clones its output, which the next replay overwrites."""
  torch = ref["torch"]

  def compiled(fn):
    c = torch.compile(fn, mode="reduce-overhead", dynamic=False)

    def call(*args):
      with torch.no_grad():
        torch.compiler.cudagraph_mark_step_begin()
        return c(*args).clone()
    return call
  return dict(ref, system2=compiled(ref["plain"]["system2"]),
              system1=compiled(ref["plain"]["system1"]))


def reference_inference(chunks, mode: str = "eager") -> dict:
  """The PyTorch reference's timings; ``mode`` "compiled" times System 2, System 1 and the loop
  under torch.compile (the pieces alone stay the eager reference's)."""
  mc = model_config(1).model
  import torch
  device = "cuda" if (torch.cuda.is_available() and not ARGS.tiny) else "cpu"
  log(f"\nPyTorch reference ({mode}, bf16, {device})")
  ref = build_reference(mc, device)
  if mode == "compiled":
    ref = compile_reference(ref)
  torch = ref["torch"]
  dt = torch.bfloat16
  sync = (lambda _: torch.cuda.synchronize()) if device == "cuda" else (lambda _: None)
  s = mc.image_size
  g = mc.pointcloud.num_groups[-1]
  pixels = [torch.randn(1, 3, s, s, device=device, dtype=dt) for _ in range(2)]
  tokens = torch.randint(3, mc.llm.vocab_size, (1, ARGS.prompt_len), device=device)
  pts_d = torch.randn(1, g, mc.vision.dino.width, device=device, dtype=dt)
  pts_s = torch.randn(1, g, mc.vision.siglip.width, device=device, dtype=dt)
  state = torch.rand(1, mc.state_dim, device=device, dtype=dt)

  def t(name, fn):
    r = timed(fn, sync, ARGS.warmup, ARGS.iters)
    log(f"  {name:<44s} {r['ms']:8.3f} ms  (p10 {r['p10']:.3f}, p90 {r['p90']:.3f})")
    return r

  r = {"versions": ref["versions"]}
  r["system2"] = t("System 2 refresh", lambda: ref["system2"](pixels[0], tokens))
  latent = ref["system2"](pixels[0], tokens)
  if mode == "eager":  # the pieces alone, eager only: each would be another compile
    with torch.inference_mode():
      r["vision"] = t("  vision towers + projector (1 image)",
                      lambda: ref["image_tokens"](pixels[1]))
      r["points"] = t("  point tokens through both towers",
                      lambda: ref["point_tokens"](pts_d, pts_s))
      t2 = latent.shape[1]
      x2 = torch.randn(1, t2, mc.llm.width, device=device, dtype=dt)
      r["s2_llm_latent_only"] = t(
          f"  System 2 LLM, {ref['depth'] - ref['k']} blocks on {t2} tokens",
          lambda: ref["run_blocks"](x2, 0, ref["depth"] - ref["k"]))
  n = mc.slow_fast_ratio
  for chunk in chunks:
    rc = {}
    rc["system1"] = t(f"System 1 call, chunk {chunk}",
                      lambda chunk=chunk: ref["system1"](latent, pixels[1], pts_d, pts_s, state,
                                                         chunk))
    out = ref["system1"](latent, pixels[1], pts_d, pts_s, state, chunk)
    if not bool(torch.isfinite(out).all()):
      raise RuntimeError("reference System 1 gave non-finite actions")
    steps = max(n, ARGS.loop_steps - ARGS.loop_steps % n)

    def loop(steps=steps, chunk=chunk):
      lat = None
      for i in range(steps):
        if i % n == 0:
          lat = ref["system2"](pixels[i % 2], tokens)
        ref["system1"](lat, pixels[(i + 1) % 2], pts_d, pts_s, state, chunk)
        sync(None)

    lr = timed(loop, sync, 1, max(3, ARGS.iters // 10))
    rc["loop_step"] = {kk: (v / steps if kk != "n" else v) for kk, v in lr.items()}
    rc["step_amortised_ms"] = rc["system1"]["ms"] + r["system2"]["ms"] / n
    rc["hz"] = 1e3 / rc["loop_step"]["ms"]
    rc["actions_per_s"] = chunk * rc["hz"]
    log(f"  control step, measured loop (1:{n}), chunk {chunk}     {rc['loop_step']['ms']:8.3f} ms "
        f"= {rc['hz']:.1f} Hz, {rc['actions_per_s']:.0f} actions/s")
    r[f"chunk{chunk}"] = rc
  ref = None  # the reference's GPU memory goes before fisjax's measurements
  if device == "cuda":
    torch.cuda.synchronize()
    torch.cuda.empty_cache()
  return r


# --------------------------------------------------------------------------------------------
# 3. Training.


def _vit_fwd_flops(v, tokens: int) -> tuple[float, float]:
  """(weight products, attention) forward FLOPs of one ViT block over ``tokens`` tokens."""
  return 2 * tokens * (4 * v.width ** 2 + 2 * v.width * v.mlp_dim), 4 * tokens ** 2 * v.width


def _llm_block_fwd_flops(llm, tq: int, tk: int) -> tuple[float, float]:
  """(weight products, attention) forward FLOPs of one LLaMA block: ``tq`` queries, ``tk`` keys."""
  d, m = llm.width, llm.mlp_dim
  kvd = d * llm.kv_heads // llm.heads
  return 2 * tq * (2 * d * d + 2 * d * kvd + 3 * d * m), 4 * tq * tk * d


def _train_multipliers(trains: bool, grad_below: bool) -> tuple[int, int]:
  """(weight products, attention) FLOPs of forward + backward, in forwards: the backward gives
  the activations' gradient where a trained part lies below (1 x, attention 2 x) and the weight's
  own where it trains (1 x)."""
  needs_input_grad = grad_below or trains
  return 1 + int(grad_below) + int(trains), 1 + 2 * int(needs_input_grad)


def train_model_flops(mc, text_len: int, freeze=()) -> float:
  """Model FLOPs of one training sample: forward + the backward that the trained parameters
  need (see the docstring). ``freeze``: ``config.train.freeze``'s regexes over the params'
  paths; LoRA with ``freeze_base`` freezes the LLM's own weights (its adapters train)."""
  p = mc.vision.patch_size
  patches = num_vision_tokens(mc)
  g = mc.pointcloud.num_groups[-1]
  nb = lambda v: v.depth + mc.vision.feature_layer + 1 if mc.vision.feature_layer < 0 else \
      mc.vision.feature_layer
  dino, sig = mc.vision.dino, mc.vision.siglip
  frozen = lambda path: any(re.search(f, path) for f in freeze)
  vision_trains = not frozen("vision/dino/") and not frozen("vision/siglip/")
  lora = mc.get("lora") is not None and mc.lora.rank > 0
  llm_trains = not frozen("llm/block_0/") and not (lora and mc.lora.freeze_base)
  total = 0.0

  def add(flops, trains, grad_below, n=1):
    nonlocal total
    wm, am = _train_multipliers(trains, grad_below)
    total += n * (wm * flops[0] + am * flops[1])

  def towers(n_tokens, grad_below, n=1):  # both towers over n_tokens tokens, n times
    add(_vit_fwd_flops(dino, n_tokens + 1 + dino.num_registers), vision_trains, grad_below,
        n * nb(dino))
    add(_vit_fwd_flops(sig, n_tokens), vision_trains, grad_below, n * nb(sig))

  vis = dino.width + sig.width
  d = mc.llm.width
  proj = lambda t: (2 * t * (vis * 4 * vis + 4 * vis * d + d * d), 0.0)
  s2_img = "image" in mc.system2_inputs
  s1_img = "image" in mc.system1_inputs
  n_img = int(s2_img) + int(s1_img)
  add((n_img * 2 * patches * p * p * 3 * vis, 0.0), vision_trains, False)  # patch embeddings
  towers(patches, vision_trains, n_img)
  below = vision_trains or not frozen("projector/")  # the LLM's inputs carry a gradient
  add(proj(patches * n_img), not frozen("projector/"), vision_trains)
  if "point_cloud" in mc.system1_inputs:  # the point tokenizer trains below the towers
    points_train = not frozen("point_tokenizer/")
    add(_vit_fwd_flops(dino, g), vision_trains, points_train, nb(dino))
    add(_vit_fwd_flops(sig, g), vision_trains, points_train, nb(sig))
    add(proj(g), not frozen("projector/"), points_train or vision_trains)
  t2 = patches * int(s2_img) + text_len
  # LoRA's adapters in every block need the activations' gradient down to the first.
  add(_llm_block_fwd_flops(mc.llm, t2, t2), llm_trains, below or lora, mc.llm.depth)
  add((2 * text_len * d * mc.llm.vocab_size, 0.0), llm_trains, True)  # LM head, text positions
  prefix = t2 + patches * int(s1_img) + g * int("point_cloud" in mc.system1_inputs) + int(
      "state" in mc.system1_inputs)
  suffix = mc.diffusion.repeated_diffusion_steps * (1 + mc.action_chunk)
  add(_llm_block_fwd_flops(mc.llm, prefix, prefix + suffix), llm_trains, True, mc.s1_blocks)
  add(_llm_block_fwd_flops(mc.llm, suffix, prefix + suffix), llm_trains, True, mc.s1_blocks)
  return total


def fisjax_training() -> dict:
  from benchmarks.train_throughput import sequence_lengths, synthetic_batch
  from fisjax import losses
  from fisjax.training import sharding, train_step

  batches = [int(b) for b in ARGS.train_batches.split(",")]
  if ARGS.tiny:
    batches = [min(b, 4) for b in batches[:1]]
  depth = ARGS.train_depth if not ARGS.tiny else 4
  log(f"\nfisjax train step: fis7b with llm.depth={depth}, bf16 compute, fp32 master + AdamW")
  device = jax.devices()[0]
  out = {"tried": []}
  overrides = {}
  for item in ARGS.train_set:
    key, sep, value = item.partition("=")
    if not sep:
      sys.exit(f"gpu_fis7b: --train-set expects KEY=VALUE, got {item!r}")
    try:
      overrides[key] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      overrides[key] = value  # a bare string: block, bfloat16
  out["config"] = {"file": ARGS.train_config or "configs/fis7b.py", **overrides}
  for b in batches:
    if ARGS.train_config:
      config = fisjax.load_config(os.path.join(ROOT, ARGS.train_config))
      config.model.action_chunk = 1
    else:
      config = model_config(1)
    fisjax.config.apply_overrides(config, overrides)
    config.model.llm.depth = depth
    config.data.batch_size = b
    config.train.mesh.data, config.train.mesh.fsdp = 1, 1
    mesh = sharding.make_mesh(config.train.mesh, jax.devices()[:1])
    try:
      training = train_step.make_training(config, models.init_params, losses.fis_loss, mesh)
      t0 = time.perf_counter()
      state = jax.block_until_ready(training.init(jax.random.PRNGKey(0)))
      log(f"  batch {b}: state made in {time.perf_counter() - t0:.1f} s, compiling")
      batch = sharding.make_global_batch(synthetic_batch(config, b), mesh)
      t0 = time.perf_counter()
      compiled = training.step.lower(state, batch).compile()
      compile_s = time.perf_counter() - t0
      log(f"  batch {b}: compiled in {compile_s:.1f} s")
      for _ in range(2):
        state, metrics = compiled(state, batch)
      jax.block_until_ready(state)
      ts = []
      for _ in range(ARGS.train_steps):
        t0 = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready((state, metrics))
        ts.append(time.perf_counter() - t0)
    except Exception as e:
      msg = str(e).split("\n")[0][:200]
      log(f"  batch {b}: failed ({type(e).__name__}: {msg})")
      out["tried"].append({"batch": b, "error": msg})
      state = batch = training = compiled = None  # free
      continue
    step_s = float(np.median(ts))
    mc = config.model
    flops = train_model_flops(mc, mc.text.max_len, tuple(config.train.get("freeze", ()))) * b
    try:
      xla_flops = float(compiled.cost_analysis()["flops"])
    except Exception:
      xla_flops = float("nan")
    stats = device.memory_stats() or {}
    tokens = sequence_lengths(mc)
    r = {
        "batch": b, "llm_depth": depth, "params": fisjax.count_params(state["params"]),
        "compile_s": round(compile_s, 1), "step_ms": step_s * 1e3,
        "samples_per_s": b / step_s, "tokens_per_sample": tokens,
        "tokens_per_s": b * tokens["per_sample"] / step_s,
        "model_tflop_per_step": flops / 1e12, "xla_tflop_per_step": xla_flops / 1e12,
        "achieved_tflops": flops / step_s / 1e12,
        "mfu": flops / step_s / (H100_PEAK_TFLOPS * 1e12),
        "peak_gib": stats.get("peak_bytes_in_use", float("nan")) / 2 ** 30,
        "loss": float(metrics["loss"]), "finite": float(metrics["finite"]),
    }
    log(f"  batch {b}: {r['step_ms']:.1f} ms/step, {r['tokens_per_s']:.0f} tokens/s, "
        f"{r['achieved_tflops']:.0f} TFLOP/s model ({r['xla_tflop_per_step']:.2f} TFLOP/step "
        f"by XLA, {r['model_tflop_per_step']:.2f} by formula), MFU {100 * r['mfu']:.1f}%, "
        f"peak {r['peak_gib']:.1f} GiB, loss {r['loss']:.3f}")
    out.update(r)
    break
  return out


# --------------------------------------------------------------------------------------------


def main():
  dev = jax.devices()[0]
  if not ARGS.tiny and dev.platform != "gpu":
    sys.exit(f"gpu_fis7b: needs a GPU for the 7B shapes, JAX sees {dev}; use --tiny on the CPU")
  RESULTS["device"] = dev.device_kind
  RESULTS["jax"] = jax.__version__
  RESULTS["args"] = vars(ARGS)
  log(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}")
  chunks = [int(c) for c in ARGS.chunks.split(",")]
  variants = [parse_variant(v) for v in ARGS.variants.split(",")]

  # Order: fisjax's first variant, the reference, the other variants, training; results are
  # saved after each, so a run cut short by its time limit still reports what it finished.
  params = None
  if not ARGS.no_inference:
    t0 = time.perf_counter()
    params = random_bf16_params(model_config(1))
    log(f"\nrandom bf16 params: {fisjax.count_params(params) / 1e9:.2f} B, made on {dev} in "
        f"{time.perf_counter() - t0:.1f} s")
  for vi, variant in enumerate(variants if params is not None else []):
    if vi == 1 and not ARGS.no_reference and "eager" in REFERENCES:
      RESULTS["reference"] = reference_inference(chunks)
      save()
    for i, chunk in enumerate(chunks if vi == 0 else chunks[:1]):
      try:
        RESULTS[f"fisjax_{variant['name']}_chunk{chunk}"] = fisjax_inference(
            params, chunk, variant, pieces=vi == 0 and i == 0 and not ARGS.no_pieces,
            profile=vi == 0 and i == 0)
        save()
      except Exception as e:
        if vi == 0:
          raise
        log(f"  variant {variant['name']} failed: {type(e).__name__}: {str(e)[:400]}")
        use_attention("xla")
  if "reference" not in RESULTS and not ARGS.no_reference and "eager" in REFERENCES:
    RESULTS["reference"] = reference_inference(chunks)
    save()
  del params
  if "compiled" in REFERENCES and not ARGS.no_reference:
    try:  # last, so that a failed or slow compile costs none of the other numbers
      RESULTS["reference_compiled"] = reference_inference(
          [int(c) for c in ARGS.compiled_chunks.split(",")], mode="compiled")
    except Exception as e:
      log(f"  compiled reference failed: {type(e).__name__}: {str(e)[:600]}")
      RESULTS["reference_compiled"] = {"error": f"{type(e).__name__}: {str(e)[:600]}"}
    save()
  if not ARGS.no_train:
    RESULTS["train"] = fisjax_training()
  save()
  summary()


def summary():
  log("\n=== summary (median ms per call; Hz = control steps/s from the measured loop) ===")
  ref = RESULTS.get("reference", {})
  rows = []
  chunks = [int(c) for c in ARGS.chunks.split(",")]
  for key in sorted(k for k in RESULTS if k.startswith("fisjax_")):
    r = RESULTS[key]
    rc = ref.get(f"chunk{int(key.rsplit('chunk', 1)[1])}", {})
    rows.append((f"{key} System 2 refresh", r["system2"]["ms"], ref.get("system2", {}).get("ms")))
    rows.append((f"{key} System 1 call", r["system1"]["ms"], rc.get("system1", {}).get("ms")))
    rows.append((f"{key} refreshing step (S2+S1)", r["refresh"]["ms"], None))
    rows.append((f"{key} control step (loop)", r["loop_step"]["ms"],
                 rc.get("loop_step", {}).get("ms")))
    if "loop_step_fixed" in r:
      rows.append((f"{key} loop, keys before, one obs", r["loop_step_fixed"]["ms"], None))
      rows.append((f"{key} loop, one key, one obs buffer", r["loop_step_same"]["ms"], None))
    rows.append((f"{key} control step (S2, S1 apart)", r["loop_step_separate"]["ms"],
                 rc.get("loop_step", {}).get("ms")))
  log(f"{'what':<52s} {'fisjax ms':>10s} {'ref ms':>10s} {'ref/fisjax':>10s}")
  for name, a, b in rows:
    log(f"{name:<52s} {a:10.3f} {(b if b else float('nan')):10.3f} "
        f"{(f'{b / a:.2f}x' if b else '-'):>10s}")
  comp = RESULTS.get("reference_compiled", {})
  for chunk in chunks:
    for key in sorted(k for k in RESULTS if k.startswith("fisjax_") and
                      k.endswith(f"chunk{chunk}")):
      r = RESULTS[key]
      rc = ref.get(f"chunk{chunk}", {})
      cc = comp.get(f"chunk{chunk}", {})
      log(f"{key}: {r['hz']:.1f} Hz, {r['actions_per_s']:.0f} actions/s"
          + (f"; eager reference {rc['hz']:.1f} Hz, fisjax/eager {r['hz'] / rc['hz']:.2f}x"
             if rc else "")
          + (f"; compiled reference {cc['hz']:.1f} Hz, fisjax/compiled {r['hz'] / cc['hz']:.2f}x"
             if cc else ""))
  tr = RESULTS.get("train")
  if tr and "step_ms" in tr:
    log(f"train (llm.depth={tr['llm_depth']}, batch {tr['batch']}): {tr['step_ms']:.1f} ms/step, "
        f"{tr['tokens_per_s']:.0f} tokens/s, MFU {100 * tr['mfu']:.1f}% of "
        f"{H100_PEAK_TFLOPS:.0f} TFLOP/s, peak {tr['peak_gib']:.1f} GiB")


if __name__ == "__main__":
  main()
