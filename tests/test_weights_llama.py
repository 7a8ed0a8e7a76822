"""LLaMA-2 from Hugging Face checkpoints: logits parity with transformers, shards, bf16, errors.

The reference is ``transformers.LlamaForCausalLM`` (torch 2.13 CPU, float32) with random weights,
written to disk by its own ``save_pretrained`` and read back by fisjax.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from fisjax import weights
from fisjax.weights.readers import open_checkpoint

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

# (width, heads, kv_heads, mlp_dim, depth, vocab, rope_theta, eps): non-power-of-two widths, GQA.
SHAPES = [
    (48, 6, 2, 72, 2, 97, 10000.0, 1e-5),
    (72, 3, 3, 100, 3, 64, 500.0, 1e-6),
]


def max_rel_err(a, b) -> float:
  """max |a - b| / max |b| (an elementwise ratio is meaningless where b crosses zero)."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def hf_llama(width, heads, kv_heads, mlp_dim, depth, vocab, theta, eps, seed=0):
  torch.manual_seed(seed)
  cfg = transformers.LlamaConfig(
      hidden_size=width, num_attention_heads=heads, num_key_value_heads=kv_heads,
      intermediate_size=mlp_dim, num_hidden_layers=depth, vocab_size=vocab, rope_theta=theta,
      rms_norm_eps=eps, max_position_embeddings=64, tie_word_embeddings=False)
  model = transformers.LlamaForCausalLM(cfg).eval()
  with torch.no_grad():  # HF inits norms to 1: randomise them so they are tested too
    for name, p in model.named_parameters():
      if "norm" in name:
        p.copy_(1 + 0.3 * torch.randn_like(p))
  return model


@pytest.fixture(scope="module", params=SHAPES, ids=lambda s: f"w{s[0]}h{s[1]}kv{s[2]}")
def saved(request, tmp_path_factory):
  model = hf_llama(*request.param)
  path = tmp_path_factory.mktemp("llama")
  model.save_pretrained(path / "single", safe_serialization=True)
  model.save_pretrained(path / "sharded", safe_serialization=True, max_shard_size="150KB")
  return model, path


def test_logits_match_transformers(saved):
  model, path = saved
  ours, params = weights.llama_from_hf(path / "single")
  rng = np.random.default_rng(1)
  tokens = rng.integers(0, model.config.vocab_size, (2, 13))
  with torch.no_grad():
    ref = model(torch.as_tensor(tokens)).logits.numpy()
  got = np.asarray(jax.jit(ours.apply)({"params": params}, tokens))
  assert got.shape == ref.shape == (2, 13, model.config.vocab_size)
  err = max_rel_err(got, ref)
  print(f"llama {model.config.hidden_size}w: max rel err {err:.2e}")
  assert err <= 1e-4


def test_sharded_equals_single(saved):
  _, path = saved
  shards = sorted(os.listdir(path / "sharded"))
  assert "model.safetensors.index.json" in shards
  assert sum(s.endswith(".safetensors") for s in shards) >= 2
  _, single = weights.llama_from_hf(path / "single")
  _, sharded = weights.llama_from_hf(path / "sharded")
  flat_a = weights.load.flatten(single)
  flat_b = weights.load.flatten(sharded)
  assert flat_a.keys() == flat_b.keys()
  for k in flat_a:
    np.testing.assert_array_equal(np.asarray(flat_a[k]), np.asarray(flat_b[k]), err_msg=k)


def test_bfloat16_checkpoint_reads_exactly(tmp_path):
  model = hf_llama(*SHAPES[0]).to(torch.bfloat16)
  model.save_pretrained(tmp_path, safe_serialization=True)
  with open_checkpoint(tmp_path) as ckpt:
    assert ckpt.dtype("model.layers.0.mlp.up_proj.weight") == "BF16"
  for dtype in ("float32", "bfloat16"):
    _, params = weights.llama_from_hf(tmp_path, dtype=dtype)
    up = params["block_0"]["mlp"]["up"]["kernel"]
    assert up.dtype == dtype
    ref = model.model.layers[0].mlp.up_proj.weight.detach().float().numpy().T
    np.testing.assert_array_equal(np.asarray(up, np.float32), ref)  # bf16 -> f32 is exact


def _resave(src_dir, dst_dir, edit):
  """Copies a single-file HF checkpoint through ``edit(state_dict)`` (safetensors.torch)."""
  from safetensors.torch import load_file, save_file
  os.makedirs(dst_dir)
  state = load_file(os.path.join(src_dir, "model.safetensors"))
  edit(state)
  save_file(state, os.path.join(dst_dir, "model.safetensors"), metadata={"format": "pt"})
  with open(os.path.join(src_dir, "config.json")) as f:
    cfg = json.load(f)
  with open(os.path.join(dst_dir, "config.json"), "w") as f:
    json.dump(cfg, f)


def test_missing_mis_shaped_and_unexpected_keys_are_named(saved, tmp_path):
  model, path = saved
  cfg = model.config
  hd = cfg.hidden_size // cfg.num_attention_heads

  def drop(state):
    del state["model.layers.1.mlp.up_proj.weight"]
  _resave(path / "single", tmp_path / "missing", drop)
  with pytest.raises(weights.CheckpointMismatch) as e:
    weights.llama_from_hf(tmp_path / "missing")
  msg = str(e.value)
  assert "'block_1/mlp/up/kernel'" in msg and "model.layers.1.mlp.up_proj.weight" in msg
  assert f"[{cfg.hidden_size}, {cfg.intermediate_size}]" in msg

  def reshape(state):  # k_proj as if kv_heads were 1
    state["model.layers.0.self_attn.k_proj.weight"] = torch.zeros(hd, cfg.hidden_size)
  _resave(path / "single", tmp_path / "shape", reshape)
  with pytest.raises(weights.CheckpointMismatch) as e:
    weights.llama_from_hf(tmp_path / "shape")
  msg = str(e.value)
  kv = cfg.num_key_value_heads * hd
  assert "'model.layers.0.self_attn.k_proj.weight' is " f"[{hd}, {cfg.hidden_size}]" in msg
  assert f"needs [{kv}, {cfg.hidden_size}]" in msg and "block_0/attn/k/kernel" in msg

  def extra(state):
    state["model.layers.0.self_attn.extra.weight"] = torch.zeros(3)
  _resave(path / "single", tmp_path / "extra", extra)
  with pytest.raises(weights.CheckpointMismatch, match=r"unexpected.*extra\.weight' \[3\]"):
    weights.llama_from_hf(tmp_path / "extra")
  abstract = jax.eval_shape(lambda: weights.llama_from_hf(path / "single")[1])
  with pytest.warns(UserWarning, match="1 unexpected checkpoint keys ignored"):
    flat, report = weights.convert_checkpoint(tmp_path / "extra", abstract, layout="llama_hf",
                                              root="", allow_unexpected=True)
  assert len(report.unexpected) == 1 and len(flat) == len(weights.load.flatten(abstract))
