"""On 8 (forced host) devices with mesh data=4, fsdp=2, the train step gives the single-device
loss and params, parameters and their Adam moments are really sharded, gradient accumulation
equals the full batch, LoRA with frozen base weights and a frozen head does too, bf16 compute
keeps float32 master weights, and a checkpoint written on one mesh resumes on another."""

import json
import os
import subprocess
import sys

import pytest
import training_toy as toy

CHILD = r"""
import json, os, sys
sys.path[:0] = [sys.argv[1], os.path.join(sys.argv[1], "tests")]
import training_toy as toy  # imports fisjax first: it appends its XLA flag to ours
import jax, numpy as np
from fisjax.training import sharding, train_step, trainer

assert jax.device_count() == 8, jax.devices()
out = {"xla_flags": os.environ["XLA_FLAGS"]}

def run(config, mesh, batches, loss_fn=toy.loss_fn):
  training = train_step.make_training(config, toy.init_fn, loss_fn, mesh)
  state = training.init(jax.random.PRNGKey(0))
  losses = []
  for b in batches:
    state, metrics = training.step(state, sharding.make_global_batch(b, mesh))
    losses.append(float(metrics["loss"]))
  return state, losses

def max_diff(a, b):
  return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))

config = toy.toy_config(steps=4)
loader = toy.ToyLoader(config.data.batch_size)
batches = [loader.make(i) for i in range(4)]
mesh1 = sharding.make_mesh({"data": 1, "fsdp": 1}, devices=jax.devices()[:1])
mesh8 = sharding.make_mesh({"data": 4, "fsdp": 2})
s1, l1 = run(config, mesh1, batches[:2])
s8, l8 = run(config, mesh8, batches[:2])
out["loss_diff"] = max(abs(a - b) for a, b in zip(l1, l8))
out["param_diff"] = max_diff(s1["params"], s8["params"])
out["opt_state_diff"] = max_diff(s1["opt_state"], s8["opt_state"])

def shard_info(x):
  return {"shape": list(x.shape), "shard": list(x.sharding.shard_shape(x.shape)),
          "spec": str(x.sharding.spec), "devices": len(x.sharding.device_set)}
adam = [s for s in jax.tree.leaves(s8["opt_state"], is_leaf=lambda s: hasattr(s, "mu"))
        if hasattr(s, "mu")][0]
out["kernel"] = shard_info(s8["params"]["dense_0"]["kernel"])
out["kernel_mu"] = shard_info(adam.mu["dense_0"]["kernel"])
out["small_bias"] = shard_info(s8["params"]["dense_1"]["bias"])

# Gradient accumulation (2 micro-batches) on 8 devices == one full batch on 1 device; without
# input noise, whose draw depends on the micro-batch.
no_noise = lambda p, mc, b, rng: toy.loss_fn(p, mc, b, None)
r1, _ = run(config, mesh1, batches[:2], no_noise)
acc_config = toy.toy_config(steps=4, grad_accum_steps=2)
r8, _ = run(acc_config, mesh8, batches[:2], no_noise)
out["accum_param_diff"] = max_diff(r1["params"], r8["params"])

# bf16 compute, float32 master weights.
bf_config = toy.toy_config(steps=4)
bf_config.model.dtype = "bfloat16"
sb, lb = run(bf_config, mesh8, batches[:2])
out["bf16_param_dtypes"] = sorted({str(x.dtype) for x in jax.tree.leaves(sb["params"])})
out["bf16_loss_rel"] = abs(lb[0] - l1[0]) / abs(l1[0])
out["bf16_vs_f32_param_diff"] = max_diff(sb["params"], s1["params"])

# LoRA on a tiny LLaMA (base frozen) with a frozen head: 8 devices == 1 device, and the
# adapters are sharded like any parameter.
import test_training_finetune as ft
lm_cfg = ft.lm_config(freeze=("^head/",), fsdp_min_size=32)
with lm_cfg.unlocked():
  lm_cfg.model.lora.rank, lm_cfg.model.lora.targets = 2, ("q", "v", "gate", "down")
lm_batches = ft.lm_batches(2, batch=8)
def run_lm(mesh):
  training = train_step.make_training(lm_cfg, ft.lm_init, ft.lm_loss, mesh)
  state = training.init(jax.random.PRNGKey(0))
  start = jax.device_get(state["params"])
  losses = []
  for b in lm_batches:
    state, metrics = training.step(state, sharding.make_global_batch(b, mesh))
    losses.append(float(metrics["loss"]))
  return start, state, losses
lm_start, lm1, ll1 = run_lm(mesh1)
_, lm8, ll8 = run_lm(mesh8)
out["lora_loss_diff"] = max(abs(a - b) for a, b in zip(ll1, ll8))
out["lora_param_diff"] = max_diff(lm1["params"], lm8["params"])
out["lora_opt_state_diff"] = max_diff(lm1["opt_state"], lm8["opt_state"])
out["lora_a"] = shard_info(lm8["params"]["lora"]["llm"]["block_0"]["attn"]["q"]["a"])
out["lora_frozen_moved"] = max_diff({k: v for k, v in lm8["params"].items() if k != "lora"},
                                    {k: v for k, v in lm_start.items() if k != "lora"})
out["lora_adapter_moved"] = max_diff(lm8["params"]["lora"], lm_start["lora"])
out["lora_moment_leaves"] = len(jax.tree.leaves(ft.moments(lm8["opt_state"])[0]))

# The trainer: 2 steps on data=4 x fsdp=2, resumed on data=2 x fsdp=4 to 4 steps, equals 4
# steps on one device.
workdir = sys.argv[2]
config.train.mesh.data, config.train.mesh.fsdp = 4, 2
trainer.train(config, workdir, init_fn=toy.init_fn, loss_fn=toy.loss_fn,
              loader=toy.ToyLoader(16), until_step=2, progress=False)
config.train.mesh.data, config.train.mesh.fsdp = 2, 4
resumed = trainer.train(config, workdir, init_fn=toy.init_fn, loss_fn=toy.loss_fn,
                        loader=toy.ToyLoader(16), progress=False)
ref4, _ = run(config, mesh1, batches)
out["resumed_start"] = resumed["start_step"]
out["resharded_kernel"] = shard_info(resumed["state"]["params"]["dense_0"]["kernel"])
out["reshard_resume_param_diff"] = max_diff(resumed["state"]["params"], ref4["params"])
print("RESULT " + json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_step_equals_single_device(tmp_path):
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8")
  proc = subprocess.run([sys.executable, "-c", CHILD, toy.ROOT, str(tmp_path / "run")],
                        env=env, capture_output=True, text=True, timeout=400)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
  out = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])

  assert out["xla_flags"].split() == ["--xla_force_host_platform_device_count=8",
                                      "--xla_cpu_use_fusion_emitters=false"]
  assert out["loss_diff"] <= 1e-5
  assert out["param_diff"] <= 1e-5 and out["opt_state_diff"] <= 1e-5
  # dense_0/kernel [8, 64]: 512 elements >= fsdp_min_size=64, its 64 split over fsdp=2.
  assert out["kernel"] == {"shape": [8, 64], "shard": [8, 32], "spec": "P(None, 'fsdp')",
                           "devices": 8}
  assert out["kernel_mu"] == out["kernel"]  # Adam's moment follows its parameter
  assert out["small_bias"]["shard"] == out["small_bias"]["shape"] == [4]  # below the threshold
  assert out["accum_param_diff"] <= 1e-5
  assert out["bf16_param_dtypes"] == ["float32"]
  assert out["bf16_loss_rel"] < 2e-2  # bf16 rounding, not a different computation
  assert 0 < out["bf16_vs_f32_param_diff"] < 1e-2  # ... and it really computed in bf16
  assert out["lora_loss_diff"] <= 1e-5
  assert out["lora_param_diff"] <= 1e-5 and out["lora_opt_state_diff"] <= 1e-5
  # lora a [16, 2] of block 0's q: 32 elements >= fsdp_min_size=32, its 16 split over fsdp=2.
  assert out["lora_a"] == {"shape": [16, 2], "shard": [8, 2], "spec": "P('fsdp', None)",
                           "devices": 8}
  assert out["lora_frozen_moved"] == 0.0 and out["lora_adapter_moved"] > 0
  assert out["lora_moment_leaves"] == 2 * 4 * 2  # a and b of 4 targets in 2 blocks; no others
  assert out["resumed_start"] == 2
  assert out["resharded_kernel"]["shard"] == [8, 16]  # restored straight into fsdp=4
  assert out["reshard_resume_param_diff"] <= 1e-5
