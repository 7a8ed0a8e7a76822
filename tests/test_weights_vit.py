"""SigLIP and DINOv2 towers from HF and timm checkpoints: every block's hidden states vs the
reference implementations (torch 2.13 CPU, float32), position-embedding resizing, key variants.

References: ``transformers.SiglipVisionModel``, ``Dinov2Model``, ``Dinov2WithRegistersModel``
and timm's ``vit_so400m_patch14_siglip_224`` / ``vit_large_patch14_reg4_dinov2`` at tiny sizes,
each saved to safetensors by its own library's state dict.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fisjax import weights
from fisjax.models import vit
from fisjax.weights import posembed

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
from safetensors.torch import save_file  # noqa: E402  (after the torch skip)


def max_rel_err(a, b) -> float:
  """max |a - b| / max |b|."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def images(n, size, seed=0):
  return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def pixel_values(imgs, mean, std):
  """What the fisjax tower computes from uint8 before its patch embedding, as NCHW float32."""
  x = imgs.astype(np.float32) / np.float32(255.0)
  x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
  return torch.as_tensor(x.transpose(0, 3, 1, 2).copy())


def randomise(model, scale=0.3):
  """Random norms, biases and LayerScales (the libraries init them to constants)."""
  torch.manual_seed(1)
  with torch.no_grad():
    for name, p in model.named_parameters():
      if any(s in name for s in ("norm", "layer_scale", "ls1", "ls2", "lambda1", "gamma")):
        p.copy_(1 + scale * torch.randn_like(p) if "norm" in name and "weight" in name
                else scale * torch.randn_like(p))
      elif name.endswith("bias"):
        p.copy_(scale * torch.randn_like(p))
  return model


def fisjax_hidden(tower: vit.ViT, params, imgs):
  """Every block's output [N, T, W] (prefix tokens included) and the tower's features."""
  feats, state = jax.jit(lambda p, x: tower.apply(
      {"params": p}, x, capture_intermediates=True, mutable=["intermediates"]))(params, imgs)
  inter = state["intermediates"]
  return [np.asarray(inter[f"block_{i}"]["__call__"][0]) for i in range(tower.depth)], feats


def convert(path, tower, layout):
  abstract = jax.eval_shape(lambda: tower.init(jax.random.key(0), jnp.zeros(
      (1, tower.image_size, tower.image_size, 3), jnp.uint8)))["params"]
  flat, report = weights.convert_checkpoint(path, abstract, layout=layout, root="")
  return weights.load.unflatten(flat), report


def compare(ref_hidden, tower, params, imgs, label):
  """HF-style hidden states (embeddings + one per block) vs fisjax, block by block."""
  ours, feats = fisjax_hidden(tower, params, imgs)
  assert len(ref_hidden) == tower.depth + 1
  errs = [max_rel_err(o, r.detach().numpy()) for o, r in zip(ours, ref_hidden[1:])]
  np.testing.assert_allclose(np.asarray(feats), ours[-1][:, tower.num_prefix:], rtol=0, atol=0)
  print(f"{label}: max rel err per block {[f'{e:.1e}' for e in errs]}")
  assert max(errs) <= 1e-4, errs
  return max(errs)


# ------------------------------------------------------------------------------------------------
# (width, heads, mlp_dim, depth, patch, image): non-power-of-two widths and head counts.
SIGLIP = [(48, 3, 72, 2, 4, 16), (72, 6, 100, 3, 7, 28)]


