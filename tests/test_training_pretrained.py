"""Training from pretrained weights (``config.init.weights``): a tiny random HF LLaMA and timm
DINOv2 / SigLIP towers (built by the reference libraries, as tests/test_weights_prismatic.py
builds them), converted by fisjax, start a real FiS run with LoRA and frozen towers; the run's
step-0 loss is the converted params' loss computed here, it trains and resumes, and its policy
(adapters merged) acts as the NumPy-merged params do."""

import json
import os
import subprocess
import sys
from unittest import mock

import _data_fixtures as dfx
import _policy_fixtures as pfx
import jax
import ml_collections
import numpy as np
import pytest
import training_toy as toy

import fisjax
from fisjax import losses, weights
from fisjax.training import checkpoint, init_weights, logger, train_step, trainer

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
pytest.importorskip("timm")
import test_weights_prismatic as twp  # noqa: E402  (after the skips: it needs torch and timm)
from safetensors.torch import save_file  # noqa: E402


def model_config():
  return pfx.policy_config(**{"vision.siglip.act": "gelu"})  # timm's SigLIP: exact GELU


def write_sources(root, mc, width=None):
  """A HF LLaMA directory and two timm tower files at ``mc``'s sizes (LLM ``width`` if given)."""
  dino, siglip, _, _ = twp.openvla_modules(mc)
  c = mc.llm
  lm = twp.randomise(transformers.LlamaForCausalLM(transformers.LlamaConfig(
      hidden_size=width or c.width, num_attention_heads=c.heads, num_key_value_heads=c.kv_heads,
      intermediate_size=c.mlp_dim, num_hidden_layers=c.depth, vocab_size=c.vocab_size,
      rope_theta=c.rope_theta, rms_norm_eps=c.norm_eps, tie_word_embeddings=False))).eval()
  os.makedirs(root, exist_ok=True)
  lm.save_pretrained(os.path.join(root, "llama"), safe_serialization=True)
  for name, tower in (("dino", dino), ("siglip", siglip)):
    save_file({k: v.contiguous() for k, v in tower.state_dict().items()},
              os.path.join(root, f"{name}.safetensors"))
  return [os.path.join(root, p) for p in ("llama", "dino.safetensors", "siglip.safetensors")]


def run_config(root, conv):
  config = model_config()
  config.data.datasets = (ml_collections.ConfigDict(dict(
      name=pfx.DATASET, data_dir=os.path.join(root, "data"), weight=1.0, mapping="fisjax_sim",
      version="", split="train", image_size=None)),)
  config.data.batch_size, config.data.prefetch, config.data.build_if_missing = 2, 0, False
  for k, v in dict(steps=3, warmup_steps=1, learning_rate=1e-2, log_every=1, checkpoint_every=3,
                   tensorboard=False, ema_decay=0.0, compilation_cache_dir=toy.XLA_CACHE,
                   freeze=("^vision/",)).items():
    config.train[k] = v
  config.init.weights = (conv,)
  config.model.lora.rank, config.model.lora.targets = 2, ("q", "v", "down")
  return config


