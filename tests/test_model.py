"""FiS wiring: weight sharing, parameter counts, prefix caching, causality, input validation."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _model_testing import fast_jit, micro_config, random_batch, random_obs, random_params

import fisjax
from fisjax import losses, models
from fisjax.models.fis import FiSVLA
from fisjax.utils import param_breakdown

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def micro():
  config = micro_config()
  c = config.model
  params = random_params(config)
  model = FiSVLA(c)
  v = lambda p: {"params": p}

  @fast_jit
  def s2_fn(p, obs):
    return model.apply(v(p), obs, method=FiSVLA.system2)

  @fast_jit
  def s1_fn(p, latent, mask, obs, t, x):
    return model.apply(v(p), latent, mask, obs, t, x, method=FiSVLA.system1)

  @fast_jit
  def s1_cached_fn(p, latent, mask, obs, t, x):  # t [B, R], x [B, R, H, A]
    prefix = model.apply(v(p), latent, mask, obs, t.shape[1] * (1 + x.shape[2]),
                         method=FiSVLA.system1_prefix)
    return model.apply(v(p), prefix, t, x, method=FiSVLA.system1_denoise)

  obs = random_obs(c, 2, seed=1)
  return dict(config=config, c=c, params=params, s2=s2_fn, s1=s1_fn, s1_cached=s1_cached_fn,
              obs=obs)


def _draws(c, b, r, seed):
  rng = np.random.default_rng(seed)
  t = jnp.asarray(rng.integers(0, c.diffusion.num_timesteps, (b, r)), jnp.int32)
  x = jnp.asarray(rng.normal(size=(b, r, c.action_chunk, c.action_dim)), jnp.float32)
  return t, x


# --- 1. weight sharing ----------------------------------------------------------------------

def test_system1_owns_no_transformer_params(micro):
  params, c = micro["params"], micro["c"]
  assert set(params) == {"vision", "projector", "point_tokenizer", "llm", "state_encoder",
                         "timestep_embed", "action_embed", "action_head"}
  blocks = set()  # every transformer block anywhere in the tree, by its path
  for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]:
    keys = [str(k.key) for k in path]
    hits = [i for i, key in enumerate(keys) if key.startswith("block_")]
    if hits:
      blocks.add("/".join(keys[:hits[0] + 1]))
  llm_blocks = {f"llm/block_{i}" for i in range(c.llm.depth)}
  vit_blocks = {f"vision/{t}/block_{i}" for t in ("dino", "siglip") for i in range(2)}
  assert blocks == llm_blocks | vit_blocks
  # System 1's own parameters are the four small MLPs: 2 layers each.
  for name in ("state_encoder", "timestep_embed", "action_embed", "action_head"):
    assert sorted(params[name]) == ["fc1", "fc2"], name


def test_system1_reads_the_last_k_blocks_of_system2(micro):
  """Perturbing llm/block_{L-1} changes both systems; block_0 and lm_head never touch S1."""
  c, params, obs = micro["c"], micro["params"], micro["obs"]
  depth, k = c.llm.depth, c.s1_blocks
  t, x = jnp.array([5, 60]), jnp.asarray(np.random.default_rng(2).normal(size=(2, 2, 7)),
                                         jnp.float32)
  s2 = micro["s2"](params, obs)
  eps = micro["s1"](params, s2.latent, s2.latent_mask, obs, t, x)

  def perturbed(name):
    p = jax.tree_util.tree_map(lambda a: a, params)
    p["llm"][name] = jax.tree_util.tree_map(lambda a: a * 1.5 + 0.01, p["llm"][name])
    return p

  for i in (depth - k, depth - 1):  # every block of System 1 is a block of System 2
    p = perturbed(f"block_{i}")
    s2p = micro["s2"](p, obs)
    assert np.abs(np.asarray(s2p.logits - s2.logits)).max() > 1e-4
    eps_p = micro["s1"](p, s2.latent, s2.latent_mask, obs, t, x)  # the same (old) latent
    assert np.abs(np.asarray(eps_p - eps)).max() > 1e-5, i
  # Blocks below L-k and the LM head are System 2 only: with the latent fixed, S1 is unchanged.
  for name in ("block_0", "lm_head"):
    p = perturbed(name)
    eps_p = micro["s1"](p, s2.latent, s2.latent_mask, obs, t, x)
    np.testing.assert_array_equal(np.asarray(eps_p), np.asarray(eps))


def test_gradients_of_both_losses_reach_the_shared_blocks(micro):
  c, params = micro["c"], micro["params"]
  batch = random_batch(c, 2, seed=3)
  rng = jax.random.key(1)

  @fast_jit
  def grads(p):  # d l_fast / dp and d l_slow / dp in one compile
    terms = lambda q: (lambda m: jnp.stack([m["l_fast"], m["l_slow"]]))(
        losses.fis_loss(q, c, batch, rng)[1])
    return jax.jacrev(terms)(p)

  g = grads(params)
  g_fast = jax.tree_util.tree_map(lambda a: a[0], g)
  g_slow = jax.tree_util.tree_map(lambda a: a[1], g)
  norm = lambda g: float(sum(jnp.sum(jnp.square(a)) for a in jax.tree_util.tree_leaves(g)))
  for i in range(c.llm.depth - c.s1_blocks, c.llm.depth):
    assert norm(g_fast["llm"][f"block_{i}"]) > 0 and norm(g_slow["llm"][f"block_{i}"]) > 0
  # And each loss reaches only what it uses.
  assert norm(g_fast["llm"]["lm_head"]) == 0 and norm(g_slow["action_head"]) == 0
  assert norm(g_slow["state_encoder"]) == 0 and norm(g_fast["state_encoder"]) > 0


def test_fast_loss_regresses_the_configured_target(micro):
  """``L_fast`` is the masked mean of ``(out - target)^2`` with the target of
  ``diffusion.prediction`` in closed form (float64 NumPy): eps, x0, or
  ``v = sqrt(abar) eps - sqrt(1 - abar) x0``; ``out`` is System 1's head on the noised actions."""
  c, params = micro["c"], micro["params"]
  batch = random_batch(c, 2, seed=4)
  t, noise = _draws(c, 2, c.diffusion.repeated_diffusion_steps, seed=5)
  actions, mask = batch["actions"], batch["action_mask"]
  s2 = micro["s2"](params, batch["s2_obs"])
  abar = np.cumprod(1.0 - np.asarray(fisjax.diffusion.make_schedule(
      c.diffusion.schedule, c.diffusion.num_timesteps).betas, np.float64))[np.asarray(t)]
  abar = abar[..., None, None]
  x0 = np.broadcast_to(np.asarray(actions, np.float64)[:, None], noise.shape)
  eps = np.asarray(noise, np.float64)
  x_t = np.sqrt(abar) * x0 + np.sqrt(1.0 - abar) * eps
  out = np.asarray(micro["s1_cached"](params, s2.latent, s2.latent_mask, batch["s1_obs"], t,
                                      jnp.asarray(x_t, jnp.float32)), np.float64)
  weight = np.broadcast_to(mask[:, None, :, None], noise.shape)
  targets = {"epsilon": eps, "sample": x0, "v": np.sqrt(abar) * eps - np.sqrt(1.0 - abar) * x0}
  configs = {k: micro_config(**{"diffusion.prediction": k}).model for k in targets}

  @fast_jit
  def all_losses(p, s2, s1_obs, a, m, t, noise):
    return {k: losses.fast_loss(p, cf, s2, s1_obs, a, m, t, noise) for k, cf in configs.items()}

  got = all_losses(params, s2, batch["s1_obs"], actions, mask, t, noise)
  for k, target in targets.items():
    ref = np.sum(weight * np.square(out - target)) / np.sum(weight)
    assert float(got[k]) == pytest.approx(ref, rel=1e-4), k
  assert len({round(float(v), 6) for v in got.values()}) == 3  # three different objectives
  with pytest.raises(ValueError, match=r"model.diffusion.prediction: expected one of .*'x0'"):
    losses.fast_loss(params, micro_config(**{"diffusion.prediction": "x0"}).model, s2,
                     batch["s1_obs"], actions, mask, t, noise)


