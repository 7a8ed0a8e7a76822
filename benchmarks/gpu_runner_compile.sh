#!/bin/bash
# One device call (<= 10 min): why the stacked-params runner of fis7b takes minutes to compile on
# a GPU (benchmarks/runner_compile.py, abstract bf16 params, both kinds of control step).
# Hypothesis: XLA:GPU autotunes each matmul fused with its static slice of a stack separately
# (the slice's offset makes every layer's fusion unique), where the plain program's repeated
# layers share one autotuned kernel per shape. With autotuning off the two compiles should be
# level; with it on, the stacked one minutes longer.
#   device run, carry [".whl"], command "bash benchmarks/gpu_runner_compile.sh"
set -u
source benchmarks/gpu_env.sh
set -o pipefail
T0=$(date +%s)
left() { echo $(( ${END_S:-570} - $(date +%s) + T0 )); }
run() {  # name, XLA_FLAGS, rows
  XLA_FLAGS="$2" timeout $(( $(left) > 300 ? 300 : $(left) )) python3 benchmarks/runner_compile.py \
    --config configs/fis7b.py --config.model.text.tokenizer=byte --rows "$3" \
    --json "$OUT/runner_compile_$1.json" 2>&1 | tee "$OUT/runner_compile_$1.log"
}
run autotune0 "--xla_gpu_autotune_level=0" stacked,plain
run default "" plain,stacked
