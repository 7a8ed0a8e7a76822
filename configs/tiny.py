"""Tiny FiS-VLA that trains on 2 CPU cores in minutes on the built-in MJX suite.

    python train.py --config configs/tiny.py --workdir runs/tiny
    python eval.py  --config configs/tiny.py --workdir runs/tiny
    python train.py --config configs/tiny.py:variant1 --workdir runs/tiny_v1   # input variant 1
    python train.py --config configs/tiny.py:dagger --workdir runs/tiny_dagger  # + DAgger data

Every field is documented where it is defined; `configs/fis7b.py` starts from this file and
changes only values (mostly sizes). Units: metres, radians, pixels; images are uint8 RGB.
"""

import ml_collections

#: Which observations each system reads: ``(system1_inputs, system2_inputs)``. ``paper`` is
#: FiS-VLA; ``variant1``-``variant3`` are the paper's input variants (appendix, "input variants
#: of FiS-VLA"): 1 moves the point cloud to System 2; 2 also moves the state there; 3 gives the
#: point cloud to both systems. Chosen by the config string: ``configs/tiny.py:variant1``.
INPUT_VARIANTS = {
    "paper": (("image", "point_cloud", "state"), ("image", "language")),
    "variant1": (("image", "state"), ("image", "language", "point_cloud")),
    "variant2": (("image",), ("image", "language", "point_cloud", "state")),
    "variant3": (("image", "point_cloud", "state"), ("image", "language", "point_cloud")),
}


#: The DAgger round's dataset (``python -m fisjax.training.dagger``): the states a trained policy
#: reached, labelled by the expert. Normalised with the demonstrations' statistics (stats_from),
#: so that the policy un-normalises its actions with one set of them.
DAGGER_DATASET = dict(name="fisjax_sim_dagger", data_dir="data", weight=1.0,
                      mapping="fisjax_sim", version="", split="train", image_size=None,
                      stats_from="fisjax_sim")