@pytest.mark.parametrize("shape", SIGLIP, ids=lambda s: f"w{s[0]}h{s[1]}")
def test_hf_siglip_hidden_states(shape, tmp_path):
  w, h, m, d, p, s = shape
  torch.manual_seed(0)
  ref = randomise(transformers.SiglipVisionModel(transformers.SiglipVisionConfig(
      hidden_size=w, num_attention_heads=h, intermediate_size=m, num_hidden_layers=d,
      patch_size=p, image_size=s, layer_norm_eps=1e-6)).eval())
  ref.save_pretrained(tmp_path, safe_serialization=True)
  tower = vit.ViT(width=w, depth=d, heads=h, mlp_dim=m, patch_size=p, image_size=s,
                  feature_layer=-1, act="gelu_tanh", class_token=False)
  params, report = convert(tmp_path, tower, "siglip_hf")
  assert any("post_layernorm" in k for k in report.skipped)  # the final norm and head: unused
  imgs = images(2, s)
  with torch.no_grad():
    out = ref(pixel_values(imgs, vit.SIGLIP_MEAN, vit.SIGLIP_STD), output_hidden_states=True)
  compare(out.hidden_states, tower, params, imgs, f"hf siglip w{w}")
  # The Hub's SigLIP checkpoints are whole SiglipModels: "vision_model." keys and a text tower.
  state = {("vision_model." + k if not k.startswith("vision_model.") else k): v.contiguous()
           for k, v in ref.state_dict().items()}
  state |= {"text_model.embeddings.token_embedding.weight": torch.zeros(5, w),
            "logit_scale": torch.zeros(1)}
  save_file(state, str(tmp_path / "siglip_model.safetensors"))
  full, report = convert(tmp_path / "siglip_model.safetensors", tower, None)
  assert report.layout == ["siglip_hf"] and "SigLIP's text tower" in report.skipped.values()
  jax.tree.map(np.testing.assert_array_equal, full, params)


# (width, heads, mlp_ratio, depth, patch, image, registers)
DINO = [(48, 3, 2, 2, 4, 16, 4), (72, 6, 3, 3, 7, 28, 2)]


@pytest.mark.parametrize("shape", DINO, ids=lambda s: f"w{s[0]}h{s[1]}r{s[6]}")
def test_hf_dinov2_with_registers_hidden_states(shape, tmp_path):
  w, h, r, d, p, s, regs = shape
  torch.manual_seed(0)
  ref = randomise(transformers.Dinov2WithRegistersModel(transformers.Dinov2WithRegistersConfig(
      hidden_size=w, num_attention_heads=h, mlp_ratio=r, num_hidden_layers=d, patch_size=p,
      image_size=s, num_register_tokens=regs, layer_norm_eps=1e-6)).eval())
  with torch.no_grad():  # HF inits registers and the class token to zeros / tiny values
    ref.embeddings.register_tokens.normal_()
    ref.embeddings.cls_token.normal_()
  ref.save_pretrained(tmp_path, safe_serialization=True)
  tower = vit.ViT(width=w, depth=d, heads=h, mlp_dim=w * r, patch_size=p, image_size=s,
                  feature_layer=-1, act="gelu", class_token=True, num_registers=regs,
                  layer_scale_init=1.0, mean=vit.IMAGENET_MEAN, std=vit.IMAGENET_STD)
  params, report = convert(tmp_path, tower, "dinov2_hf")
  assert "embeddings.mask_token" in report.skipped
  imgs = images(2, s)
  with torch.no_grad():
    out = ref(pixel_values(imgs, vit.IMAGENET_MEAN, vit.IMAGENET_STD), output_hidden_states=True)
  compare(out.hidden_states, tower, params, imgs, f"hf dinov2-reg w{w}")


def test_hf_dinov2_plain_and_transformers4_key_names(tmp_path):
  """``Dinov2Model`` (no registers), saved with the key names of the Hub's checkpoints too."""
  w, h, d, p, s = 48, 6, 2, 4, 16
  torch.manual_seed(0)
  ref = randomise(transformers.Dinov2Model(transformers.Dinov2Config(
      hidden_size=w, num_attention_heads=h, mlp_ratio=2, num_hidden_layers=d, patch_size=p,
      image_size=s)).eval())
  ref.save_pretrained(tmp_path / "v5", safe_serialization=True)
  old = {"attention.q_proj": "attention.attention.query", "attention.k_proj":
         "attention.attention.key", "attention.v_proj": "attention.attention.value",
         "attention.o_proj": "attention.output.dense"}
  state = {}
  for k, v in ref.state_dict().items():
    for new, was in old.items():
      k = k.replace(new, was)
    state[k] = v.contiguous()
  assert any("attention.attention.query" in k for k in state)
  (tmp_path / "v4").mkdir()
  save_file(state, str(tmp_path / "v4" / "model.safetensors"))
  tower = vit.ViT(width=w, depth=d, heads=h, mlp_dim=2 * w, patch_size=p, image_size=s,
                  feature_layer=-1, act="gelu", class_token=True, layer_scale_init=1.0,
                  mean=vit.IMAGENET_MEAN, std=vit.IMAGENET_STD)
  params, _ = convert(tmp_path / "v5", tower, "dinov2_hf")
  params4, _ = convert(tmp_path / "v4", tower, None)  # layout detected from the keys
  jax.tree.map(np.testing.assert_array_equal, params, params4)
  imgs = images(2, s)
  with torch.no_grad():
    out = ref(pixel_values(imgs, vit.IMAGENET_MEAN, vit.IMAGENET_STD), output_hidden_states=True)
  compare(out.hidden_states, tower, params, imgs, "hf dinov2 w48")


