"""SigLIP / DINOv2 towers against a float64 NumPy ViT and, when torch is installed, against
Hugging Face's SiglipVisionModel and Dinov2WithRegistersModel (issue 6 does the full-size parity
with the real converters; here tiny random towers and a direct weight mapping)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from _model_testing import fast_jit

from fisjax.models import init_rng, vit

MODEL = ml_collections.ConfigDict(dict(
    image_size=16,
    vision=dict(patch_size=8, feature_layer=-2, norm_eps=1e-6,
                siglip=dict(width=24, depth=3, heads=2, mlp_dim=48, act="gelu_tanh"),
                dino=dict(width=16, depth=3, heads=2, mlp_dim=32, num_registers=4,
                          layer_scale_init=0.5, act="gelu"))))

_erf = np.vectorize(math.erf)


def np_gelu(x, approximate):
  if approximate:
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x ** 3)))
  return 0.5 * x * (1 + _erf(x / np.sqrt(2)))


def np_layer_norm(x, p, eps=1e-6):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def np_dense(x, p):
  return x @ p["kernel"] + p["bias"]


def np_vit_block(p, x, heads, approximate, layer_scale):
  b, t, d = x.shape
  hd = d // heads
  h = np_layer_norm(x, p["norm1"])
  q, k, v = (np_dense(h, p["attn"][n]).reshape(b, t, heads, hd) for n in "qkv")
  logits = np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(hd)
  w = np.exp(logits - logits.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  a = np_dense(np.einsum("bnts,bsnh->btnh", w, v).reshape(b, t, d), p["attn"]["o"])
  x = x + (a * p["ls1"] if layer_scale else a)
  h = np_layer_norm(x, p["norm2"])
  m = np_dense(np_gelu(np_dense(h, p["mlp"]["fc1"]), approximate), p["mlp"]["fc2"])
  return x + (m * p["ls2"] if layer_scale else m)


def np_patches(images, p, patch):
  """A stride-p p x p convolution as patch flattening: images [N, H, W, 3] float."""
  n, hh, ww, _ = images.shape
  g = hh // patch
  x = images.reshape(n, g, patch, g, patch, 3).transpose(0, 1, 3, 2, 4, 5)
  x = x.reshape(n, g * g, patch * patch * 3)
  kernel = p["kernel"].reshape(patch * patch * 3, -1)  # [p, p, 3, W] in (row, col, chan) order
  return x @ kernel + p["bias"]


def np_tower(params, images, cfg, kind):
  p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
  mean, std = (vit.IMAGENET_MEAN, vit.IMAGENET_STD) if kind == "dino" else (
      vit.SIGLIP_MEAN, vit.SIGLIP_STD)
  x = (images.astype(np.float64) / 255 - np.asarray(mean)) / np.asarray(std)
  x = np_patches(x, p["patch_embed"], 8)
  n = x.shape[0]
  if kind == "dino":
    cls = np.broadcast_to(p["cls_token"] + p["pos_embed"][:, :1], (n, 1, x.shape[-1]))
    reg = np.broadcast_to(p["reg_tokens"], (n,) + p["reg_tokens"].shape[1:])
    x = np.concatenate([cls, reg, x + p["pos_embed"][:, 1:]], 1)
    prefix = 1 + reg.shape[1]
  else:
    x, prefix = x + p["pos_embed"], 0
  for i in range(cfg.depth - 1):  # feature_layer -2: the second-to-last block's output
    x = np_vit_block(p[f"block_{i}"], x, cfg.heads, cfg.act == "gelu_tanh", kind == "dino")
  return x[:, prefix:]


def _randomise(params, seed):
  """Random values everywhere (norm scales, biases, layer scales, position embeddings)."""
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map(
      lambda a: jnp.asarray(rng.normal(0, 0.3, a.shape) + (1.0 if a.ndim == 1 else 0.0),
                            jnp.float32), params)


@pytest.fixture(scope="module")
def towers():
  images = np.random.default_rng(0).integers(0, 256, (3, 16, 16, 3)).astype(np.uint8)
  out = {}
  for seed, kind in enumerate(("siglip", "dino")):
    tower = (vit.siglip_tower if kind == "siglip" else vit.dino_tower)(MODEL, jnp.float32)
    params = fast_jit(tower.init)(init_rng.init_key(jax.random.key(seed)), images)["params"]
    params = _randomise(params, seed + 10)
    apply = fast_jit(lambda p, x, t=tower: t.apply({"params": p}, x))
    out[kind] = (tower, params, apply)
  return images, out


@pytest.mark.parametrize("kind", ["siglip", "dino"])
def test_tower_matches_float64_numpy(towers, kind):
  images, t = towers
  tower, params, apply = t[kind]
  ours = np.asarray(apply(params, jnp.asarray(images)))
  ref = np_tower(params, images, MODEL.vision[kind], kind)
  assert ours.shape == (3, 4, MODEL.vision[kind].width)
  np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())


def test_only_blocks_up_to_the_feature_layer_exist(towers):
  _, t = towers
  for kind in ("siglip", "dino"):
    blocks = sorted(k for k in t[kind][1] if k.startswith("block_"))
    assert blocks == ["block_0", "block_1"]  # depth 3, feature_layer -2
  assert vit.blocks_to_run(27, -2) == 26 and vit.blocks_to_run(24, -1) == 24
  assert vit.blocks_to_run(24, 5) == 5
  with pytest.raises(ValueError, match="feature_layer=-30"):
    vit.blocks_to_run(24, -30)


def test_dino_param_layout(towers):
  _, t = towers
  shapes = jax.tree_util.tree_map(jnp.shape, t["dino"][1])
  assert shapes["pos_embed"] == (1, 1 + 4, 16)  # class + patches; registers get none
  assert shapes["cls_token"] == (1, 1, 16) and shapes["reg_tokens"] == (1, 4, 16)
  assert shapes["patch_embed"] == {"kernel": (8, 8, 3, 16), "bias": (16,)}
  assert shapes["block_0"]["ls1"] == (16,) and "ls1" not in t["siglip"][1]["block_0"]


def test_point_tokens_through_tower_blocks(towers):
  """encode_tokens = [cls + pos_0 | registers | tokens] through the same blocks (NumPy)."""
  _, t = towers
  tower, params, _ = t["dino"]
  tokens = np.random.default_rng(1).normal(size=(2, 5, 16))
  ours = np.asarray(fast_jit(lambda p, x: tower.apply({"params": p}, x,
                                                     method=vit.ViT.encode_tokens))(
                                                         params, jnp.asarray(tokens,
                                                                             jnp.float32)))
  p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
  x = np.concatenate([np.broadcast_to(p["cls_token"] + p["pos_embed"][:, :1], (2, 1, 16)),
                      np.broadcast_to(p["reg_tokens"], (2, 4, 16)), tokens], 1)
  for i in range(2):
    x = np_vit_block(p[f"block_{i}"], x, 2, False, True)
  np.testing.assert_allclose(ours, x[:, 5:], rtol=1e-5, atol=1e-5 * np.abs(x).max())


# --- Hugging Face parity (needs torch + transformers; skipped otherwise) ----------------------


def _hf_pixels(images, mean, std):
  torch = pytest.importorskip("torch")
  x = (images.astype(np.float32) / 255 - np.asarray(mean, np.float32)) / np.asarray(
      std, np.float32)
  return torch.from_numpy(x.transpose(0, 3, 1, 2).copy())


def _t(a):
  import torch
  return torch.from_numpy(np.asarray(a, np.float32).copy())


def _hf_block_state(p, prefix, names):
  """Our block params -> an HF layer state dict (Dense kernel [in, out] -> weight [out, in])."""
  sd = {}
  for ours, theirs in names.items():
    node = p
    for part in ours.split("/"):
      node = node[part]
    if isinstance(node, dict) and "kernel" in node:
      sd[f"{prefix}.{theirs}.weight"] = _t(np.asarray(node["kernel"]).T)
      sd[f"{prefix}.{theirs}.bias"] = _t(node["bias"])
    elif isinstance(node, dict):
      sd[f"{prefix}.{theirs}.weight"] = _t(node["scale"])
      sd[f"{prefix}.{theirs}.bias"] = _t(node["bias"])
    else:
      sd[f"{prefix}.{theirs}"] = _t(node)
  return sd


def test_siglip_matches_huggingface(towers):
  torch = pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  images, t = towers
  _, params, apply = t["siglip"]
  c = MODEL.vision.siglip
  hf = transformers.SiglipVisionModel(transformers.SiglipVisionConfig(
      hidden_size=c.width, intermediate_size=c.mlp_dim, num_hidden_layers=c.depth,
      num_attention_heads=c.heads, image_size=16, patch_size=8, layer_norm_eps=1e-6,
      hidden_act="gelu_pytorch_tanh")).eval()
  sd = {"embeddings.patch_embedding.weight": _t(np.asarray(
            params["patch_embed"]["kernel"]).transpose(3, 2, 0, 1)),
        "embeddings.patch_embedding.bias": _t(params["patch_embed"]["bias"]),
        "embeddings.position_embedding.weight": _t(params["pos_embed"][0])}
  names = {"norm1": "layer_norm1", "attn/q": "self_attn.q_proj", "attn/k": "self_attn.k_proj",
           "attn/v": "self_attn.v_proj", "attn/o": "self_attn.out_proj",
           "norm2": "layer_norm2", "mlp/fc1": "mlp.fc1", "mlp/fc2": "mlp.fc2"}
  for i in range(2):
    sd.update(_hf_block_state(params[f"block_{i}"], f"encoder.layers.{i}", names))
  hf_names = set(hf.state_dict())
  if not set(sd) <= hf_names:  # older transformers nest everything under vision_model.
    sd = {f"vision_model.{k}": v for k, v in sd.items()}
  assert set(sd) <= hf_names, sorted(set(sd) - hf_names)
  hf.load_state_dict(sd, strict=False)  # the unused last layer, post-norm and head stay random
  with torch.no_grad():
    ref = hf(pixel_values=_hf_pixels(images, vit.SIGLIP_MEAN, vit.SIGLIP_STD),
             output_hidden_states=True).hidden_states[-2].numpy()
  np.testing.assert_allclose(np.asarray(apply(params, jnp.asarray(images))), ref,
                             rtol=1e-5, atol=1e-5 * np.abs(ref).max())


def test_dinov2_with_registers_matches_huggingface(towers):
  torch = pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  images, t = towers
  _, params, apply = t["dino"]
  c = MODEL.vision.dino
  hf = transformers.Dinov2WithRegistersModel(transformers.Dinov2WithRegistersConfig(
      hidden_size=c.width, mlp_ratio=c.mlp_dim // c.width, num_hidden_layers=c.depth,
      num_attention_heads=c.heads, image_size=16, patch_size=8, layer_norm_eps=1e-6,
      num_register_tokens=c.num_registers, hidden_act="gelu")).eval()
  sd = {"embeddings.patch_embeddings.projection.weight": _t(np.asarray(
            params["patch_embed"]["kernel"]).transpose(3, 2, 0, 1)),
        "embeddings.patch_embeddings.projection.bias": _t(params["patch_embed"]["bias"]),
        "embeddings.position_embeddings": _t(params["pos_embed"]),
        "embeddings.cls_token": _t(params["cls_token"]),
        "embeddings.register_tokens": _t(params["reg_tokens"])}
  hf_names = {k: None for k in hf.state_dict()}
  attn = "attention.attention" if any("attention.attention.query" in k for k in hf_names) else None
  if attn:  # older transformers
    names = {"attn/q": f"{attn}.query", "attn/k": f"{attn}.key", "attn/v": f"{attn}.value",
             "attn/o": "attention.output.dense"}
  else:
    names = {"attn/q": "attention.q_proj", "attn/k": "attention.k_proj",
             "attn/v": "attention.v_proj", "attn/o": "attention.o_proj"}
  names.update({"norm1": "norm1", "norm2": "norm2", "mlp/fc1": "mlp.fc1", "mlp/fc2": "mlp.fc2",
                "ls1": "layer_scale1.lambda1", "ls2": "layer_scale2.lambda1"})
  for i in range(2):
    sd.update(_hf_block_state(params[f"block_{i}"], f"encoder.layer.{i}", names))
  unknown = [k for k in sd if k not in hf_names]
  assert not unknown, unknown
  hf.load_state_dict(sd, strict=False)
  with torch.no_grad():
    hidden = hf(pixel_values=_hf_pixels(images, vit.IMAGENET_MEAN, vit.IMAGENET_STD),
                output_hidden_states=True).hidden_states[-2].numpy()
  ref = hidden[:, 1 + c.num_registers:]
  np.testing.assert_allclose(np.asarray(apply(params, jnp.asarray(images))), ref,
                             rtol=1e-5, atol=1e-5 * np.abs(ref).max())


def test_sincos_pos_embed_init_matches_the_mae_formula():
  """``pos_embed_init="sincos2d"``: the table starts as MAE's 2D sine-cosine encoding, written out
  here per entry in float64 (row in the first half of the channels, column in the second, each
  half [sin | cos] over frequencies 10000^(-k / (W/4))); DINO's class position starts at 0."""
  grid, width = 3, 8
  ref = np.zeros((grid * grid, width))
  for i in range(grid * grid):
    for half, pos in enumerate(divmod(i, grid)):  # (row, column)
      for k in range(width // 4):
        angle = pos / 10000.0 ** (k / (width // 4))
        ref[i, half * width // 2 + k] = math.sin(angle)
        ref[i, half * width // 2 + width // 4 + k] = math.cos(angle)
  np.testing.assert_allclose(vit.sincos_2d(grid, width), ref, atol=1e-7)
  images = jnp.zeros((1, 3 * 4, 3 * 4, 3), jnp.uint8)
  for class_token in (False, True):
    tower = vit.ViT(width=width, depth=2, heads=2, mlp_dim=16, patch_size=4, image_size=12,
                    feature_layer=-1, class_token=class_token, pos_embed_init="sincos2d")
    table = np.asarray(tower.init(jax.random.key(0), images)["params"]["pos_embed"])[0]
    np.testing.assert_allclose(table[int(class_token):], ref, atol=1e-7)
    if class_token:
      np.testing.assert_array_equal(table[0], 0.0)
  bad = vit.ViT(width=width, depth=2, heads=2, mlp_dim=16, patch_size=4, image_size=12,
                pos_embed_init="sincos")
  with pytest.raises(ValueError, match=r"model.vision.pos_embed_init: expected .*'sincos'"):
    bad.init(jax.random.key(0), images)
  with pytest.raises(ValueError, match="multiple of 4"):
    vit.sincos_2d(grid, 6)
  import fisjax
  c = fisjax.load_config("tiny", {"model.vision.pos_embed_init": "sincos2d"}).model
  assert vit.siglip_tower(c, jnp.float32).pos_embed_init == "sincos2d"
  assert vit.dino_tower(c, jnp.float32).pos_embed_init == "sincos2d"
