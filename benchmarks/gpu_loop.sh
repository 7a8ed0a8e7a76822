#!/bin/bash
# One device call (<= 10 min): where gpu_fis7b.py's control loop spends the ~4 ms a step beyond
# its calls' medians (issue 31; H100 2026-12-25: 20.1 ms a step against 16.0). fis7b, chunk 1,
# no reference: the loop's rows (keys made each step / made before / one key buffer), first with
# XLA's default command buffers, then with them off. Writes loop_{default,off}.{json,log}.
# Run from the repo root with the wheels of fisjax's dependencies missing there in .whl:
#   device run, carry [".whl"], command "bash benchmarks/gpu_loop.sh"
set -u
source benchmarks/gpu_env.sh
set -o pipefail
for mode in default off; do
  flags=""
  [ "$mode" = off ] && flags="--xla_gpu_enable_command_buffer="  # empty: no command buffers
  XLA_FLAGS="${XLA_FLAGS:-} $flags" timeout 280 python3 benchmarks/gpu_fis7b.py --no-train \
    --no-pieces --no-reference --chunks 1 --iters 20 --variants xla+pallas \
    --json "$OUT/loop_$mode.json" 2>&1 | tee "$OUT/loop_$mode.log"
done