@pytest.mark.slow
def test_run_starts_from_converted_weights_trains_resumes_and_merges(tmp_path, capsys):
  from fisjax.data import rlds_writer
  from fisjax.inference import policy as policy_lib
  mc = model_config().model
  srcs = write_sources(str(tmp_path / "ref"), mc)
  params, report = weights.load_pretrained(model_config(), srcs)
  conv = str(tmp_path / "converted")
  weights.save_params(conv, params, report, model_config())  # python -m fisjax.weights.convert
  rlds_writer.write_rlds_dataset(
      str(tmp_path / "data"), pfx.DATASET,
      (dfx.sim_episode(i, mc.image_size, mc.pointcloud.num_points) for i in range(4)),
      rlds_writer.sim_features(image_size=mc.image_size, num_points=mc.pointcloud.num_points))
  config = run_config(str(tmp_path), conv)
  workdir = str(tmp_path / "run")
  with mock.patch.object(train_step, "jit_train_step", pfx._fast_jit_train_step):
    first = trainer.train(config, workdir, until_step=1, progress=False)
    printed = capsys.readouterr().out
    resumed = trainer.train(config, workdir, progress=False)
  assert f"init.weights: starting from {conv}" in printed and "left at init" in printed
  again = capsys.readouterr().out
  assert f"resuming from {workdir}/checkpoints/1" in again
  assert "config.init.weights is not read" in again and "init.weights: starting" not in again
  assert first["step"] == 1 and resumed["start_step"] == 1 and resumed["step"] == 3

  # The report: every param either mapped from a checkpoint key or left at init, with shapes.
  rep = json.loads(open(os.path.join(workdir, "init_report.json")).read())
  assert rep["mapped"]["llm/block_0/attn/q/kernel"] == {
      "from": "model.layers.0.self_attn.q_proj.weight", "shape": [32, 32]}
  tops = {p.split("/")[0] for p in rep["left_at_init"]}
  assert tops == set(twp.S1_MODULES) | {"projector"}  # separate towers + LLM: no projector
  assert rep["left_at_init"]["projector/fc1/kernel"] == [40, 160]
  assert len(rep["mapped"]) + len(rep["left_at_init"]) == len(weights.load.flatten(params))

  # Step 0's loss = the converted params' loss here: stored leaves from the directory, the rest
  # as init_params draws them with the run's init key; the first batch of a fresh loader.
  init_rng, train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
  stored = weights.load.flatten(weights.restore_params(conv))
  drawn = weights.load.flatten(fisjax.init_params(config, init_rng))
  start = weights.load.unflatten({p: drawn[p] if p in rep["left_at_init"] else stored[p]
                                  for p in stored})
  loader = trainer.make_loader(config, log=lambda *a: None)
  batch = next(loader)
  loader.close()
  rng0 = jax.random.fold_in(train_rng, 0)
  loss0 = pfx.fast_jit(lambda p, b: losses.fis_loss(p, config.model, b, rng0)[0])(start, batch)
  records = logger.read_metrics(workdir)  # the history as it stands (no resume markers)
  assert [r["step"] for r in records] == [1, 2, 3]
  np.testing.assert_allclose(records[0]["loss"], float(loss0), rtol=1e-5)

  # It trained: only the adapters and the non-LLM, non-vision parts moved.
  final = weights.load.flatten(jax.device_get(resumed["state"]["params"]))
  start = weights.load.flatten(start)
  for p, v in final.items():
    if p.startswith(("vision/", "llm/")):
      np.testing.assert_array_equal(v, start[p], err_msg=p)
  assert np.abs(final["lora/llm/block_2/mlp/down/b"]).max() > 0
  head = sorted(p for p in final if p.startswith("action_head/"))[0]
  assert not np.array_equal(final[head], start[head])

  # The policy of the run: adapters merged, the same actions as W + alpha / r * A @ B (NumPy).
  s = config.model.lora.alpha / config.model.lora.rank
  merged = {}
  for p, v in final.items():
    if p.startswith("lora/"):
      continue
    a = final.get(f"lora/{p[: -len('/kernel')]}/a")
    if a is not None:
      b = final[f"lora/{p[: -len('/kernel')]}/b"]
      v = (v.astype(np.float64) + s * a.astype(np.float64) @ b).astype(np.float32)
    merged[p] = v
  restored = policy_lib.load_policy(workdir)
  got = weights.load.flatten(jax.device_get(restored.params))
  assert sorted(got) == sorted(merged)
  fn = restored.policy_fn()
  obs = pfx.robot_obs(restored.config.model, 2, seed=5, policy=fn)
  key = jax.random.PRNGKey(7)
  ours, _ = pfx.fast_jit(fn)(restored.params, obs, key)
  ref, _ = pfx.fast_jit(fn)(weights.load.unflatten(merged), obs, key)
  np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), rtol=1e-5, atol=1e-6)
  # The export for shipping holds the same merged params.
  out = checkpoint.export_for_inference(workdir, str(tmp_path / "export"))
  exported = weights.load.flatten(checkpoint.load_for_inference(os.path.dirname(
      os.path.dirname(out)))["params"])
  for p, v in got.items():
    np.testing.assert_array_equal(np.asarray(exported[p]), np.asarray(v), err_msg=p)


def test_bad_sources_are_named_before_anything_compiles(tmp_path):
  config = model_config()
  target = jax.eval_shape(lambda r: fisjax.init_params(config, r), jax.random.PRNGKey(0))
  rng = jax.random.PRNGKey(0)

  def load(cfg, *paths):
    cfg.init.weights = tuple(paths)
    return init_weights.load(cfg, target, rng)

  with pytest.raises(ValueError, match=r"config.init.weights: '/nonexistent/ckpt' does not exist"):
    load(model_config(), "/nonexistent/ckpt")
  # A LLaMA of another width: named by setting, from its config.json.
  srcs = write_sources(str(tmp_path / "wide"), config.model, width=48)
  with pytest.raises(ValueError, match=r"hidden_size=48, config.model.llm.width=32"):
    load(model_config(), *srcs)
  # A timm tower of another width: the key and both shapes.
  cfg = pfx.policy_config(**{"vision.siglip.act": "gelu", "vision.dino.width": 24})
  with pytest.raises(weights.CheckpointMismatch, match=r"'cls_token' is \[1, 1, 16\] in the "
                     r"checkpoint; fisjax 'vision/dino/cls_token' \[1, 1, 24\] needs \[1, 1, 24\]"):
    weights.load_pretrained(cfg, srcs[1])
  # A converted directory of another depth: named by setting.
  conv = str(tmp_path / "conv")
  ok = write_sources(str(tmp_path / "ok"), config.model)
  params, report = weights.load_pretrained(config, ok)
  weights.save_params(conv, params, report, config)
  deeper = pfx.policy_config(**{"vision.siglip.act": "gelu", "llm.depth": 4})
  deep_target = jax.eval_shape(lambda r: fisjax.init_params(deeper, r), rng)
  deeper.init.weights = (conv,)
  with pytest.raises(ValueError, match=r"converted for config.model.llm.depth=3, this config has "
                     r"4: set --config.model.llm.depth=3"):
    init_weights.load(deeper, deep_target, rng)
  # The converted directory and the raw sources give the same start.
  a, ra = load(model_config(), conv)
  b, rb = load(model_config(), *ok)
  assert ra["left_at_init"] == rb["left_at_init"] and sorted(ra["mapped"]) == sorted(rb["mapped"])
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # train.py: the flag reaches the trainer, and the error comes before data or compilation.
  proc = subprocess.run([sys.executable, "train.py", "--config", "configs/tiny.py",
                         "--workdir", str(tmp_path / "w"), "--config.init.weights=/nonexistent"],
                        cwd=toy.ROOT, capture_output=True, text=True, timeout=300)
  assert proc.returncode == 1, proc.stderr[-3000:]
  assert "ConfigError: config.init.weights: '/nonexistent' does not exist" in proc.stderr
