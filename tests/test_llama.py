"""LLaMA blocks against an independent float64 NumPy LLaMA; KV cache; causality; padding."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from _model_testing import fast_jit

from fisjax.models import init_rng, layers, llama

CFG = ml_collections.ConfigDict(dict(vocab_size=61, width=32, depth=3, heads=4, kv_heads=2,
                                     mlp_dim=40, rope_theta=10000.0, norm_eps=1e-5,
                                     max_seq_len=64))


# --- the float64 NumPy reference (written from the LLaMA / HF definitions) --------------------

def np_rmsnorm(x, w, eps):
  return w * x / np.sqrt(np.mean(x * x, -1, keepdims=True) + eps)


def np_rope(x, pos, theta):
  """x [B, T, N, Hd]: first half / second half of each head rotated together (HF)."""
  hd = x.shape[-1]
  inv = theta ** (-np.arange(0, hd, 2) / hd)
  ang = pos[..., None] * inv  # [B, T, Hd/2]
  cos, sin = np.cos(ang)[:, :, None], np.sin(ang)[:, :, None]
  x1, x2 = x[..., : hd // 2], x[..., hd // 2:]
  return np.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], -1)


def np_block(p, x, pos, valid, c):
  b, t, d = x.shape
  n, kh = c.heads, c.kv_heads
  hd = d // n
  h = np_rmsnorm(x, p["attn_norm"]["scale"], c.norm_eps)
  q = (h @ p["attn"]["q"]["kernel"]).reshape(b, t, n, hd)
  k = (h @ p["attn"]["k"]["kernel"]).reshape(b, t, kh, hd)
  v = (h @ p["attn"]["v"]["kernel"]).reshape(b, t, kh, hd)
  q, k = np_rope(q, pos, c.rope_theta), np_rope(k, pos, c.rope_theta)
  k, v = np.repeat(k, n // kh, axis=2), np.repeat(v, n // kh, axis=2)  # query head i -> kv i//g
  logits = np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(hd)
  allowed = np.tril(np.ones((t, t), bool))[None, None] & valid[:, None, None, :]
  logits = np.where(allowed, logits, -np.inf)
  w = np.exp(logits - logits.max(-1, keepdims=True))
  w = w / w.sum(-1, keepdims=True)
  out = np.einsum("bnts,bsnh->btnh", w, v).reshape(b, t, d)
  x = x + out @ p["attn"]["o"]["kernel"]
  h = np_rmsnorm(x, p["mlp_norm"]["scale"], c.norm_eps)
  g = h @ p["mlp"]["gate"]["kernel"]
  mlp = (g / (1 + np.exp(-g)) * (h @ p["mlp"]["up"]["kernel"])) @ p["mlp"]["down"]["kernel"]
  return x + mlp


def np_lm(params, tokens, valid, c):
  p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
  x = p["embed"]["embedding"][tokens]
  pos = np.broadcast_to(np.arange(tokens.shape[1]), tokens.shape).astype(np.float64)
  for i in range(c.depth):
    x = np_block(p[f"block_{i}"], x, pos, valid, c)
  return np_rmsnorm(x, p["final_norm"]["scale"], c.norm_eps) @ p["lm_head"]["kernel"]


# --- fixtures ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def model_and_params():
  model = llama.Llama(CFG)
  tokens = jnp.zeros((2, 9), jnp.int32)
  params = fast_jit(model.init)(init_rng.init_key(jax.random.key(0)), tokens)["params"]
  # Random (not identity) norm scales, so a swapped or missing scale would show.
  rng = np.random.default_rng(0)
  params = jax.tree_util.tree_map_with_path(
      lambda path, a: (jnp.asarray(rng.uniform(0.5, 1.5, a.shape), a.dtype)
                       if "scale" in jax.tree_util.keystr(path) else a * 10), params)
  return model, params


@pytest.fixture(scope="module")
def lm_fn(model_and_params):
  model, _ = model_and_params
  return fast_jit(lambda p, t, m: model.apply({"params": p}, t, m))


def _tokens(seed, b=2, t=9):
  return np.random.default_rng(seed).integers(0, CFG.vocab_size, (b, t))


def test_param_names_are_the_documented_ones(model_and_params):
  _, params = model_and_params
  assert set(params) == {"embed", "final_norm", "lm_head"} | {f"block_{i}" for i in range(3)}
  shapes = jax.tree_util.tree_map(jnp.shape, params["block_1"])
  hd = CFG.width // CFG.heads
  assert shapes == {
      "attn_norm": {"scale": (32,)}, "mlp_norm": {"scale": (32,)},
      "attn": {"q": {"kernel": (32, 4 * hd)}, "k": {"kernel": (32, 2 * hd)},
               "v": {"kernel": (32, 2 * hd)}, "o": {"kernel": (4 * hd, 32)}},
      "mlp": {"gate": {"kernel": (32, 40)}, "up": {"kernel": (32, 40)},
              "down": {"kernel": (40, 32)}}}


def test_lm_matches_float64_numpy(model_and_params, lm_fn):
  _, params = model_and_params
  tokens = _tokens(1)
  valid = np.ones(tokens.shape, bool)
  valid[1, 6:] = False  # right padding in the second example
  ours = np.asarray(lm_fn(params, jnp.asarray(tokens, jnp.int32), jnp.asarray(valid)))
  ref = np_lm(params, tokens, valid, CFG)
  # Padded query positions are garbage in both; compare the real ones.
  rel = np.abs(ours - ref)[valid].max() / np.abs(ref[valid]).max()
  assert rel < 2e-5, rel


def test_causal_later_token_never_changes_earlier_logits(model_and_params, lm_fn):
  _, params = model_and_params
  tokens = _tokens(2)
  changed = tokens.copy()
  changed[:, 5:] = (changed[:, 5:] + 7) % CFG.vocab_size
  valid = jnp.ones(tokens.shape, bool)
  a = np.asarray(lm_fn(params, jnp.asarray(tokens, jnp.int32), valid))
  b = np.asarray(lm_fn(params, jnp.asarray(changed, jnp.int32), valid))
  np.testing.assert_array_equal(a[:, :5], b[:, :5])
  assert np.abs(a[:, 5:] - b[:, 5:]).max() > 1e-3  # and the later ones do change


def test_kv_cache_prefill_and_extend_equal_full_pass(model_and_params, lm_fn):
  """Prefill 5 tokens, then extend one token at a time, against the no-cache pass."""
  model, params = model_and_params
  tokens = jnp.asarray(_tokens(3), jnp.int32)
  b, t = tokens.shape
  full = np.asarray(lm_fn(params, tokens, jnp.ones((b, t), bool)))

  def run(p, cache, toks, start):
    def f(m):
      x = m.embed_tokens(toks)
      n = toks.shape[1]
      pos = jnp.broadcast_to(start + jnp.arange(n), (b, n))
      c = llama.write_valid(cache, jnp.ones((b, n), bool))
      x, c = m.run_blocks(x, pos, llama.cache_mask(c.valid, c.index, n), 0, CFG.depth, c)
      return m.logits(x), c
    return nn_apply(model, p, f)

  cache = llama.init_cache(CFG, b, t, CFG.depth, jnp.float32)
  run = fast_jit(run, static_argnums=3)
  logits, cache = run(params, cache, tokens[:, :5], 0)
  outs = [np.asarray(logits)]
  for i in range(5, t):
    logits, cache = run(params, cache, tokens[:, i:i + 1], i)
    outs.append(np.asarray(logits))
  assert int(cache.index) == t
  np.testing.assert_allclose(np.concatenate(outs, 1), full, rtol=1e-5, atol=1e-5)


def test_block_ranges_compose(model_and_params):
  model, params = model_and_params
  x = jnp.asarray(np.random.default_rng(4).normal(size=(2, 7, 32)), jnp.float32)
  pos = jnp.broadcast_to(jnp.arange(7), (2, 7))
  mask = layers.causal_mask(jnp.ones((2, 7), bool))

  def f(m):
    whole, _ = m.run_blocks(x, pos, mask, 0, 3)
    h, _ = m.run_blocks(x, pos, mask, 0, 1)
    h, _ = m.run_blocks(h, pos, mask, 1, 3)
    return whole, h
  whole, split = nn_apply(model, params, f)
  np.testing.assert_allclose(np.asarray(whole), np.asarray(split), rtol=1e-6, atol=1e-6)
  with pytest.raises(ValueError, match=r"block range \[2, 4\)"):
    nn_apply(model, params, lambda m: m.run_blocks(x, pos, mask, 2, 4))


def test_bfloat16_compute_keeps_float32_params_and_softmax():
  model = llama.Llama(CFG, dtype=jnp.bfloat16)
  tokens = jnp.asarray(_tokens(5), jnp.int32)
  params = fast_jit(model.init)(init_rng.init_key(jax.random.key(1)), tokens)["params"]
  assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(params))
  lo = model.apply({"params": params}, tokens)
  hi = llama.Llama(CFG).apply({"params": params}, tokens)
  assert lo.dtype == jnp.float32 and np.isfinite(np.asarray(lo)).all()
  # bf16 has ~3 significant digits; the logits must still agree to that order.
  assert np.abs(np.asarray(lo) - np.asarray(hi)).max() < 0.05 * np.abs(np.asarray(hi)).max()


def nn_apply(model, params, fn):
  """Runs ``fn(bound_module)`` with the params bound (for methods with Python-int arguments)."""
  return model.apply({"params": params}, method=lambda m: fn(m))


def test_matches_huggingface_llama(model_and_params, lm_fn):
  """Against transformers' LlamaForCausalLM with the documented name mapping (skipped without
  torch; issue 6 does this at full size with the real converter)."""
  torch = pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  _, params = model_and_params
  hf = transformers.LlamaForCausalLM(transformers.LlamaConfig(
      vocab_size=CFG.vocab_size, hidden_size=CFG.width, intermediate_size=CFG.mlp_dim,
      num_hidden_layers=CFG.depth, num_attention_heads=CFG.heads,
      num_key_value_heads=CFG.kv_heads, rope_theta=CFG.rope_theta, rms_norm_eps=CFG.norm_eps,
      max_position_embeddings=CFG.max_seq_len, tie_word_embeddings=False)).eval()
  t = lambda a: torch.from_numpy(np.asarray(a, np.float32).copy())
  sd = {"model.embed_tokens.weight": t(params["embed"]["embedding"]),
        "model.norm.weight": t(params["final_norm"]["scale"]),
        "lm_head.weight": t(np.asarray(params["lm_head"]["kernel"]).T)}
  for i in range(CFG.depth):
    p, pre = params[f"block_{i}"], f"model.layers.{i}"
    sd[f"{pre}.input_layernorm.weight"] = t(p["attn_norm"]["scale"])
    sd[f"{pre}.post_attention_layernorm.weight"] = t(p["mlp_norm"]["scale"])
    for n in "qkvo":
      sd[f"{pre}.self_attn.{n}_proj.weight"] = t(np.asarray(p["attn"][n]["kernel"]).T)
    for n in ("gate", "up", "down"):
      sd[f"{pre}.mlp.{n}_proj.weight"] = t(np.asarray(p["mlp"][n]["kernel"]).T)
  missing, unexpected = hf.load_state_dict(sd, strict=False)
  assert not unexpected and not [k for k in missing if "rotary" not in k], missing
  tokens = _tokens(6)
  with torch.no_grad():
    ref = hf(input_ids=torch.from_numpy(tokens)).logits.numpy()
  ours = np.asarray(lm_fn(params, jnp.asarray(tokens, jnp.int32), jnp.ones(tokens.shape, bool)))
  np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
