"""FiS-VLA at the paper's sizes: LLaMA-2-7B, SigLIP-So400m/14 + DINOv2-L/14-reg4 at 224 px.

System 1 = the last 2 LLM blocks, slow:fast = 1:4, 1024 points, 4 DDIM steps. Starts from
`configs/tiny.py` and changes values only (mostly sizes), so both configs have the same fields.

    python train.py --config configs/fis7b.py:finetune --config.init.weights=/ckpt/openvla-7b

``finetune`` (combinable with tiny.py's options, e.g. ``:finetune,variant1``) is the authors'
fine-tuning recipe (CHEN-H01/Fast-in-Slow ``train.sh`` over ``conf/vla.py``'s
``prism-dinosiglip-224px+oxe+diffusion``), where it differs from ours: see :func:`_finetune`.
"""

import ml_collections

from fisjax.config import load_sibling


def _finetune(config):
  """The authors' fine-tuning run (train.sh, conf/vla.py), one setting a line."""
  train = config.train
  train.learning_rate = 2e-5  # LEARNING_RATE=2e-5
  train.warmup_steps = 0  # lr_scheduler_type "constant", warmup_ratio 0.0 ...
  train.end_learning_rate = 2e-5  # ... so the cosine runs from 2e-5 to 2e-5: constant
  train.weight_decay = 0.0  # weight_decay 0.0
  train.grad_clip = 1.0  # max_grad_norm 1.0
  config.data.batch_size = 48  # BATCH_SIZE=6 per GPU x NUM_GPUS=8 (global_batch_size 48)
  # FREEZE_VISON=false, FREEZE_LLM=false: everything trains (conf/vla.py's pretraining stage
  # freezes the vision backbone: --config.train.freeze='("^vision/",)').
  train.freeze = ()
  train.remat = "block"  # enable_gradient_checkpointing True (the LLM's blocks; ours: all blocks)
  # Frozen leaves (a --config.train.freeze, a LoRA base) in bf16, as Prismatic's FSDP strategy
  # casts a frozen vision backbone ("move to half precision"); the model computes in bf16 anyway.
  train.frozen_param_dtype = "bfloat16"
  train.mesh.data, train.mesh.fsdp = 1, -1  # train_strategy "fsdp-full-shard" over all GPUs
  config.data.augment = False  # --image_aug false
  return config


def get_config(arg: str | None = None):
  """The 7B config; ``arg`` as in ``configs/tiny.py`` (``configs/fis7b.py:variant1``), plus
  ``finetune`` (:func:`_finetune`)."""
  options = [a.strip() for a in (arg or "").split(",") if a.strip()]
  finetune = "finetune" in options
  arg = ",".join(a for a in options if a != "finetune") or None
  config = load_sibling(__file__, "tiny.py", arg)
  model = config.model
  model.image_size = 224  # pixels, the paper's
  model.dtype = "bfloat16"  # compute dtype; params stay float32
  model.s1_blocks = 2  # System 1 = the last 2 of the 32 LLaMA blocks
  model.system2_layout = "openvla"  # [BOS | vision | prompt], the sequence OpenVLA was trained on
  model.latent_norm = True  # System 1 reads the final-RMSNormed latent, as the official code
  model.system1_layout = "official"  # fresh image + points before the prompt's latents
  model.s1_act = "gelu_tanh"  # the official ActionEmbedder / FinalLayer GELU
  model.action_head_norm = True  # the official FinalLayer: RMSNorm, then D -> D -> A
  model.slow_fast_ratio = 4  # System 2 once per 4 System 1 steps (the paper's 1:4)
  model.vision.patch_size = 14  # pixels per patch side (224 px: 16 x 16 patches)
  # SigLIP So400m/14 (timm vit_so400m_patch14_siglip_224): 1152 wide, 27 blocks, MLP 4304.
  # Exact GELU as timm runs it (the Prismatic / FiS-VLA checkpoints); HF's SiglipVisionModel
  # uses "gelu_tanh".
  model.vision.siglip = ml_collections.ConfigDict(dict(width=1152, depth=27, heads=16,
                                                       mlp_dim=4304, act="gelu"))
  # DINOv2 ViT-L/14 with 4 registers (timm vit_large_patch14_reg4_dinov2).
  model.vision.dino = ml_collections.ConfigDict(dict(width=1024, depth=24, heads=16, mlp_dim=4096,
                                                     num_registers=4, layer_scale_init=1e-5,
                                                     act="gelu"))
  # CogACT's DiT-B head, for the "separate_head" baseline.
  model.separate_head = ml_collections.ConfigDict(dict(width=768, depth=12, heads=12,
                                                       mlp_dim=3072))
  model.diffusion.repeated_diffusion_steps = 4  # the official code's (tiny.py uses 16)
  model.diffusion.prediction = "epsilon"  # the paper's and the official code's (tiny.py: x0)
  model.pointcloud.num_points = 1024  # points per cloud
  # The authors' encoder at the sizes their code runs (Point_PN_scan's defaults and patchknn;
  # its YAML's num_group 64 / group_size 32 are never read): 1024 -> 512 -> 256 -> 128 centres,
  # 64 neighbours at every stage, E = 96, so 128 tokens of 768 channels.
  model.pointcloud.encoder = "official"
  model.pointcloud.num_groups = (512, 256, 128)  # centres per stage
  model.pointcloud.group_size = (64, 64, 64)  # kNN neighbours per centre, per stage
  model.pointcloud.embed_dim = 96
  model.pointcloud.blocks = (2, 1, 1)
  # The one-kernel Pallas FPS on the GPU, XLA elsewhere (docs/benchmarks.md, "GPU").
  model.pointcloud.fps = "auto"
  # LLaMA-2-7B: vocabulary, width, blocks, heads, KV heads, MLP width, longest sequence (tokens).
  model.llm.vocab_size = 32000
  model.llm.width = 4096
  model.llm.depth = 32
  model.llm.heads = 32
  model.llm.kv_heads = 32
  model.llm.mlp_dim = 11008
  model.llm.max_seq_len = 2048
  model.text.tokenizer = "sentencepiece"  # LLaMA's; model.text.sentencepiece_model names the file
  # OpenVLA's prompt; the trailing space encodes as LLaMA's bare "▁" piece (id 29871), which
  # OpenVLA's training put before the action tokens (fisjax/tokenizers.py, SentencePieceTokenizer).
  model.text.prompt = "In: What action should the robot take to {instruction}?\nOut: "
  model.text.max_len = 128  # text tokens: prompt + plan + action tokens + eos, padded
  config.sim.image_size = 224  # the sim renders at the model's size
  config.sim.num_points = 1024  # and gives clouds of the model's size
  config.data.batch_size = 256  # global batch, samples per step
  config.train.learning_rate = 2e-5  # peak, as OpenVLA / FiS-VLA fine-tune
  config.train.warmup_steps = 100  # linear warmup, steps
  config.train.steps = 2000  # set for the data at hand; tiny's 800 suits its own run only
  return _finetune(config) if finetune else config