def test_param_count_does_not_depend_on_s1_blocks():
  counts = []
  for k in (1, 2, 4):
    config = fisjax.load_config("tiny", {"model.s1_blocks": k, "model.llm.depth": 5})
    shapes = jax.eval_shape(lambda r, cf=config: fisjax.init_params(cf, r), jax.random.key(0))
    counts.append(fisjax.count_params(shapes))
  assert counts[0] == counts[1] == counts[2], counts


# --- 2. the paper's sizes ---------------------------------------------------------------------

@pytest.mark.slow
def test_fis7b_parameter_count(capsys):
  config = fisjax.load_config(os.path.join(ROOT, "configs", "fis7b.py"))
  shapes = jax.eval_shape(lambda r: fisjax.init_params(config, r), jax.random.key(0))
  total = fisjax.count_params(shapes)
  with capsys.disabled():
    print(f"\nfis7b parameters: {total:,}")
    for name, n in sorted(param_breakdown(shapes, 2).items()):
      print(f"  {name:32s} {n:>15,}")
  assert 7.3e9 <= total <= 7.8e9, total
  assert fisjax.count_params(shapes["llm"]) == 6_738_415_616  # LLaMA-2-7B exactly


# --- 3. prefix caching and causality ---------------------------------------------------------

def test_prefix_cached_denoising_equals_one_pass(micro):
  c, params, obs = micro["c"], micro["params"], micro["obs"]
  s2 = micro["s2"](params, obs)
  r = 3
  t, x = _draws(c, 2, r, seed=4)
  cached = np.asarray(micro["s1_cached"](params, s2.latent, s2.latent_mask, obs, t, x))
  for i in range(r):  # every repeat equals its own one-pass System 1 run
    ref = np.asarray(micro["s1"](params, s2.latent, s2.latent_mask, obs, t[:, i], x[:, i]))
    rel = np.abs(cached[:, i] - ref).max() / np.abs(ref).max()
    assert rel <= 1e-5, (i, rel)


