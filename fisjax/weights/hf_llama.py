"""A standalone fisjax LLaMA from a Hugging Face ``LlamaForCausalLM`` directory (parity checks).

::

    model, params = fisjax.weights.llama_from_hf("/ckpt/Llama-2-7b-hf")
    logits = model.apply({"params": params}, tokens)   # [B, L] int32 -> [B, L, V] float32
"""

from __future__ import annotations

import json
import os

import ml_collections


def llm_config_from_hf(hf: dict) -> ml_collections.ConfigDict:
  """``config.model.llm`` fields from a ``LlamaConfig`` dict (``config.json``).

  Raises:
    ValueError: a LLaMA variant fisjax does not implement (RoPE scaling, a head dim other than
      width / heads, biases, an activation other than SiLU).
  """
  hf = hf.get("text_config", hf)
  if hf.get("model_type", "llama") != "llama":
    raise ValueError(f"config.json: expected model_type 'llama', got {hf.get('model_type')!r}")
  width, heads = int(hf["hidden_size"]), int(hf["num_attention_heads"])
  head_dim = hf.get("head_dim") or width // heads
  rope = hf.get("rope_parameters") or {}
  scaling = hf.get("rope_scaling") or {}
  rope_type = rope.get("rope_type", scaling.get("rope_type", scaling.get("type", "default")))
  problems = []
  if head_dim * heads != width:
    problems.append(f"head_dim={head_dim} with hidden_size={width}, num_attention_heads={heads} "
                    "(fisjax uses head_dim = width / heads)")
  if rope_type != "default":
    problems.append(f"RoPE scaling {rope_type!r} (fisjax implements plain RoPE, as LLaMA-2)")
  if hf.get("attention_bias") or hf.get("mlp_bias"):
    problems.append("attention_bias / mlp_bias (LLaMA-2 has no biases)")
  if hf.get("hidden_act", "silu") != "silu":
    problems.append(f"hidden_act={hf['hidden_act']!r} (SwiGLU uses silu)")
  if problems:
    raise ValueError("config.json: unsupported LLaMA variant: " + "; ".join(problems))
  return ml_collections.ConfigDict(dict(
      vocab_size=int(hf["vocab_size"]),
      width=width,
      depth=int(hf["num_hidden_layers"]),
      heads=heads,
      kv_heads=int(hf.get("num_key_value_heads") or heads),
      mlp_dim=int(hf["intermediate_size"]),
      rope_theta=float(rope.get("rope_theta", hf.get("rope_theta", 10000.0))),
      norm_eps=float(hf.get("rms_norm_eps", 1e-6)),
      max_seq_len=int(hf.get("max_position_embeddings", 4096)),
  ))


def llama_from_hf(directory: str | os.PathLike, dtype: str = "float32",
                  compute_dtype: str = "float32"):
  """The LLaMA of a HF checkpoint directory (``config.json`` + safetensors) as a fisjax module.

  Args:
    directory: holds ``config.json`` and ``model.safetensors`` (or shards and their index).
    dtype: dtype of the returned params (``"float32"`` or ``"bfloat16"``).
    compute_dtype: the module's activation dtype.

  Returns:
    ``(model, params)``: a ``fisjax.models.llama.Llama`` and its params (JAX arrays), so that
    ``model.apply({"params": params}, tokens)`` gives ``[B, L, V]`` float32 logits.
  """
  import jax  # noqa: PLC0415
  import jax.numpy as jnp  # noqa: PLC0415

  from fisjax.models import layers, llama  # noqa: PLC0415
  from fisjax.weights.load import convert_checkpoint, unflatten  # noqa: PLC0415

  directory = os.fspath(directory)
  config_path = os.path.join(directory, "config.json")
  if not os.path.isfile(config_path):
    raise FileNotFoundError(f"{directory}: no config.json (the LlamaConfig of the checkpoint)")
  with open(config_path) as f:
    cfg = llm_config_from_hf(json.load(f))
  model = llama.Llama(cfg, layers.compute_dtype(compute_dtype))
  tokens = jnp.zeros((1, 1), jnp.int32)
  abstract = jax.eval_shape(lambda: model.init(jax.random.key(0), tokens))["params"]
  flat, _ = convert_checkpoint(directory, abstract, layout="llama_hf", root="", dtype=dtype)
  return model, jax.tree.map(jnp.asarray, unflatten(flat))