@pytest.mark.parametrize("which", ["siglip", "dino_reg", "dino"])
def test_hf_pos_embed_resized_like_interpolate_pos_encoding(which, tmp_path):
  """A 16 px checkpoint run at 24 px: HF interpolates at run time, fisjax at load time.

  ``SiglipVisionModel`` and ``Dinov2Model`` resample without antialiasing,
  ``Dinov2WithRegistersModel`` with it.
  """
  w, h, d, p, s, s_new = 48, 3, 2, 4, 16, 24
  torch.manual_seed(0)
  if which == "siglip":
    ref = transformers.SiglipVisionModel(transformers.SiglipVisionConfig(
        hidden_size=w, num_attention_heads=h, intermediate_size=72, num_hidden_layers=d,
        patch_size=p, image_size=s)).eval()
    kw = dict(act="gelu_tanh", mlp_dim=72)
    mean, std, run = vit.SIGLIP_MEAN, vit.SIGLIP_STD, dict(interpolate_pos_encoding=True)
  else:
    regs = 4 if which == "dino_reg" else 0
    cls = transformers.Dinov2WithRegistersModel if regs else transformers.Dinov2Model
    cfg = (transformers.Dinov2WithRegistersConfig(num_register_tokens=regs) if regs
           else transformers.Dinov2Config())
    cfg.update(dict(hidden_size=w, num_attention_heads=h, mlp_ratio=2, num_hidden_layers=d,
                    patch_size=p, image_size=s))
    ref = cls(cfg).eval()
    kw = dict(act="gelu", mlp_dim=96, class_token=True, num_registers=regs, layer_scale_init=1.0)
    mean, std, run = vit.IMAGENET_MEAN, vit.IMAGENET_STD, {}
  randomise(ref)
  ref.save_pretrained(tmp_path, safe_serialization=True)
  tower = vit.ViT(width=w, depth=d, heads=h, patch_size=p, image_size=s_new, feature_layer=-1,
                  mean=mean, std=std, **kw)
  params, report = convert(tmp_path, tower, None)
  assert report.resized == ["pos_embed: [1, 17, 48] -> [1, 37, 48]" if which != "siglip"
                            else "pos_embed: [16, 48] -> [1, 36, 48]"]
  imgs = images(2, s_new)
  with torch.no_grad():
    out = ref(pixel_values(imgs, mean, std), output_hidden_states=True, **run)
  compare(out.hidden_states, tower, params, imgs, f"hf {which} resized 16->24 px")