def test_point_tokens_packed_beside_the_image_equal_separate_passes(micro):
  """The packed pass of the towers (block-diagonal attention) against the two separate passes
  that the HF/timm parity tests check, with two views so that every segment boundary counts."""
  c, params, obs = micro["c"], micro["params"], micro["obs"]
  model = FiSVLA(c)
  apply = lambda p, *a, method: model.apply({"params": p}, *a, method=method)
  images = jnp.concatenate([obs["images"], obs["images"][:, :, ::-1]], axis=1)  # [B, 2, S, S, 3]
  packed = jax.jit(lambda p, im, x: apply(p, im, x, method=FiSVLA.encode_images_and_points))
  img, pts = packed(params, images, obs["point_cloud"])
  want_img = jax.jit(lambda p, im: apply(p, im, method=FiSVLA.encode_images))(params, images)
  want_pts = jax.jit(lambda p, x: apply(p, x, method=FiSVLA.encode_points))(
      params, obs["point_cloud"])
  assert img.shape == want_img.shape and pts.shape == want_pts.shape
  for got, want in ((img, want_img), (pts, want_pts)):
    got, want = np.asarray(got), np.asarray(want)
    assert np.abs(got - want).max() / np.abs(want).max() <= 1e-5


def test_system2_latent_is_system2s_latent(micro):
  c, params, obs = micro["c"], micro["params"], micro["obs"]
  s2 = micro["s2"](params, obs)
  latent, mask = jax.jit(lambda p, o: FiSVLA(c).apply({"params": p}, o,
                                                      method=FiSVLA.system2_latent))(params, obs)
  np.testing.assert_array_equal(np.asarray(mask), np.asarray(s2.latent_mask))
  np.testing.assert_allclose(np.asarray(latent), np.asarray(s2.latent), rtol=1e-6, atol=1e-6)


def test_refresh_equals_system2_then_system1(micro):
  """The fused refreshing step (encoders once for both systems) against the two calls."""
  from fisjax import sampling
  c, params, obs = micro["c"], micro["params"], micro["obs"]
  rng = jax.random.PRNGKey(3)
  actions, aux = jax.jit(lambda p, o: sampling.refresh_fn(p, c, rng, o))(params, obs)
  k2, k1 = jax.random.split(rng)
  want_aux = jax.jit(lambda p, o: sampling.system2_fn(p, c, o, k2))(params, obs)
  want = jax.jit(lambda p, o, a: sampling.system1_fn(p, c, k1, o, a))(params, obs, want_aux)
  assert set(aux) == set(want_aux) == {"latent", "latent_mask"}
  np.testing.assert_allclose(np.asarray(aux["latent"]), np.asarray(want_aux["latent"]),
                             rtol=1e-5, atol=1e-6)
  want = np.asarray(want)
  assert np.abs(np.asarray(actions) - want).max() / np.abs(want).max() <= 1e-5


