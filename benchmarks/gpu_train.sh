#!/bin/bash
# One device call (<= 10 min) of a GPU training measurement, writing a log and JSON to $OUT.
# The 7B state alone takes minutes to make and compile, so each call runs one part:
#   lora32: the full fis7b (32 blocks) train step under frozen vision + LoRA r=32 + remat + bf16
#           frozen leaves, really run: step time, MFU by formula, the device's peak memory;
#   depth8: the depth-8 full fine-tuning step with remat at batch 16 (MFU, issue 31);
#   memory: fis7b's train-step memory as XLA:GPU plans it (benchmarks/train_memory.py).
# Run from the repo root with the wheels of fisjax's dependencies missing there in .whl:
#   device run, carry [".whl"], command "bash benchmarks/gpu_train.sh lora32"
set -u
PART=${1:?"usage: gpu_train.sh lora32|depth8|memory"}
source benchmarks/gpu_env.sh
set -o pipefail
case "$PART" in
  lora32)
    timeout 560 python3 benchmarks/gpu_fis7b.py --no-inference --no-reference --train-depth 32 \
      --train-batches 8 --train-steps 3 --train-set model.lora.rank=32 \
      --train-set "train.freeze=('^vision/',)" --train-set train.remat=block \
      --train-set train.frozen_param_dtype=bfloat16 --json "$OUT/train_lora32.json" \
      2>&1 | tee "$OUT/train_lora32.log" ;;
  depth8)
    timeout 560 python3 benchmarks/gpu_fis7b.py --no-inference --no-reference --train-depth 8 \
      --train-batches 16 --train-steps 4 --train-set train.remat=block \
      --json "$OUT/train_depth8_remat.json" 2>&1 | tee "$OUT/train_depth8_remat.log" ;;
  memory)
    timeout 560 python3 benchmarks/train_memory.py --settings lora32_bf16base,lora32 \
      --remat block --batches 8 2>&1 | tee "$OUT/train_memory.log" ;;
  *) echo "gpu_train.sh: expected lora32, depth8 or memory, got $PART" >&2; exit 2 ;;
esac
