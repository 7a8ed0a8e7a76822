#!/bin/bash
# One device call (<= 10 min) of the GPU inference measurements, each writing a log (and JSON)
# to $OUT:
#   1. fisjax fis7b control loop beside the PyTorch reference of the authors' structure, eager
#      and under torch.compile(mode="reduce-overhead") (benchmarks/gpu_fis7b.py);
#   2. do stacked weights read in place on the GPU (issue 31's host dispatch;
#      benchmarks/stacked_weights.py at fis7b's width, with and without XLA's dynamic-slice
#      fusion);
#   (the product's Runner and the server: benchmarks/gpu_runner.sh).
# Run from the repo root with the wheels of fisjax's dependencies missing there in .whl:
#   device run, carry [".whl"], command "bash benchmarks/gpu_inference.sh"
set -u
source benchmarks/gpu_env.sh
set -o pipefail
timeout 40 python3 benchmarks/stacked_weights.py --n 8 --d 4096 \
  --json "$OUT/stacked_weights.json" 2>&1 | tee "$OUT/stacked_weights.log"
# fis7b's depth and dtype: does the chain copy its sliced weights out (temp ~ 1 GiB) on the GPU?
timeout 60 python3 benchmarks/stacked_weights.py --n 32 --d 4096 --dtype bfloat16 \
  --json "$OUT/stacked_weights_bf16.json" 2>&1 | tee "$OUT/stacked_weights_bf16.log"
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_dynamic_slice_fusion=true" timeout 40 python3 \
  benchmarks/stacked_weights.py --n 8 --d 4096 --json "$OUT/stacked_weights_dsf.json" 2>&1 \
  | tee "$OUT/stacked_weights_dsf.log"
timeout 480 python3 benchmarks/gpu_fis7b.py --no-train --no-pieces --chunks 1,8 --iters 20 \
  --variants xla+pallas --reference eager,compiled --compiled-chunks 1 \
  --json "$OUT/inference.json" 2>&1 | tee "$OUT/inference.log"