def test_system1_is_causal_over_action_tokens(micro):
  c, params, obs = micro["c"], micro["params"], micro["obs"]
  s2 = micro["s2"](params, obs)
  t, x = _draws(c, 2, 1, seed=5)
  t, x = t[:, 0], x[:, 0]
  x2 = x.at[:, -1].add(1.0)  # change the last action token only
  a = np.asarray(micro["s1"](params, s2.latent, s2.latent_mask, obs, t, x))
  b = np.asarray(micro["s1"](params, s2.latent, s2.latent_mask, obs, t, x2))
  np.testing.assert_array_equal(a[:, :-1], b[:, :-1])
  assert np.abs(a[:, -1] - b[:, -1]).max() > 1e-6


def test_system1_never_sees_the_answer(micro):
  """Target tokens (and how many there are) change neither the valid latent nor System 1."""
  c, params = micro["c"], micro["params"]
  n = 7
  short = random_obs(c, 2, seed=6, lengths=[n, n], targets=[1, 1])  # prompt = n - 1 tokens
  long = dict(short)
  tokens, tm, tg = (np.array(short[k]) for k in ("tokens", "token_mask", "target_mask"))
  tokens[:, n - 1:n + 3] = [[300, 301, 302, 2], [400, 401, 402, 2]]  # different answers
  tm[:, :n + 3] = True
  tg[:, n - 1:n + 3] = True
  long.update(tokens=jnp.asarray(tokens), token_mask=jnp.asarray(tm),
              target_mask=jnp.asarray(tg))
  a, b = micro["s2"](params, short), micro["s2"](params, long)
  np.testing.assert_array_equal(np.asarray(a.latent_mask), np.asarray(b.latent_mask))
  t, x = _draws(c, 2, 1, seed=7)
  ea = micro["s1"](params, a.latent, a.latent_mask, short, t[:, 0], x[:, 0])
  eb = micro["s1"](params, b.latent, b.latent_mask, long, t[:, 0], x[:, 0])
  np.testing.assert_allclose(np.asarray(ea), np.asarray(eb), rtol=1e-6, atol=1e-6)


