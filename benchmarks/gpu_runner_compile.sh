#!/bin/bash
# One device call (<= 10 min): why the stacked-params runner of fis7b takes minutes to compile on
# a GPU (benchmarks/runner_compile.py, abstract bf16 params, both kinds of control step).
# With autotuning off the stacked (static-slice) refresh already compiled 3.4x longer (H200,
# 2026-12-24). Hypothesis: each static offset makes a layer's slice-and-matmul a kernel of its
# own; the "offsets" row (offsets passed as int32 arguments) should then compile like "plain".
#   device run, carry [".whl"], command "bash benchmarks/gpu_runner_compile.sh"
set -u
source benchmarks/gpu_env.sh
set -o pipefail
run() {  # name, XLA_FLAGS, rows
  XLA_FLAGS="$2" timeout $(( $(left) > 300 ? 300 : $(left) )) python3 benchmarks/runner_compile.py \
    --config configs/fis7b.py --config.model.text.tokenizer=byte --rows "$3" \
    --json "$OUT/runner_compile_$1.json" 2>&1 | tee "$OUT/runner_compile_$1.log"
}
run autotune0 "--xla_gpu_autotune_level=0" offsets,stacked,plain
run default "" offsets,plain,stacked
