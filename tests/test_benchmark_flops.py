"""benchmarks/gpu_fis7b.py's model FLOPs: what a train step needs, frozen parts counted as such."""

import importlib.util
import os
import sys

import fisjax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bench(monkeypatch):
  monkeypatch.setattr(sys, "argv", ["gpu_fis7b.py"])  # it parses its arguments on import
  spec = importlib.util.spec_from_file_location("gpu_fis7b",
                                                os.path.join(ROOT, "benchmarks", "gpu_fis7b.py"))
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_frozen_parts_cost_forwards_and_activation_gradients_only(monkeypatch):
  """A weight product costs 1 forward + 1 for the activations' gradient (when a trained part
  lies below it) + 1 for its weight's (when it trains); attention 1 + 2 when any gradient passes
  it. So full fine-tuning is 3 forwards less the pixels' gradient, and frozen towers with LoRA
  on a frozen LLM (the 32-block fis7b run) cost less, more so the more is frozen."""
  bench = _bench(monkeypatch)
  assert bench._train_multipliers(True, True) == (3, 3)
  assert bench._train_multipliers(True, False) == (2, 3)  # the first trained layer
  assert bench._train_multipliers(False, True) == (2, 3)  # frozen, a trained part below
  assert bench._train_multipliers(False, False) == (1, 1)  # frozen, nothing below trains

  mc = fisjax.load_config(os.path.join(ROOT, "configs", "fis7b.py")).model
  text = 24
  full = bench.train_model_flops(mc, text)
  lora_mc = mc.copy_and_resolve_references()
  lora_mc.lora.rank, lora_mc.lora.freeze_base = 32, True
  lora = bench.train_model_flops(lora_mc, text, ("^vision/",))
  towers_only = bench.train_model_flops(mc, text, ("^vision/",))
  lora_only = bench.train_model_flops(lora_mc, text)

  with monkeypatch.context() as m:  # forward FLOPs: the benchmark's own product counts, 1 x
    m.setattr(bench, "_train_multipliers", lambda trains, below: (1, 1))
    forward = bench.train_model_flops(mc, text)
  vis = mc.vision.dino.width + mc.vision.siglip.width
  patch_embeddings = 2 * 2 * bench.num_vision_tokens(mc) * mc.vision.patch_size ** 2 * 3 * vis
  assert full == 3 * forward - patch_embeddings  # two images: System 2's and System 1's
  assert forward < lora < min(towers_only, lora_only) < max(towers_only, lora_only) < full
  # The LLM is most of the model: LoRA on it saves about one forward of it.
  assert 0.55 * full < lora < 0.75 * full