@pytest.mark.parametrize("method", ["plain", "antialias"])
@pytest.mark.parametrize("sizes", [(4, 6), (6, 4), (16, 9), (3, 11)])
def test_bicubic_matrix_equals_torch_interpolate(method, sizes):
  """Bicubic without antialias (a = -0.75) and with it (PIL's a = -0.5)."""
  import torch.nn.functional as F
  g_in, g_out = sizes
  x = np.random.default_rng(0).normal(size=(1, 5, g_in, g_in))
  ref = F.interpolate(torch.as_tensor(x), size=(g_out, g_out), mode="bicubic",
                      align_corners=False, antialias=method == "antialias").numpy()
  pos = np.concatenate([np.ones((1, 1, 5)), x[0].reshape(5, -1).T[None]], axis=1)
  got = posembed.resize_pos_embed(pos, 1, g_out, method)
  np.testing.assert_array_equal(got[:, :1], pos[:, :1])
  np.testing.assert_allclose(got[0, 1:].T.reshape(1, 5, g_out, g_out), ref, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# timm.

@pytest.fixture(scope="module")
def timm():
  return pytest.importorskip("timm")


def timm_hidden(model, x):
  """timm's forward_features, block by block: patch_embed, _pos_embed, norm_pre, blocks."""
  h = model.norm_pre(model.patch_drop(model._pos_embed(model.patch_embed(x))))
  hidden = [h]
  for blk in model.blocks:
    h = blk(h)
    hidden.append(h)
  return hidden


TIMM = [("vit_so400m_patch14_siglip_224", 48, 3, 1.5, 2, 4, 16),
        ("vit_so400m_patch14_siglip_224", 72, 6, 2.0, 3, 7, 28),
        ("vit_large_patch14_reg4_dinov2", 48, 3, 2.0, 2, 4, 16),
        ("vit_large_patch14_reg4_dinov2", 72, 6, 3.0, 3, 7, 28)]


@pytest.mark.parametrize("spec", TIMM, ids=lambda s: f"{s[0].split('_')[1]}-w{s[1]}")
def test_timm_vit_hidden_states(spec, timm, tmp_path):
  name, w, h, r, d, p, s = spec
  dino = "dinov2" in name
  torch.manual_seed(0)
  ref = randomise(timm.create_model(name, pretrained=False, num_classes=0, img_size=s,
                                    patch_size=p, embed_dim=w, depth=d, num_heads=h,
                                    mlp_ratio=r)).eval()
  if dino:
    with torch.no_grad():
      ref.cls_token.normal_()
      ref.reg_token.normal_()
  path = str(tmp_path / "timm.safetensors")
  save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, path)
  tower = vit.ViT(width=w, depth=d, heads=h, mlp_dim=int(w * r), patch_size=p, image_size=s,
                  feature_layer=-1, act="gelu", class_token=dino, num_registers=4 * dino,
                  layer_scale_init=1.0 if dino else None,
                  mean=vit.IMAGENET_MEAN if dino else vit.SIGLIP_MEAN,
                  std=vit.IMAGENET_STD if dino else vit.SIGLIP_STD)
  params, report = convert(path, tower, None)
  assert report.layout == ["timm_vit"]
  if dino:  # timm folds the class position into cls_token: fisjax's class position is zero
    np.testing.assert_array_equal(np.asarray(params["pos_embed"][0, 0]), 0)
  else:
    assert any(k.startswith("attn_pool.") for k in report.skipped)
  imgs = images(2, s)
  mean, std = (vit.IMAGENET_MEAN, vit.IMAGENET_STD) if dino else (vit.SIGLIP_MEAN, vit.SIGLIP_STD)
  with torch.no_grad():
    hidden = timm_hidden(ref, pixel_values(imgs, mean, std))
  compare(hidden, tower, params, imgs, f"timm {name} w{w}")


@pytest.mark.parametrize("name", ["vit_so400m_patch14_siglip_224", "vit_large_patch14_reg4_dinov2"])
def test_timm_pos_embed_resized_like_timm(name, timm, tmp_path):
  """A 16 px timm checkpoint at 24 px: timm's dynamic_img_size resampling vs fisjax's at load."""
  dino = "dinov2" in name
  w, h, d, p, s, s_new = 48, 3, 2, 4, 16, 24
  torch.manual_seed(0)
  ref = randomise(timm.create_model(name, pretrained=False, num_classes=0, img_size=s,
                                    patch_size=p, embed_dim=w, depth=d, num_heads=h,
                                    mlp_ratio=2.0, dynamic_img_size=True)).eval()
  path = str(tmp_path / "timm.safetensors")
  save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, path)
  mean, std = (vit.IMAGENET_MEAN, vit.IMAGENET_STD) if dino else (vit.SIGLIP_MEAN, vit.SIGLIP_STD)
  tower = vit.ViT(width=w, depth=d, heads=h, mlp_dim=96, patch_size=p, image_size=s_new,
                  feature_layer=-1, act="gelu", class_token=dino, num_registers=4 * dino,
                  layer_scale_init=1.0 if dino else None, mean=mean, std=std)
  params, report = convert(path, tower, None)
  assert report.resized == [f"pos_embed: [1, 16, 48] -> [1, {36 + dino}, 48]"]
  imgs = images(2, s_new)
  with torch.no_grad():
    hidden = timm_hidden(ref, pixel_values(imgs, mean, std))
  compare(hidden, tower, params, imgs, f"timm {name} resized 16->24 px")