def test_openvla_layout_puts_bos_first_and_keeps_the_cache_exact():
  """``system2_layout="openvla"``: the sequence is ``[BOS | vision | prompt]`` (checked against a
  hand-built latent mask: BOS, the image tokens, then the prompt, targets masked out), and
  System 1's prefix-cached denoising equals its one-pass run on that latent."""
  config = micro_config(**{"model.system2_layout": "openvla"})
  c = config.model
  params = random_params(config)
  model = FiSVLA(c)
  obs = random_obs(c, 2, seed=6, lengths=[7, 5], targets=[2, 1])
  s2 = fast_jit(lambda p, o: model.apply({"params": p}, o, method=FiSVLA.system2))(params, obs)
  n_img = len(c.cameras) * (c.image_size // c.vision.patch_size) ** 2
  tm, tg = np.asarray(obs["token_mask"]), np.asarray(obs["target_mask"])
  want = np.concatenate([tm[:, :1] & ~tg[:, :1], np.ones((2, n_img), bool),
                         tm[:, 1:] & ~tg[:, 1:]], axis=1)
  np.testing.assert_array_equal(np.asarray(s2.latent_mask), want)
  # The vision-first layout gives other hidden states for the same params and tokens.
  other = fast_jit(lambda p, o: FiSVLA(micro_config().model).apply(
      {"params": p}, o, method=FiSVLA.system2))(params, obs)
  assert np.abs(np.asarray(other.logits) - np.asarray(s2.logits)).max() > 1e-3
  t, x = _draws(c, 2, 2, seed=8)
  prefix = lambda p, o: model.apply({"params": p}, s2.latent, s2.latent_mask, o, 2 * (1 + 2),
                                    method=FiSVLA.system1_prefix)
  cached = fast_jit(lambda p, o: model.apply({"params": p}, prefix(p, o), t, x,
                                             method=FiSVLA.system1_denoise))(params, obs)
  for i in range(2):
    ref = fast_jit(lambda p, o, i=i: model.apply(
        {"params": p}, s2.latent, s2.latent_mask, o, t[:, i], x[:, i],
        method=FiSVLA.system1))(params, obs)
    rel = np.abs(np.asarray(cached)[:, i] - np.asarray(ref)).max() / np.abs(np.asarray(ref)).max()
    assert rel <= 1e-5, (i, rel)


def test_official_action_head_and_embedders_match_timm():
  """``action_head_norm=True, s1_act="gelu_tanh"``: the action head is the official
  ``FinalLayer`` (timm's ``RmsNorm(eps=1e-6)`` then ``Mlp(D, D, A)`` with tanh-GELU) on the LLM's
  final-normed output, and the action / state embedders are its ``ActionEmbedder`` (timm ``Mlp``,
  tanh-GELU), computed here by timm itself on the same weights."""
  torch = pytest.importorskip("torch")
  timm_layers = pytest.importorskip("timm.layers")
  config = micro_config(**{"model.action_head_norm": True, "model.s1_act": "gelu_tanh"})
  c = config.model
  params = random_params(config)
  params["action_head_norm"]["scale"] = 1 + 0.1 * jnp.arange(c.llm.width) / c.llm.width
  rng = np.random.default_rng(3)
  h = rng.normal(size=(2, 3, c.llm.width)).astype(np.float32)
  x = rng.normal(size=(2, 3, c.action_dim)).astype(np.float32)
  model = FiSVLA(c)
  got_head = model.apply({"params": params}, jnp.asarray(h), method=lambda m, h: m._action_out(h))
  got_embed = model.apply({"params": params}, jnp.asarray(x),
                          method=lambda m, x: m.action_embed(x))

  def mlp(tree, d_in, d_hidden, d_out):
    m = timm_layers.Mlp(d_in, d_hidden, d_out, act_layer=lambda: torch.nn.GELU("tanh"))
    with torch.no_grad():
      for name, layer in (("fc1", m.fc1), ("fc2", m.fc2)):
        layer.weight.copy_(torch.as_tensor(np.asarray(tree[name]["kernel"]).T))
        layer.bias.copy_(torch.as_tensor(np.asarray(tree[name]["bias"])))
    return m

  with torch.no_grad():
    t = torch.as_tensor(h)
    final = params["llm"]["final_norm"]["scale"]
    t = torch.as_tensor(np.asarray(final)) * (t * torch.rsqrt(t.pow(2).mean(-1, keepdim=True)
                                                              + c.llm.norm_eps))
    norm = timm_layers.RmsNorm(c.llm.width, eps=1e-6)
    norm.weight.copy_(torch.as_tensor(np.asarray(params["action_head_norm"]["scale"])))
    ref_head = mlp(params["action_head"], c.llm.width, c.llm.width, c.action_dim)(norm(t))
    ref_embed = mlp(params["action_embed"], c.action_dim, c.llm.width, c.llm.width)(
        torch.as_tensor(x))
  np.testing.assert_allclose(np.asarray(got_head), ref_head.numpy(), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(got_embed), ref_embed.numpy(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("s2_layout", ["vision_first", "openvla"])
def test_official_system1_layout_by_hand_and_cache_exact(s2_layout):
  """``system1_layout="official"``: System 1's prefix is ``[latent's observation tokens (after
  BOS in the openvla layout) | fresh image | points | latent's prompt .. | state]``, RoPE
  positions counting only the valid tokens (checked against a hand-built layout), and the
  prefix-cached denoising equals the one-pass System 1 on it."""
  config = micro_config(**{"model.system1_layout": "official", "model.system2_layout": s2_layout})
  c = config.model
  params = random_params(config)
  model = FiSVLA(c)
  obs = random_obs(c, 2, seed=6, lengths=[7, 5], targets=[2, 1])
  apply = lambda method, *a: fast_jit(lambda p, *a: model.apply({"params": p}, *a,
                                                                method=method))(params, *a)
  s2 = apply(FiSVLA.system2, obs)
  x, valid, positions, start = apply(lambda m, la, lm, o: m._s1_prefix(la, lm, o), s2.latent,
                                     s2.latent_mask, obs)
  fresh = apply(lambda m, o: m._observation_tokens(o, ("image", "point_cloud")), obs)
  state = apply(lambda m, o: m._observation_tokens(o, ("state",)), obs)
  n_img = len(c.cameras) * (c.image_size // c.vision.patch_size) ** 2  # the slow image
  split = n_img + (1 if s2_layout == "openvla" else 0)
  n_fresh = fresh.shape[1]
  lat, lm = np.asarray(s2.latent), np.asarray(s2.latent_mask)
  want = np.concatenate([lat[:, :split], np.asarray(fresh), lat[:, split:], np.asarray(state)], 1)
  np.testing.assert_array_equal(np.asarray(x), want)
  want_valid = np.concatenate([lm[:, :split], np.ones((2, n_fresh), bool), lm[:, split:],
                               np.ones((2, 1), bool)], 1)
  np.testing.assert_array_equal(np.asarray(valid), want_valid)
  for row in range(2):  # the valid tokens count 0, 1, 2, ... in sequence order
    np.testing.assert_array_equal(np.asarray(positions)[row][want_valid[row]],
                                  np.arange(want_valid[row].sum()))
  np.testing.assert_array_equal(np.asarray(start), want_valid.sum(1))
  t, xs = _draws(c, 2, 2, seed=9)
  cached = apply(lambda m, la, lm, o: m.system1_denoise(
      m.system1_prefix(la, lm, o, 2 * (1 + c.action_chunk)), t, xs), s2.latent, s2.latent_mask,
      obs)
  for i in range(2):
    ref = apply(lambda m, la, lm, o, i=i: m.system1(la, lm, o, t[:, i], xs[:, i]), s2.latent,
                s2.latent_mask, obs)
    rel = np.abs(np.asarray(cached)[:, i] - np.asarray(ref)).max() / np.abs(np.asarray(ref)).max()
    assert rel <= 1e-5, (i, rel)


# --- 6. input validation ----------------------------------------------------------------------

def _bad(obs, **changes):
  out = {k: np.asarray(v) for k, v in obs.items()}
  for k, v in changes.items():
    if v is None:
      out.pop(k)
    else:
      out[k] = v
  return out


def test_validate_obs_accepts_the_contract(micro):
  c, obs = micro["c"], micro["obs"]
  models.validate_obs(obs, c, "s2", require_targets=True)
  models.validate_obs({k: obs[k] for k in ("images", "point_cloud", "state")}, c, "s1")


@pytest.mark.parametrize("system,change,pattern", [
    ("s1", dict(images=np.zeros((2, 1, 32, 32, 3), np.uint8)),
     r"obs\['images'\]: expected shape \[B, 1, 16, 16, 3\] uint8.*got \[2, 1, 32, 32, 3\] uint8"),
    ("s2", dict(images=np.zeros((2, 1, 16, 16, 3), np.float32)),
     r"obs\['images'\]: expected shape \[B, 1, 16, 16, 3\] uint8.*got \[2, 1, 16, 16, 3\] float32"),
    ("s1", dict(state=None),
     r"obs\['state'\]: missing; expected shape \[B, 7\] float32, got keys"),
    ("s2", dict(token_mask=None), r"obs\['token_mask'\]: missing; expected shape \[B, 12\] bool"),
    ("s1", dict(point_cloud=np.zeros((2, 32, 4), np.float32)),
     r"obs\['point_cloud'\]: expected shape \[B, 32, 3\] float32.*got \[2, 32, 4\] float32"),
    ("s1", dict(point_cloud=np.full((2, 32, 3), np.nan, np.float32)),
     r"obs\['point_cloud'\]: expected finite values of shape \[B, 32, 3\].*got shape \[2, 32, 3\]"
     r" with 64 non-finite"),
    ("s2", dict(tokens=np.zeros((2, 13), np.int32), token_mask=np.ones((2, 13), bool)),
     r"obs\['tokens'\]: expected shape \[B, L\] int32 with L <= text.max_len=12, got \[2, 13\]"),
    ("s2", dict(tokens=np.zeros((2, 12), np.int64)),
     r"obs\['tokens'\]: expected shape \[B, L\] int32.*got \[2, 12\] int64"),
    ("s1", dict(state=np.zeros((3, 7), np.float32)),
     r"obs\['state'\]: expected shape \[B, 7\] float32 \(batch 2, .*got \[3, 7\] float32"),
])
def test_validate_obs_names_the_input_and_both_shapes(micro, system, change, pattern):
  with pytest.raises(ValueError, match=pattern):
    models.validate_obs(_bad(micro["obs"], **change), micro["c"], system)


def test_text_longer_than_the_context_is_an_error():
  c = micro_config(**{"model.llm.max_seq_len": 14}).model  # 4 image tokens + 12 text > 14
  obs = random_obs(c, 1)
  with pytest.raises(ValueError, match=r"obs\['tokens'\]: expected shape \[B, L\] int32 with "
                                       r"L <= 10 \(llm.max_seq_len=14.*got \[1, 12\] int32"):
    models.validate_obs(obs, c, "s2")


def test_loss_validates_the_batch_in_eager_mode(micro):
  batch = random_batch(micro["c"], 2)
  batch["actions"] = batch["actions"][:, :1]
  with pytest.raises(ValueError, match=r"batch\['actions'\]: expected shape \[B=2, 2, 7\] "
                                       r"float32, got \[2, 1, 7\] float32"):
    losses.fis_loss(micro["params"], micro["c"], batch, jax.random.key(0))


# --- variants ---------------------------------------------------------------------------------

@pytest.mark.parametrize("s1_inputs,s2_inputs", [
    (("image", "state"), ("image", "language", "point_cloud")),  # paper variant 1
    (("image",), ("image", "language", "point_cloud", "state")),  # variant 2
    (("image", "point_cloud", "state"), ("image", "language", "point_cloud")),  # variant 3
])
def test_input_variants_run(micro, s1_inputs, s2_inputs):
  c = micro_config(system1_inputs=s1_inputs, system2_inputs=s2_inputs).model
  batch = random_batch(c, 2)
  key_of = {"image": "images", "point_cloud": "point_cloud", "state": "state"}
  batch["s1_obs"] = {key_of[i]: batch["s1_obs"][key_of[i]] for i in s1_inputs}  # only these
  # The same parameter tree as the default inputs: variants only re-route observations.
  loss, _ = jax.eval_shape(lambda p: losses.fis_loss(p, c, batch, jax.random.key(0)),
                           micro["params"])
  assert loss.shape == ()
  s2 = jax.eval_shape(lambda p: FiSVLA(c).apply({"params": p}, batch["s2_obs"],
                                                method=FiSVLA.system2), micro["params"])
  n_obs = 4 + (4 if "point_cloud" in s2_inputs else 0) + (1 if "state" in s2_inputs else 0)
  assert s2.latent.shape == (2, n_obs + c.text.max_len, c.llm.width)


@pytest.mark.parametrize("variant,own", [("autoregressive", set()),
                                         ("separate_head", {"diffusion_head"})])
def test_baseline_variants_params_and_loss(variant, own):
  config = micro_config(variant=variant)
  c = config.model
  params = jax.eval_shape(lambda r: fisjax.init_params(config, r), jax.random.key(0))
  assert own <= set(params) and not {"action_embed", "action_head"} & set(params)
  batch = random_batch(c, 2)
  loss, metrics = jax.eval_shape(lambda p: losses.fis_loss(p, c, batch, jax.random.key(0)),
                                 params)
  assert loss.shape == () and set(metrics) == {"loss", "l_fast", "l_slow",
                                               "action_token_accuracy"}


@pytest.mark.parametrize("variant,latent_norm", [("autoregressive", False), ("fis", True)])
def test_cached_decode_is_system2_greedy_token_by_token(variant, latent_norm):
  """The KV-cached greedy decode (``decode_actions``) writes what greedy decoding with the
  whole System 2 pass (:meth:`system2`, no cache) writes, one token at a time: the same
  logits at every step and the same action tokens, with the latent normed (``latent_norm``,
  fis7b's) or not. Rows of different prompt lengths."""
  from fisjax import tokenizers
  from fisjax.models import vlm

  config = micro_config(variant=variant, latent_norm=latent_norm, action_chunk=1,
                        **{"text.max_len": 24, "loss.plan_tokens": False})
  c = config.model
  model, params = models.get(c), random_params(config, seed=4)
  n, first = c.action_chunk * c.action_dim, c.llm.vocab_size - c.action_tokens.n_bins
  obs = random_obs(c, 2, seed=3, lengths=[5, 9], targets=[0, 0])
  del obs["target_mask"]
  whole = fast_jit(lambda p, o: model.teacher_forced(p, o).logits)
  tokens, mask = np.array(obs["tokens"]), np.array(obs["token_mask"])
  rows, ref_ids, ref_logits = np.arange(2), [], []
  for _ in range(n):
    last = mask.sum(1) - 1
    logits = np.asarray(whole(params, {**obs, "tokens": tokens, "token_mask": mask}))[rows, last]
    ids = first + np.argmax(logits[:, first:], axis=-1)
    tokens[rows, last + 1], mask[rows, last + 1] = ids, True
    ref_ids.append(ids)
    ref_logits.append(logits)

  @fast_jit
  def cached_logits(p, o, ids):  # the cached passes fed the reference's tokens
    cache, logits, position = model.apply(p, o, n, method=vlm.VLM.s2_prefill)
    out = [logits]
    for i in range(n - 1):
      logits, cache = model.apply(p, cache, ids[i], position + i, method=vlm.VLM.s2_decode_step)
      out.append(logits)
    return jnp.stack(out)

  got = np.asarray(cached_logits(params, obs, jnp.asarray(np.stack(ref_ids))))
  np.testing.assert_allclose(got, np.stack(ref_logits), rtol=1e-4, atol=1e-5)
  action = tokenizers.ActionTokenizer(c.llm.vocab_size, c.action_tokens.n_bins,
                                      c.action_tokens.low, c.action_tokens.high)
  want = action.decode(np.stack(ref_ids, axis=1)).reshape(2, c.action_chunk, c.action_dim)
  decoded = fast_jit(model.decode_actions)(params, obs)
  np.testing.assert_array_equal(np.asarray(decoded), want)


def _scripted_decoder(sequences, vocab):
  """``decode(cache, tokens, positions)`` of a model that writes ``sequences[b]`` (then eos id
  1 forever): one-hot logits of the next token of each row, whatever it was fed."""
  table = np.ones((len(sequences), 64), np.int32)
  for b, seq in enumerate(sequences):
    table[b, :len(seq)] = seq
  table = jnp.asarray(table)

  def logits_at(t):  # [B] next-token positions -> [B, V] one-hot logits
    return jax.nn.one_hot(table[jnp.arange(len(sequences)), t], vocab) * 10.0

  def decode(t, tokens, positions):
    del tokens, positions
    return logits_at(t + 1), t + 1

  return logits_at(jnp.zeros(len(sequences), jnp.int32)), decode


def test_greedy_action_tokens_write_the_plan_first_then_the_actions():
  """A model trained on ``prompt, plan, actions`` writes its plan before the action tokens:
  decoding collects the actions after it. A row that never writes actions is restricted to
  the action ids once its remaining steps equal its missing tokens. Without a plan budget
  every step is restricted to the action ids (the old behaviour)."""
  from fisjax.models.decoding import greedy_action_tokens

  vocab, first, n = 40, 30, 3
  sequences = [[5, 6, 7, 32, 31, 39, 1],  # a 3-token plan, then 3 actions, then eos
               [33, 34, 35, 1],  # actions at once
               [4, 4, 4, 4, 4, 4, 4, 4, 4, 4, 4, 4]]  # text forever
  logits, decode = _scripted_decoder(sequences, vocab)
  t0 = jnp.zeros(3, jnp.int32)
  tokens = np.asarray(greedy_action_tokens(logits, decode, t0, t0, n, first, text_steps=5))
  np.testing.assert_array_equal(tokens[0], [32, 31, 39])
  np.testing.assert_array_equal(tokens[1], [33, 34, 35])
  # Row 2: 5 text steps allowed, then forced onto the action ids (argmax among them of a
  # one-hot on id 4 is the first action id).
  np.testing.assert_array_equal(tokens[2], [first] * n)
  # No plan budget: restricted from the first step, so row 0's plan is never collected.
  tokens = np.asarray(greedy_action_tokens(logits, decode, t0, t0, n, first, text_steps=0))
  np.testing.assert_array_equal(tokens[1], [33, 34, 35])
  np.testing.assert_array_equal(tokens[0], [first] * n)
