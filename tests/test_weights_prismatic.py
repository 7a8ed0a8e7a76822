"""A fake OpenVLA-7B / Prismatic checkpoint at tiny sizes, with the real key names, into FiS.

The checkpoint is built from the real pieces OpenVLA's ``modeling_prismatic.py`` is made of:
timm's ``vit_large_patch14_reg4_dinov2`` as ``vision_backbone.featurizer`` (its LayerScale
``gamma`` renamed ``scale_factor``, as OpenVLA's HF code patches it), timm's
``vit_so400m_patch14_siglip_224`` as ``vision_backbone.fused_featurizer``, the fused-GELU MLP
``projector.fc1/fc2/fc3``, and ``transformers.LlamaForCausalLM`` as ``language_model`` with the
vocabulary padded to a multiple of 64, in 2 shards with an index, as on the Hub.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fisjax
from fisjax import weights
from fisjax.models import llama, vit
from fisjax.models.fis import FiSVLA

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
timm = pytest.importorskip("timm")
from safetensors.torch import save_file  # noqa: E402

TINY = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs", "tiny.py")
S1_MODULES = ("state_encoder", "timestep_embed", "action_embed", "action_head", "point_tokenizer")
PADDED_VOCAB = 576  # 515 rounded up to a multiple of 64, as OpenVLA pads 32001 to 32064


def max_rel_err(a, b) -> float:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def tiny_config(**overrides):
  # timm's SigLIP runs exact GELU (as fis7b sets); the tiny default is HF's tanh form.
  return fisjax.load_config(TINY, {"model.vision.siglip.act": "gelu", **overrides})


def randomise(module, scale=0.2):
  with torch.no_grad():
    for name, p in module.named_parameters():
      if "norm" in name and name.endswith("weight"):
        p.copy_(1 + scale * torch.randn_like(p))
      elif name.endswith("bias") or "gamma" in name or "token" in name:
        p.copy_(scale * torch.randn_like(p))
  return module


def prismatic_patches(dino, siglip, projector, imgs):
  """OpenVLA's vision path on uint8 ``imgs`` [B, S, S, 3]: the featurizers'
  get_intermediate_layers(n={depth-2}) (second-to-last block, patch tokens), DINO then SigLIP on
  channels, fc1-GELU-fc2-GELU-fc3 -> torch [B, patches, D]."""

  def pixels(mean, std):
    x = (imgs.astype(np.float32) / np.float32(255) - np.float32(mean)) / np.float32(std)
    return torch.as_tensor(x.transpose(0, 3, 1, 2).copy())

  with torch.no_grad():
    fd = dino.get_intermediate_layers(pixels(vit.IMAGENET_MEAN, vit.IMAGENET_STD),
                                      n={len(dino.blocks) - 2})[0]
    fs = siglip.get_intermediate_layers(pixels(vit.SIGLIP_MEAN, vit.SIGLIP_STD),
                                        n={len(siglip.blocks) - 2})[0]
    gelu = torch.nn.GELU()
    return projector.fc3(gelu(projector.fc2(gelu(projector.fc1(torch.cat([fd, fs], dim=2))))))


def openvla_modules(mc):
  torch.manual_seed(0)
  p, s = mc.vision.patch_size, mc.image_size
  d, g = mc.vision.dino, mc.vision.siglip
  dino = timm.create_model("vit_large_patch14_reg4_dinov2", pretrained=False, num_classes=0,
                           img_size=s, patch_size=p, embed_dim=d.width, depth=d.depth,
                           num_heads=d.heads, mlp_ratio=d.mlp_dim / d.width)
  siglip = timm.create_model("vit_so400m_patch14_siglip_224", pretrained=False, num_classes=0,
                             img_size=s, patch_size=p, embed_dim=g.width, depth=g.depth,
                             num_heads=g.heads, mlp_ratio=g.mlp_dim / g.width)
  vis, w = d.width + g.width, mc.llm.width
  projector = torch.nn.ModuleDict(dict(fc1=torch.nn.Linear(vis, 4 * vis),
                                       fc2=torch.nn.Linear(4 * vis, w),
                                       fc3=torch.nn.Linear(w, w)))
  c = mc.llm
  lm = transformers.LlamaForCausalLM(transformers.LlamaConfig(
      hidden_size=w, num_attention_heads=c.heads, num_key_value_heads=c.kv_heads,
      intermediate_size=c.mlp_dim, num_hidden_layers=c.depth, vocab_size=PADDED_VOCAB,
      rope_theta=c.rope_theta, rms_norm_eps=c.norm_eps, tie_word_embeddings=False))
  return [randomise(m).eval() for m in (dino, siglip, projector, lm)]


def write_openvla(path, modules):
  dino, siglip, projector, lm = modules
  state = {}
  for k, v in dino.state_dict().items():  # OpenVLA's ls_apply_patch: gamma -> scale_factor
    state["vision_backbone.featurizer." + k.replace(".gamma", ".scale_factor")] = v
  for k, v in siglip.state_dict().items():
    state["vision_backbone.fused_featurizer." + k] = v
  for k, v in projector.state_dict().items():
    state["projector." + k] = v
  for k, v in lm.state_dict().items():
    state["language_model." + k] = v
  keys = sorted(state)
  shards = {"model-00001-of-00002.safetensors": keys[: len(keys) // 2],
            "model-00002-of-00002.safetensors": keys[len(keys) // 2:]}
  path.mkdir(parents=True, exist_ok=True)
  for name, ks in shards.items():
    save_file({k: state[k].contiguous() for k in ks}, str(path / name), metadata={"format": "pt"})
  index = {"metadata": {}, "weight_map": {k: n for n, ks in shards.items() for k in ks}}
  (path / "model.safetensors.index.json").write_text(json.dumps(index))
  text = lm.config.to_dict()
  (path / "config.json").write_text(json.dumps({"model_type": "openvla", "text_config": text,
                                                "pad_to_multiple_of": 64}))
  return keys


@pytest.fixture(scope="module")
def openvla(tmp_path_factory):
  config = tiny_config()
  modules = openvla_modules(config.model)
  path = tmp_path_factory.mktemp("openvla") / "ckpt"
  keys = write_openvla(path, modules)
  rng = jax.random.key(3)
  params, report = weights.load_pretrained(config, path, rng=rng)
  return config, modules, path, keys, rng, params, report


def test_report_lists_system1_mlps_at_init(openvla):
  config, _, _, keys, rng, params, report = openvla
  print(report.summary())
  assert report.layout == ["prismatic"]
  tops = {p.split("/")[0] for p in report.left_at_init}
  assert tops == set(S1_MODULES)
  abstract = weights.load.flatten(weights.load.abstract_params(config))
  for p in abstract:
    assert (p in report.mapped) != (p in report.left_at_init), p
    assert (p in report.mapped) == (p.split("/")[0] in ("llm", "vision", "projector")), p
  assert set(report.mapped.values()) | set(report.skipped) == set(keys)
  last = config.model.vision.dino.depth - 1  # feature_layer -2: the last block is not built
  qkv = f"vision_backbone.featurizer.blocks.{last}.attn.qkv.weight"
  assert "vision block" in report.skipped[qkv]
  assert "attn_pool" in " ".join(report.skipped)
  assert sorted(report.resized) == [f"llm/embed/embedding: [{PADDED_VOCAB}, 192] -> [515, 192]",
                                    f"llm/lm_head/kernel: [{PADDED_VOCAB}, 192] -> [192, 515]"]
  # "Left at init" means exactly fisjax.init_params's values.
  init = weights.load.flatten(fisjax.init_params(config, rng))
  flat = weights.load.flatten(params)
  for p in report.left_at_init:
    np.testing.assert_array_equal(np.asarray(flat[p]), np.asarray(init[p]), err_msg=p)


def test_vision_and_projector_match_prismatic(openvla):
  """fisjax ``encode_images`` vs OpenVLA's path: featurizers' get_intermediate_layers(n={depth-2})
  (second-to-last block, patch tokens), DINO then SigLIP on channels, fc1-GELU-fc2-GELU-fc3."""
  config, (dino, siglip, projector, _), _, _, _, params, _ = openvla
  mc = config.model
  imgs = np.random.default_rng(0).integers(0, 256, (2, mc.image_size, mc.image_size, 3),
                                           dtype=np.uint8)

  ref = prismatic_patches(dino, siglip, projector, imgs).numpy()
  got = jax.jit(lambda p, x: FiSVLA(mc).apply({"params": p}, x, method=FiSVLA.encode_images))(
      params, imgs[:, None])
  err = max_rel_err(got, ref)
  print(f"openvla vision + projector: max rel err {err:.2e}")
  assert got.shape == ref.shape and err <= 1e-4


def test_language_model_matches_transformers(openvla):
  config, (*_, lm), _, _, _, params, _ = openvla
  c = config.model.llm
  tokens = np.random.default_rng(1).integers(0, c.vocab_size, (2, 9))
  with torch.no_grad():
    ref = lm(torch.as_tensor(tokens)).logits.numpy()[..., :c.vocab_size]
  got = jax.jit(llama.Llama(c).apply)({"params": params["llm"]}, tokens)
  err = max_rel_err(got, ref)
  print(f"openvla language model: max rel err {err:.2e}")
  assert err <= 1e-4


def test_mismatches_are_named_before_any_read(openvla, tmp_path):
  config, modules, path, *_ = openvla
  with pytest.raises(weights.CheckpointMismatch) as e:
    weights.load_pretrained(tiny_config(**{"model.vision.dino.num_registers": 2}), path)
  assert ("'vision_backbone.featurizer.reg_token' is [1, 4, 96] in the checkpoint; fisjax "
          "'vision/dino/reg_tokens' [1, 2, 96] needs [1, 2, 96]") in str(e.value)
  with pytest.raises(weights.CheckpointMismatch, match=r"depth: the checkpoint has 4 blocks "
                     r"under 'language_model.' \(llama_hf\), config.model.llm.depth = 3"):
    weights.load_pretrained(tiny_config(**{"model.llm.depth": 3}), path)
  with pytest.raises(weights.CheckpointMismatch, match=r"rope_theta=10000.0.*llm.rope_theta=500"):
    weights.load_pretrained(tiny_config(**{"model.llm.rope_theta": 500.0}), path)
  # A checkpoint without the projector's last layer (e.g. a non-fused, 2-layer projector).
  dino, siglip, projector, lm = modules
  projector = torch.nn.ModuleDict(dict(projector.items()))  # the fixture's stays whole
  del projector["fc3"]
  write_openvla(tmp_path / "no_fc3", [dino, siglip, projector, lm])
  with pytest.raises(weights.CheckpointMismatch) as e:
    weights.load_pretrained(config, tmp_path / "no_fc3")
  msg = str(e.value)
  assert "missing: fisjax 'projector/fc3/kernel' [192, 192] (checkpoint key " in msg
  assert "'projector.fc3.weight')" in msg and "'projector/fc3/bias' [192]" in msg


def test_convert_command_writes_orbax_params(openvla, tmp_path, capsys):
  from fisjax.weights import convert
  config, _, path, _, _, params, _ = openvla
  out = tmp_path / "out"
  rc = convert.main(["--config", TINY, "--from", str(path), "--out", str(out),
                     "--dtype", "bfloat16", "--set", "model.vision.siglip.act=gelu"])
  assert rc == 0
  printed = capsys.readouterr().out
  assert "left at init" in printed and "action_head" in printed
  restored = weights.restore_params(out)
  flat_r, flat_p = weights.load.flatten(restored), weights.load.flatten(params)
  assert flat_r.keys() == flat_p.keys()
  for k, v in flat_p.items():
    assert flat_r[k].dtype == jnp.bfloat16, k
    if k.split("/")[0] not in S1_MODULES:  # (the command's init key is the config's seed)
      np.testing.assert_array_equal(np.asarray(flat_r[k]), np.asarray(v).astype(jnp.bfloat16))
  # The trainer's way: into float32 (master weights) and its shardings.
  abstract = jax.tree.map(
      lambda a: jax.ShapeDtypeStruct(a.shape, jnp.float32,
                                     sharding=jax.sharding.SingleDeviceSharding(jax.devices()[0])),
      weights.load.abstract_params(config))
  as_f32 = weights.load.flatten(weights.restore_params(out, abstract))
  k = "llm/block_0/attn/q/kernel"
  assert as_f32[k].dtype == jnp.float32
  np.testing.assert_array_equal(np.asarray(as_f32[k]), np.asarray(flat_r[k], np.float32))
  report = json.loads((out / "load_report.json").read_text())
  assert report["dtype"] == "bfloat16" and len(report["mapped"]) == len(
      [p for p in flat_p if p.split("/")[0] not in S1_MODULES])
  with pytest.raises(FileExistsError):
    weights.save_params(out, params)


def test_prismatic_native_key_names_give_the_same_params(openvla, tmp_path):
  """Prismatic's own training checkpoints (flattened with "."): dino_/siglip_featurizer,
  projector.projector.{0,2,4}, llm_backbone.llm, LayerScale ``gamma``."""
  from fisjax.weights.readers import open_checkpoint
  config, _, path, _, rng, params, _ = openvla
  renames = [("vision_backbone.featurizer.", "vision_backbone.dino_featurizer."),
             ("vision_backbone.fused_featurizer.", "vision_backbone.siglip_featurizer."),
             ("projector.fc1.", "projector.projector.0."),
             ("projector.fc2.", "projector.projector.2."),
             ("projector.fc3.", "projector.projector.4."), ("language_model.", "llm_backbone.llm.")]
  state = {}
  with open_checkpoint(path) as ckpt:
    for k in ckpt.keys():
      new = k.replace(".scale_factor", ".gamma")
      for a, b in renames:
        new = new.replace(a, b) if new.startswith(a) else new
      state[new] = torch.from_numpy(np.array(ckpt.read(k)))
  save_file(state, str(tmp_path / "prismatic.safetensors"))
  native, report = weights.load_pretrained(config, tmp_path / "prismatic.safetensors", rng=rng)
  assert report.layout == ["prismatic"] and not report.unexpected
  jax.tree.map(np.testing.assert_array_equal, native, params)


def test_system2_logits_match_prismatic_forward(openvla):
  """``system2_layout="openvla"``: System 2 on ``[BOS | vision | prompt]`` gives the logits of
  Prismatic's forward (projected patches inserted after BOS, the whole sequence through the HF
  LLaMA), so pretrained blocks see the sequence they were trained on."""
  config, (dino, siglip, projector, lm), path, _, rng, _, _ = openvla
  config = tiny_config(**{"model.system2_layout": "openvla",
                          "model.system2_inputs": ("image", "language")})
  mc = config.model
  params, _ = weights.load_pretrained(config, path, rng=rng)
  gen = np.random.default_rng(2)
  imgs = gen.integers(0, 256, (2, mc.image_size, mc.image_size, 3), dtype=np.uint8)
  tokens = gen.integers(3, mc.llm.vocab_size, (2, mc.text.max_len)).astype(np.int32)
  tokens[:, 0] = 1  # BOS

  patches = prismatic_patches(dino, siglip, projector, imgs)
  with torch.no_grad():
    text = lm.get_input_embeddings()(torch.as_tensor(tokens, dtype=torch.long))
    embeds = torch.cat([text[:, :1], patches, text[:, 1:]], dim=1)  # Prismatic: after BOS
    logits = lm(inputs_embeds=embeds).logits.numpy()[..., :mc.llm.vocab_size]
  n_patches = patches.shape[1]
  ref = logits[:, n_patches:]  # the positions that predict tokens[:, 1:] and the next token
  obs = {"images": imgs[:, None], "tokens": tokens,
         "token_mask": np.ones(tokens.shape, bool)}
  got = jax.jit(lambda p, o: FiSVLA(mc).apply({"params": p}, o, method=FiSVLA.system2))(
      params, obs)
  err = max_rel_err(got.logits, ref)
  print(f"openvla System 2 logits ([BOS | vision | prompt]): max rel err {err:.2e}")
  assert got.logits.shape == ref.shape and err <= 1e-4
  # The default layout puts the vision tokens before BOS: not the sequence OpenVLA saw.
  other = FiSVLA(tiny_config(**{"model.system2_inputs": ("image", "language")}).model)
  far = jax.jit(lambda p, o: other.apply({"params": p}, o, method=FiSVLA.system2))(params, obs)
  assert max_rel_err(far.logits, ref) > 1e-2


@pytest.mark.parametrize("latent_norm", [False, True])
def test_latent_is_the_hidden_state_entering_block_l_minus_k(openvla, latent_norm):
  """The latent System 1 reads: HF LLaMA's hidden state entering block L-k on the same
  ``[BOS | vision | prompt]`` embeddings, passed through the final RMSNorm when
  ``model.latent_norm`` (the official code's modified LLaMA norms after any block range)."""
  config, (dino, siglip, projector, lm), path, _, rng, _, _ = openvla
  config = tiny_config(**{"model.system2_layout": "openvla", "model.latent_norm": latent_norm,
                          "model.system2_inputs": ("image", "language")})
  mc = config.model
  params, _ = weights.load_pretrained(config, path, rng=rng)
  obs = {"images": np.zeros((1, 1, mc.image_size, mc.image_size, 3), np.uint8),
         "tokens": np.arange(1, mc.text.max_len + 1, dtype=np.int32)[None],
         "token_mask": np.ones((1, mc.text.max_len), bool)}
  got = jax.jit(lambda p, o: FiSVLA(mc).apply({"params": p}, o, method=FiSVLA.system2))(
      params, obs)
  # The reference feeds fisjax's own input embeddings (vision is checked above) through HF.
  embeds = jax.jit(lambda p, o: FiSVLA(mc).apply(
      {"params": p}, o, method=lambda m, o: m._s2_sequence(o)[0]))(params, obs)
  with torch.no_grad():
    out = lm(inputs_embeds=torch.as_tensor(np.asarray(embeds)), output_hidden_states=True)
    h = out.hidden_states[mc.llm.depth - mc.s1_blocks]
    ref = (lm.model.norm(h) if latent_norm else h).numpy()
  err = max_rel_err(got.latent, ref)
  print(f"latent (latent_norm={latent_norm}): max rel err {err:.2e}")
  assert err <= 1e-4


def test_autoregressive_baseline_decodes_and_unnormalises_as_openvla(openvla, tmp_path):
  """``variant=autoregressive`` on the OpenVLA checkpoint: the same 7 action token ids as a
  greedy decode of the reference (HF LLaMA on ``[BOS | patches | prompt | decoded]``, argmax
  over the action ids), un-normalised as OpenVLA's ``predict_action`` (bin centres, then
  ``0.5 (y + 1) (q99 - q01) + q01`` where the mask is set) with the statistics read from a
  ``dataset_statistics.json``."""
  config, (dino, siglip, projector, lm), path, _, rng, _, _ = openvla
  config = tiny_config(**{"model.system2_layout": "openvla", "model.variant": "autoregressive",
                          "model.system2_inputs": ("image", "language"),
                          "model.loss.plan_tokens": False})  # OpenVLA writes no plan first
  mc = config.model
  params, _ = weights.load_pretrained(config, path, rng=rng)
  gen = np.random.default_rng(5)
  stats = {"q01": gen.uniform(-1, 0, 7).tolist(), "q99": gen.uniform(0.5, 2, 7).tolist(),
           "mean": [0.0] * 7, "std": [1.0] * 7, "min": [-3.0] * 7, "max": [3.0] * 7,
           "mask": [True] * 6 + [False]}
  (tmp_path / "dataset_statistics.json").write_text(json.dumps(
      {"my_robot": {"action": stats, "num_transitions": 10, "num_trajectories": 1}}))
  norm_stats = weights.read_dataset_statistics(tmp_path)
  policy_fn = fisjax.make_policy_fn(config, norm_stats, gripper_dim=None)
  img = gen.integers(0, 256, (mc.image_size, mc.image_size, 3), dtype=np.uint8)
  prompt = policy_fn.tokenize("close the box")
  actions, _ = jax.jit(policy_fn)(params, {"images": {"front": img}, **prompt})

  n_valid = int(prompt["token_mask"].sum())
  vocab, bins = mc.llm.vocab_size, mc.action_tokens.n_bins
  patches = prismatic_patches(dino, siglip, projector, img[None])
  with torch.no_grad():
    ids = list(prompt["tokens"][:n_valid])
    decoded = []
    for _ in range(7):  # greedy, restricted to the action ids
      text = lm.get_input_embeddings()(torch.as_tensor([ids], dtype=torch.long))
      logits = lm(inputs_embeds=torch.cat([text[:, :1], patches, text[:, 1:]], 1)).logits
      nxt = vocab - bins + int(torch.argmax(logits[0, -1, vocab - bins:vocab]))
      ids.append(nxt)
      decoded.append(nxt)
  # OpenVLA's ActionTokenizer.decode_token_ids_to_actions and predict_action's un-normalisation.
  centres = (np.linspace(-1, 1, bins)[:-1] + np.linspace(-1, 1, bins)[1:]) / 2
  y = centres[np.clip(vocab - np.asarray(decoded) - 1, 0, bins - 2)]
  q01, q99, mask = (np.asarray(stats[k]) for k in ("q01", "q99", "mask"))
  want = np.where(mask, 0.5 * (y + 1) * (q99 - q01) + q01, y)
  np.testing.assert_allclose(np.asarray(actions)[0], want, rtol=1e-5, atol=1e-5)
  # The file's errors name the file and the field.
  (tmp_path / "dataset_statistics.json").write_text(json.dumps(
      {"my_robot": {"action": {**stats, "q99": ["a"] * 7}}}))
  with pytest.raises(ValueError, match=r"dataset_statistics.json: my_robot.action.q99: "
                                       r"expected a list of finite numbers"):
    weights.read_dataset_statistics(tmp_path)