def get_config(arg: str | None = None):
  """The config; ``arg`` (the part after ``:`` in ``--config configs/tiny.py:<arg>``) is
  comma-separated options: at most one entry of :data:`INPUT_VARIANTS` (default ``paper``) and
  ``dagger`` (also train on :data:`DAGGER_DATASET`, weight 1 beside the demonstrations')."""
  options = [a.strip() for a in (arg or "").split(",") if a.strip()]
  dagger = "dagger" in options
  variants = [a for a in options if a != "dagger"] or ["paper"]
  inputs = INPUT_VARIANTS.get(variants[0]) if len(variants) == 1 else None
  if inputs is None:
    raise ValueError(f"configs/tiny.py:{arg}: unknown input variant; expected one of "
                     f"{sorted(INPUT_VARIANTS)}, optionally with 'dagger' (e.g. "
                     "'variant1,dagger')")
  config = ml_collections.ConfigDict()
  config.seed = 0

  # ----------------------------------------------------------------------------------------------
  # The model (fisjax/models). Paper section 3.2.
  model = config.model = ml_collections.ConfigDict()
  # Views, in the order they are stacked on axis 1 of obs["images"]; the sim suite has "front"
  # and "wrist" (the collection renders these, "front" first: the point cloud is its depth's).
  model.cameras = ("front",)
  model.image_size = 64  # square images, pixels (the paper: 224)
  model.state_dim = 7  # ee xyz (m), ee roll/pitch/yaw (rad, relative to top-down), gripper (0..1)
  model.action_dim = 7  # dx, dy, dz (m), droll, dpitch, dyaw (rad), gripper (1 open, 0 closed)
  # How the model sees the translation (fisjax/actions.py): "relative" = the paper's offsets
  # [dx, dy, dz]; "absolute" = the target position state[:3] + offset, turned back into an
  # offset from the observed state before it leaves the policy (the robot always gets offsets).
  model.action_translation = "relative"
  model.action_chunk = 1  # H: actions predicted per System 1 call
  model.s1_blocks = 2  # k: System 1 = the last k LLM blocks (shared with System 2)
  model.slow_fast_ratio = 4  # n: System 2 runs once per n System 1 steps
  # Which observation each system sees: the paper's default, or its input variants 1-3
  # through the config string (INPUT_VARIANTS above). Subsets of ("image", "point_cloud",
  # "state") for System 1; System 2 always has "language".
  model.system1_inputs, model.system2_inputs = inputs
  # "fis" (the paper), "autoregressive" (OpenVLA-like: actions decoded from System 2 tokens), or
  # "separate_head" (CogACT-like: a diffusion head on System 2's final hidden state).
  model.variant = "fis"
  model.dtype = "float32"  # compute dtype ("bfloat16" for mixed precision); params stay float32

  model.vision = ml_collections.ConfigDict()
  model.vision.patch_size = 8
  # act: MLP activation, "gelu" (exact) or "gelu_tanh". SigLIP: HF uses gelu_tanh, timm (and so
  # Prismatic / OpenVLA / FiS-VLA checkpoints) exact gelu; DINOv2: exact gelu everywhere.
  model.vision.siglip = ml_collections.ConfigDict(
      dict(width=96, depth=3, heads=4, mlp_dim=384, act="gelu_tanh"))
  model.vision.dino = ml_collections.ConfigDict(
      dict(width=96, depth=3, heads=4, mlp_dim=384, num_registers=4, layer_scale_init=1.0,
           act="gelu"))
  # Features: HF hidden_states index (0 = embeddings, i = output of block i-1, negative from the
  # end): -2 = output of the second-to-last block, as Prismatic / the official code take them.
  # Only the blocks up to it are built.
  model.vision.feature_layer = -2
  # Starting value of both towers' position tables: "normal" (random, as timm / HF before
  # pretraining) or "sincos2d" (MAE's 2D sine-cosine table). sincos2d made the tiny policy learn
  # left-right far sooner (by step 800 its dy followed 75% of the demonstrations' variation
  # instead of 10%, `python -m fisjax.eval.offline`) but succeeded less in closed loop (0.163
  # vs 0.245, one run each; docs/results.md, 2026-12-18 morning), so it stays an option.
  model.vision.pos_embed_init = "normal"
  model.vision.norm_eps = 1e-6  # LayerNorm epsilon of both towers (SigLIP and DINOv2: 1e-6)
  # When a system reads both the image and the point cloud, the point tokens run through the
  # towers in the same pass as the image patches (packed, block-diagonal attention; equal up to
  # float rounding): every tower weight is read once per call instead of twice.
  model.vision.pack_points = True

  model.pointcloud = ml_collections.ConfigDict()
  model.pointcloud.num_points = 256  # points per cloud fed to the tokenizer
  model.pointcloud.num_groups = (64, 32, 16)  # FPS centres per tokenizer stage
  model.pointcloud.group_size = (16, 16, 16)  # kNN neighbours per centre, per stage
  model.pointcloud.random_centres = False  # True: random centres as the official code does
  # Workspace box ((xmin, ymin, zmin), (xmax, ymax, zmax)), world frame, metres: the clouds keep
  # only points inside it (in the data pipeline, from depth; in the policy; in the sim's own
  # clouds, for collection and eval). None keeps every seen surface (a typed None, so that
  # `--config.model.pointcloud.bounds="((0.2, -0.45, 0.005), (0.9, 0.45, 0.6))"` can set it).
  # That box puts all 256 points on the objects and the robot instead of ~10% (the rest is the
  # table top) and lowers L_fast, but did not raise success at 800 steps (docs/results.md,
  # "Cropping the point cloud ..."), so it is off here.
  model.pointcloud.bounds = ml_collections.config_dict.placeholder(tuple)
  # Farthest point sampling: "xla" = a lax loop (M - 1 iterations of small kernels), "pallas" =
  # one Pallas kernel per cloud (fisjax/models/fps_pallas.py; for the GPU, where the loop is
  # launch-bound at batch 1; interpret mode elsewhere, slow), "auto" = "pallas" on the GPU, "xla"
  # otherwise. All three give the same indices.
  model.pointcloud.fps = "xla"

  model.llm = ml_collections.ConfigDict()
  model.llm.vocab_size = 515  # byte tokenizer (3 specials + 256 bytes) + 256 action bins
  model.llm.width = 192
  model.llm.depth = 4
  model.llm.heads = 4
  model.llm.kv_heads = 4
  model.llm.mlp_dim = 512
  model.llm.rope_theta = 10000.0
  model.llm.norm_eps = 1e-5
  model.llm.max_seq_len = 512

  model.text = ml_collections.ConfigDict()
  model.text.tokenizer = "byte"  # "byte" or "sentencepiece"
  model.text.sentencepiece_model = ""  # path to a LLaMA tokenizer.model when "sentencepiece"
  model.text.prompt = "{instruction}\n"  # fis7b uses OpenVLA's "In: What action should ...?"
  model.text.max_len = 96  # prompt + plan + action tokens + eos, padded

  model.action_tokens = ml_collections.ConfigDict(dict(n_bins=256, low=-1.0, high=1.0))

  model.diffusion = ml_collections.ConfigDict()
  model.diffusion.num_timesteps = 100  # T
  model.diffusion.schedule = "squaredcos_cap_v2"  # or "linear"
  # Fresh (timestep, noise) draws per sample and step; they share System 1's prefix, so each
  # costs two tokens. The official code (and fis7b.py) uses 4; here 16: at 800 steps System 1's
  # actions on its own training data are 67 mm from the demonstrations instead of 91 mm
  # (`python -m fisjax.eval.offline`), for a 7% slower step (docs/results.md, 2026-12-18).
  model.diffusion.repeated_diffusion_steps = 16
  # What System 1's action head outputs and L_fast regresses: "epsilon" (the noise: the paper,
  # IDDPM, fis7b.py), "sample" (the clean action x0) or "v" (sqrt(abar) eps - sqrt(1 - abar) x0).
  # Here x0: at 800 steps it beat eps in both training seeds, 0.245 vs 0.122 and 0.127 vs 0.080
  # (docs/results.md, 2026-12-18 morning): eps-prediction's first DDIM step multiplies the
  # model's error by 2.4, and its gripper commands disagreed with the expert 5% of the time.
  model.diffusion.prediction = "sample"
  model.diffusion.sampler = "ddim"  # or "ddpm"
  # IDDPM respacing string: "ddim4" = {0, 25, 50, 75}; "trailing4" = {24, 49, 74, 99} starts at
  # the pure-noise end, but gave the same success (0.227 vs 0.245, docs/results.md).
  model.diffusion.sample_timesteps = "ddim4"
  model.diffusion.ddim_eta = 0.0
  # Clip each step's x0 estimate to [-c, c] (normalised units) before the update: IDDPM's
  # clip_denoised. 0 = never, as the official code samples (it clips only the final action).
  model.diffusion.clip_x0 = 0.0

  # The "separate_head" baseline's diffusion transformer (CogACT-like; unused by other variants).
  model.separate_head = ml_collections.ConfigDict(dict(width=128, depth=2, heads=4, mlp_dim=512))

  model.loss = ml_collections.ConfigDict()
  model.loss.use_slow = True  # L = L_fast + slow_weight * L_slow; False drops L_slow
  model.loss.slow_weight = 1.0
  model.loss.plan_tokens = True  # L_slow also on the language sub-task plan, where data has it

  # ----------------------------------------------------------------------------------------------
  # Data (fisjax/data). Paper section 3.4; DESIGN.md section 3.
  data = config.data = ml_collections.ConfigDict()
  data.datasets = (
      ml_collections.ConfigDict(dict(
          name="fisjax_sim",  # the built-in MJX suite's demonstrations
          # tfds data directory holding <name>/<version>/; from the command line:
          # --config.data.datasets[0].data_dir=/path (the tuple is indexed)
          data_dir="data",
          weight=1.0,
          mapping="fisjax_sim",  # feature-name mapping (fisjax/data/mappings.py)
          version="",  # tfds version folder to read; "" = the highest present
          split="train",  # tfds split name
          # Stored image size (H, W) when it differs from model.image_size: such images are
          # resized to the model's size. None: images must already be model.image_size.
          image_size=None,
          # Normalise with another dataset's statistics (a name listed before this one); ""
          # computes this dataset's own.
          stats_from="",
      )),
  )
  if dagger:
    data.datasets += (ml_collections.ConfigDict(DAGGER_DATASET),)
  # A named Open X-Embodiment mixture (fisjax/data/oxe.py: oxe_magic_soup, fis_pretrain, ...)
  # read from mixture_data_dir; when set it replaces data.datasets. mixture_skip leaves members
  # out (those not downloaded, or without a mapping yet).
  data.mixture = ""
  data.mixture_data_dir = ""
  data.mixture_skip = ()
  data.build_if_missing = True  # train.py collects the sim dataset first if it is absent
  data.episodes_per_task = 100
  # DART-style collection: std (m, per axis) of the noise on the executed translation at every
  # decision; the stored actions stay the expert's corrections (fisjax/sim/collect.py). 0: none.
  data.collect_action_noise = 0.0
  # ... plus this much std per metre of the expert's move (the approach, the carry get most).
  data.collect_action_noise_relative = 0.0
  # Global batch; each of P processes gets batch_size / P samples. 16 x 800 steps: ~10 min on
  # 2 CPU cores (622 s in the main job, compile included; docs/results.md). Batch 32 gave the
  # same samples/s (measured before the 2-D Dense of fisjax/models/layers.py).
  data.batch_size = 16
  data.shuffle_seed = 0  # seeds shuffling, System 2 offsets j, mixture draws, augmentation
  # Episodes decoded into memory at once per dataset and host: a smaller shard stays in memory
  # for the whole run; a larger one streams through blocks of this many episodes.
  data.cache_episodes = 2000
  data.prefetch = 2  # batches prepared ahead by a background thread (0: none)
  # Windows whose first action moves the end effector far appear more often in an epoch:
  # 1 + round(R |dxyz|) times, R per metre (0: each once). The long moves (the approach from the
  # home pose, the carry) are where a trained policy is furthest off (docs/results.md).
  data.repeats_per_metre = 0.0
  data.augment = False  # random shift + colour jitter of the training images
  data.augment_shift = 4  # pixels, max shift each way (edge-padded)
  data.augment_brightness = 0.2  # factors uniform in [1 - x, 1 + x]
  data.augment_contrast = 0.2
  data.augment_saturation = 0.2

  # ----------------------------------------------------------------------------------------------
  # Training (fisjax/training).
  train = config.train = ml_collections.ConfigDict()
  train.steps = 800  # optimizer updates (each of data.batch_size samples, the global batch)
  # Peak of the schedule: linear warmup, then cosine decay. 1e-3 for the tiny model's short
  # run (fis7b: 2e-5, as OpenVLA / FiS-VLA fine-tune).
  train.learning_rate = 1e-3
  train.warmup_steps = 50  # linear warmup from 0 over this many steps
  train.end_learning_rate = 0.0  # the cosine reaches this at train.steps
  train.adam_b1 = 0.9  # AdamW betas and epsilon (the optax / PyTorch defaults, as OpenVLA)
  train.adam_b2 = 0.999
  train.adam_eps = 1e-8
  train.weight_decay = 0.0  # AdamW decoupled decay; never on biases, norms, embeddings, tokens
  train.grad_clip = 1.0  # clip the global gradient norm to this; <= 0 disables clipping
  train.grad_accum_steps = 1  # micro-batches per step (data.batch_size must be a multiple)
  train.ema_decay = 0.0  # 0 disables the EMA of params; e.g. 0.999 keeps ema_params in the state
  train.log_every = 20  # steps between metrics.jsonl / TensorBoard records (window means)
  train.tensorboard = True  # also write TensorBoard event files into the workdir
  train.checkpoint_every = 200  # steps between checkpoints (and one at the end)
  train.keep_checkpoints = 3  # most recent checkpoints kept on disk
  # Device mesh: "data" replicates params, "fsdp" shards them (and both split the batch).
  train.mesh = ml_collections.ConfigDict(dict(data=-1, fsdp=1))  # -1: all remaining devices
  # Params (and their optimizer moments) of at least this many elements are sharded over "fsdp"
  # on their largest dimension that the fsdp size divides; smaller ones are replicated.
  train.fsdp_min_size = 2**14
  # JAX's persistent compilation cache, so that a resumed run does not compile its train step
  # again; "{workdir}" is replaced by the run's workdir, "" disables it.
  train.compilation_cache_dir = "{workdir}/xla_cache"

  # ----------------------------------------------------------------------------------------------
  # Simulation suite (fisjax/sim) and evaluation (fisjax/eval).
  sim = config.sim = ml_collections.ConfigDict()
  sim.tasks = "all"
  sim.mode = "keyframe"  # "keyframe" (the paper's RLBench protocol) or "dense"
  sim.image_size = 64
  sim.num_points = 256
  sim.domain = ml_collections.ConfigDict(dict(colours=False, lighting=False, distractors=0))

  evaluation = config.eval = ml_collections.ConfigDict()
  # Episodes per seed, run as one vmapped batch. Also the dataset collection's batch: eval.py
  # then loads the env programs that train.py's collection compiled (the compilation cache).
  evaluation.episodes = 20
  evaluation.seeds = 3
  evaluation.tasks = "all"
  evaluation.gifs_per_task = 2
  evaluation.temporal_ensemble = False
  return config
