#!/bin/bash
# One device call (<= 10 min): fis7b through the product's control loop and server, bf16 params:
#   1. Runner.act back to back: sync 1:4 with the stacked matrices read at offsets (their
#      refresh compiled in 17 s against 14 s plain on an H100, with 7.8 GiB of temp memory),
#      then sync 1:1, sync 1:4, async 1:4
#      (benchmarks/control_frequency.py);
#   2. the policy server's added latency over the in-process call (benchmarks/serve_latency.py),
#      in the time left.
# Run from the repo root with the wheels of fisjax's dependencies missing there in .whl
# (the sim's, tfds', websockets and msgpack for the server):
#   device run, carry [".whl"], command "bash benchmarks/gpu_runner.sh"
set -u
source benchmarks/gpu_env.sh
set -o pipefail
# Two processes, each with its own time: on the H200 (2026-12-24) a row's compile took ~60 s
# and the stacked (static slices) row had not finished 270 s after it started; the offsets row,
# which compiles like the plain one, goes first beside its plain twin.
timeout 300 python3 benchmarks/control_frequency.py --config configs/fis7b.py \
  --config.model.text.tokenizer=byte --params_dtype bfloat16 --steps 40 --repeats 3 \
  --rows offsets,sync 2>&1 | tee "$OUT/control_frequency_offsets.log"
timeout $(( $(left) > 230 ? 230 : $(left) )) python3 benchmarks/control_frequency.py \
  --config configs/fis7b.py --config.model.text.tokenizer=byte --params_dtype bfloat16 \
  --steps 40 --repeats 3 --rows sync1,sync,async 2>&1 | tee "$OUT/control_frequency.log"
[ "$(left)" -gt 60 ] && timeout $(left) python3 benchmarks/serve_latency.py \
  --config configs/fis7b.py --config.model.text.tokenizer=byte --requests 200 2>&1 \
  | tee "$OUT/serve.log"
