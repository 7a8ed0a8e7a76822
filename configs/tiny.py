"""Tiny FiS-VLA that trains on 2 CPU cores in minutes on the built-in MJX suite.

    python train.py --config configs/tiny.py --workdir runs/tiny
    python eval.py  --config configs/tiny.py --workdir runs/tiny
    python train.py --config configs/tiny.py:variant1 --workdir runs/tiny_v1   # input variant 1
    python train.py --config configs/tiny.py:dagger --workdir runs/tiny_dagger  # + DAgger data
    python train.py --config configs/tiny.py:oracle --workdir runs/tiny_oracle  # a diagnostic
    python train.py --config configs/tiny.py:wrist --workdir runs/tiny_wrist    # + wrist camera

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


#: The DAgger round's dataset (``python -m fisjax.datagen.dagger``): the states a trained policy
#: reached, labelled by the expert. Normalised with the demonstrations' statistics (stats_from),
#: so that the policy un-normalises its actions with one set of them.
DAGGER_DATASET = dict(name="fisjax_sim_dagger", data_dir="data", weight=1.0,
                      mapping="fisjax_sim", version="", split="train", image_size=None,
                      stats_from="fisjax_sim")


def get_config(arg: str | None = None):
  """The config; ``arg`` (the part after ``:`` in ``--config configs/tiny.py:<arg>``) is
  comma-separated options: at most one entry of :data:`INPUT_VARIANTS` (default ``paper``),
  ``dagger`` (also train on :data:`DAGGER_DATASET`, weight 1 beside the demonstrations') and
  ``oracle`` (the privileged-state diagnostic: the objects' poses in the state, its own sim
  dataset in ``data_oracle``; never a policy for a robot) and ``wrist`` (the wrist camera
  beside the front one, its own sim dataset in ``data_wrist``)."""
  options = [a.strip() for a in (arg or "").split(",") if a.strip()]
  dagger, oracle, wrist = "dagger" in options, "oracle" in options, "wrist" in options
  variants = [a for a in options if a not in ("dagger", "oracle", "wrist")] or ["paper"]
  inputs = INPUT_VARIANTS.get(variants[0]) if len(variants) == 1 else None
  if inputs is None:
    raise ValueError(f"configs/tiny.py:{arg}: unknown input variant; expected one of "
                     f"{sorted(INPUT_VARIANTS)}, optionally with 'dagger', 'oracle' and "
                     "'wrist' (e.g. 'variant1,dagger')")
  if wrist and oracle:
    raise ValueError(f"configs/tiny.py:{arg}: 'wrist' and 'oracle' each need a dataset of their "
                     "own; expected at most one of them")
  config = ml_collections.ConfigDict()
  config.seed = 0  # params init and the training PRNG; also the sim collection's seed

  # ----------------------------------------------------------------------------------------------
  # The model (fisjax/models). Paper section 3.2.
  model = config.model = ml_collections.ConfigDict()
  # Views, in the order they are stacked on axis 1 of obs["images"]; the sim suite has "front"
  # and "wrist" (the collection renders these, "front" first: the point cloud is its depth's).
  model.cameras = ("front", "wrist") if wrist else ("front",)
  model.image_size = 64  # square images, pixels (the paper: 224)
  model.state_dim = 7  # ee xyz (m), ee roll/pitch/yaw (rad, relative to top-down), gripper (0..1)
  # Sim only, a diagnostic: the task bodies' poses appended to the state (state_dim 7 + 18).
  model.privileged_state = oracle
  if oracle:
    model.state_dim = 7 + 18  # fisjax.sim.PRIVILEGED_DIM: two bodies x (xyz + 2 matrix columns)
  model.action_dim = 7  # dx, dy, dz (m), droll, dpitch, dyaw (rad), gripper (1 open, 0 closed)
  # How the model sees the translation (fisjax/actions.py): "relative" = the paper's offsets
  # [dx, dy, dz]; "absolute" = the target position state[:3] + offset, turned back into an
  # offset from the observed state before it leaves the policy (the robot always gets offsets).
  model.action_translation = "relative"
  model.action_chunk = 1  # H: actions predicted per System 1 call
  # The state the model reads: "measured" (the robot's, normalised) or "previous_action" (the
  # authors' RLBench evaluation: the action executed at the step before, normalised as actions;
  # zeros at an episode's first step; in training the dataset's a[t-1]).
  model.state_source = "measured"
  model.s1_blocks = 2  # k: System 1 = the last k LLM blocks (shared with System 2)
  model.slow_fast_ratio = 4  # n: System 2 runs once per n System 1 steps
  # Which observation each system sees: the paper's default, or its input variants 1-3
  # through the config string (INPUT_VARIANTS above). Subsets of ("image", "point_cloud",
  # "state") for System 1; System 2 always has "language".
  model.system1_inputs, model.system2_inputs = inputs
  # "fis" (the paper), "autoregressive" (OpenVLA-like: actions decoded from System 2 tokens), or
  # "separate_head" (CogACT-like: a diffusion head on System 2's final hidden state).
  model.variant = "fis"
  # System 2's order: "vision_first" [vision | BOS prompt] or "openvla" [BOS | vision | prompt].
  model.system2_layout = "vision_first"
  model.latent_norm = False  # True: the latent System 1 reads is final-RMSNormed (official code)
  # System 1's order: "appended" [latent | image | points | state] or "official" (the fresh
  # image and points after the latent's slow image, before its prompt; state last).
  model.system1_layout = "appended"
  model.s1_act = "gelu"  # System 1's MLPs (state, action, head): "gelu" or "gelu_tanh" (official)
  model.action_head_norm = False  # True: the official FinalLayer's RMSNorm before the action head
  model.dtype = "float32"  # compute dtype ("bfloat16" for mixed precision); params stay float32

  model.vision = ml_collections.ConfigDict()
  model.vision.patch_size = 8  # pixels per ViT patch side (64 px: 8 x 8 = 64 patches)
  # SigLIP and DINOv2 towers: width, blocks, heads, MLP width; act: MLP activation, "gelu"
  # (exact) or "gelu_tanh". SigLIP: HF uses gelu_tanh, timm (and so Prismatic / OpenVLA /
  # FiS-VLA checkpoints) exact gelu; DINOv2: exact gelu everywhere. Larger towers at 800 steps:
  # docs/experiments/model_size.md.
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
  # pretraining) or "sincos2d" (MAE's 2D sine-cosine table; docs/experiments/position_tables.md).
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
  # The encoder: "fisjax" (LayerNorm MLP stages, an xyz-MLP position, a linear map into SigLIP,
  # the towers' cls / register tokens in front) or "official" (the authors' Point-PN stages:
  # per-cloud BatchNorm, sin/cos offset embedding, a learned per-index token position, two
  # fused-GELU projectors, the towers without cls / register tokens; fisjax/models/point_pn.py).
  model.pointcloud.encoder = "fisjax"
  model.pointcloud.embed_dim = 12  # "official": raw-point embedding E (tokens E * 2^stages wide)
  model.pointcloud.blocks = (2, 1, 1)  # "official": residual blocks per stage
  # Workspace box ((xmin, ymin, zmin), (xmax, ymax, zmax)), world frame, metres: the clouds keep
  # only points inside it (in the data pipeline, from depth; in the policy; in the sim's own
  # clouds, for collection and eval). None keeps every seen surface (a typed None, so that
  # `--config.model.pointcloud.bounds="((0.2, -0.45, 0.005), (0.9, 0.45, 0.6))"` can set it).
  # Off here: docs/experiments/point_cloud_crop.md.
  model.pointcloud.bounds = ml_collections.config_dict.placeholder(tuple)
  # Farthest point sampling: "xla" = a lax loop (M - 1 iterations of small kernels), "pallas" =
  # one Pallas kernel per cloud (fisjax/models/fps_pallas.py; for the GPU, where the loop is
  # launch-bound at batch 1; interpret mode elsewhere, slow), "auto" = "pallas" on the GPU, "xla"
  # otherwise. All three give the same indices.
  model.pointcloud.fps = "xla"

  model.llm = ml_collections.ConfigDict()
  model.llm.vocab_size = 515  # byte tokenizer (3 specials + 256 bytes) + 256 action bins
  model.llm.width = 192  # hidden size
  model.llm.depth = 4  # transformer blocks (System 1 = the last s1_blocks of them)
  model.llm.heads = 4  # attention heads
  model.llm.kv_heads = 4  # key/value heads (< heads: grouped-query attention)
  model.llm.mlp_dim = 512  # SwiGLU hidden size
  model.llm.rope_theta = 10000.0  # RoPE base
  model.llm.norm_eps = 1e-5  # RMSNorm epsilon
  model.llm.max_seq_len = 512  # longest LLM sequence, tokens (prompt + observation tokens)

  model.text = ml_collections.ConfigDict()
  model.text.tokenizer = "byte"  # "byte" or "sentencepiece"
  model.text.sentencepiece_model = ""  # path to a LLaMA tokenizer.model when "sentencepiece"
  model.text.prompt = "{instruction}\n"  # fis7b uses OpenVLA's "In: What action should ...?"
  model.text.max_len = 96  # prompt + plan + action tokens + eos, padded

  # System 2's action tokens: uniform bins over [low, high] of the normalised action.
  model.action_tokens = ml_collections.ConfigDict(dict(n_bins=256, low=-1.0, high=1.0))

  model.diffusion = ml_collections.ConfigDict()
  model.diffusion.num_timesteps = 100  # T, training timesteps
  model.diffusion.schedule = "squaredcos_cap_v2"  # beta schedule: cosine, or "linear"
  # Fresh (timestep, noise) draws per sample and step; they share System 1's prefix, so each
  # costs two tokens. The official code (and fis7b.py) uses 4; 16 here:
  # docs/experiments/diffusion_head.md.
  model.diffusion.repeated_diffusion_steps = 16
  # What System 1's action head outputs and L_fast regresses: "epsilon" (the noise: the paper,
  # IDDPM, fis7b.py), "sample" (the clean action x0) or "v" (sqrt(abar) eps - sqrt(1 - abar) x0).
  # x0 here: docs/experiments/diffusion_head.md.
  model.diffusion.prediction = "sample"
  model.diffusion.sampler = "ddim"  # or "ddpm"
  # IDDPM respacing string: "ddim4" = {0, 25, 50, 75}; "trailing4" = {24, 49, 74, 99} starts at
  # the pure-noise end (docs/experiments/diffusion_head.md).
  model.diffusion.sample_timesteps = "ddim4"
  model.diffusion.ddim_eta = 0.0  # DDIM's eta: 0 = deterministic sampling
  # Clip each step's x0 estimate to [-c, c] (normalised units) before the update: IDDPM's
  # clip_denoised. 0 = never, as the official code samples (it clips only the final action).
  model.diffusion.clip_x0 = 0.0

  # LoRA on the LLM blocks (fisjax/models/lora.py): kernel + (alpha / rank) a @ b, merged into
  # the kernels for inference and export. rank 0 = off. targets: regexes over the blocks'
  # dense names (q, k, v, o, gate, up, down; or attn/q ...). freeze_base: the LLM's own weights
  # (blocks, embeddings, norms, LM head) stay fixed, only the adapters and non-LLM parts train.
  model.lora = ml_collections.ConfigDict(dict(
      rank=0, alpha=16.0, targets=("q", "k", "v", "o", "gate", "up", "down"), freeze_base=True))

  # The "separate_head" baseline's diffusion transformer (CogACT-like; unused by other variants).
  model.separate_head = ml_collections.ConfigDict(dict(width=128, depth=2, heads=4, mlp_dim=512))

  model.loss = ml_collections.ConfigDict()
  model.loss.use_slow = True  # L = L_fast + slow_weight * L_slow; False drops L_slow
  model.loss.slow_weight = 1.0  # weight of L_slow (docs/experiments/loss_weights.md)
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
  if oracle:  # its state differs: a dataset of its own
    data.datasets[0].data_dir = "data_oracle"
  if wrist:  # its observations have a second view: a dataset of its own
    data.datasets[0].data_dir = "data_wrist"
  if dagger:
    data.datasets += (ml_collections.ConfigDict(DAGGER_DATASET),)
  # A named Open X-Embodiment mixture (fisjax/data/oxe.py: oxe_magic_soup, fis_pretrain, ...)
  # read from mixture_data_dir; when set it replaces data.datasets. mixture_skip leaves members
  # out (those not downloaded, or without a mapping yet).
  data.mixture = ""
  data.mixture_data_dir = ""
  data.mixture_skip = ()
  data.build_if_missing = True  # train.py collects the sim dataset first if it is absent
  # Demonstrations collected per task (50 against 100: docs/experiments/steps_and_schedule.md).
  data.episodes_per_task = 100
  data.collect_workers = 0  # tasks collected at once (threads); 0: one per core
  # DART-style collection: std (m, per axis) of the noise on the executed translation at every
  # decision; the stored actions stay the expert's corrections. 0: none
  # (docs/experiments/dart_noise.md).
  data.collect_action_noise = 0.0
  # ... plus this much std per metre of the expert's move (the approach, the carry get most).
  data.collect_action_noise_relative = 0.0
  # Global batch (samples per step); each of P processes gets batch_size / P samples. Its
  # time on 2 cores: docs/benchmarks.md, "Model".
  data.batch_size = 16
  data.shuffle_seed = 0  # seeds shuffling, System 2 offsets j, mixture draws, augmentation
  # System 2's frame in training is j * stride steps back, j < slow_fast_ratio: "runner" takes
  # the runner's stride (H open loop, 1 with eval.temporal_ensemble), "steps" always 1.
  data.latent_age = "runner"
  # Episodes decoded into memory at once per dataset and host: a smaller shard stays in memory
  # for the whole run; a larger one streams through blocks of this many episodes.
  data.cache_episodes = 2000
  data.prefetch = 2  # batches prepared ahead by a background thread (0: none)
  # Windows whose first action moves the end effector far appear more often in an epoch:
  # 1 + round(R |dxyz|) times, R per metre (0: each once; docs/experiments/long_moves.md).
  data.repeats_per_metre = 0.0
  # Bounds of the action/state normalisation: "q01_q99" (OpenVLA's BOUNDS_Q99, the paper's) or
  # "min_max" (nothing clipped; a rare large action keeps its size: fisjax/data/normalization.py).
  # The suite's rotations lose most of their size to q01/q99 (the loader warns); min_max lifts
  # the GPU recipe by 0.08 (sim_gpu.py), not these 800 steps (0.192 over three seeds:
  # docs/experiments/normalisation_bounds.md).
  data.normalization = "q01_q99"
  data.augment = False  # random shift + colour jitter of the training images
  data.augment_shift = 4  # pixels, max shift each way (edge-padded)
  data.augment_brightness = 0.2  # factors uniform in [1 - x, 1 + x]
  data.augment_contrast = 0.2  # factors uniform in [1 - x, 1 + x]
  data.augment_saturation = 0.2  # factors uniform in [1 - x, 1 + x]

  # ----------------------------------------------------------------------------------------------
  # Where a fresh run's params come from (fisjax/training/init_weights.py). weights: () =
  # fisjax.init_params; else a directory written by `python -m fisjax.weights.convert`, or raw
  # checkpoints converted on the fly (HF LLaMA / SigLIP / DINOv2, timm, Prismatic / OpenVLA; a
  # tuple for several), e.g. --config.init.weights=/ckpt/openvla-7b. Leaves no source holds
  # start as init_params draws them; a run with checkpoints resumes from those instead.
  config.init = ml_collections.ConfigDict(dict(weights=()))

  # ----------------------------------------------------------------------------------------------
  # Training (fisjax/training).
  train = config.train = ml_collections.ConfigDict()
  # Optimizer updates (each of data.batch_size samples, the global batch); more steps:
  # docs/experiments/steps_and_schedule.md.
  train.steps = 800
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
  # Wall-clock budget in seconds (0 = none): past it, the run checkpoints at its next log step
  # and stops; running again resumes. The schedule still spans train.steps.
  train.time_limit_s = 0.0
  train.keep_checkpoints = 3  # most recent checkpoints kept on disk
  # Device mesh: "data" replicates params, "fsdp" shards them (and both split the batch).
  train.mesh = ml_collections.ConfigDict(dict(data=-1, fsdp=1))  # -1: all remaining devices
  # Params (and their optimizer moments) of at least this many elements are sharded over "fsdp"
  # on their largest dimension that the fsdp size divides; smaller ones are replicated.
  train.fsdp_min_size = 2**14
  # Regexes (re.search) over parameter paths ("vision/dino/block_0/attn/q/kernel") that the
  # optimizer leaves untouched, with no optimizer state; e.g. ("^vision/",) freezes both towers.
  train.freeze = ()
  # Rematerialisation: "block" recomputes every LLM / ViT block in the backward pass (less
  # activation memory, ~1/3 more compute) under remat_policy, a jax.checkpoint_policies name
  # ("nothing_saveable", "dots_saveable", ...); "none" keeps every activation.
  train.remat = "none"
  train.remat_policy = "nothing_saveable"
  # Storage dtype of the params (and so of Adam's moments): "float32" master weights or
  # "bfloat16" (half the memory, coarser updates). frozen_param_dtype: the frozen leaves' own
  # ("" = param_dtype); "bfloat16" there halves a frozen base without touching the updates.
  train.param_dtype = "float32"
  train.frozen_param_dtype = ""
  # JAX's persistent compilation cache, so that a resumed run does not compile its train step
  # again and eval.py loads the collection's env programs: "{user_cache}" is the per-user one
  # that eval.py also uses (~/.cache/fisjax/xla), "{workdir}" the run's workdir, "" none.
  train.compilation_cache_dir = "{user_cache}"

  # ----------------------------------------------------------------------------------------------
  # Simulation suite (fisjax/sim) and evaluation (fisjax/eval).
  sim = config.sim = ml_collections.ConfigDict()
  sim.tasks = "all"  # tasks to collect: "all" or comma-separated names (fisjax.sim.TASKS)
  sim.mode = "keyframe"  # "keyframe" (the paper's RLBench protocol) or "dense"
  sim.image_size = 64  # rendered camera images, pixels (square; must equal model.image_size)
  sim.num_points = 256  # points in the sim's own point clouds
  # Domain randomisation: random colours, lighting, and this many distractor objects.
  sim.domain = ml_collections.ConfigDict(dict(colours=False, lighting=False, distractors=0))

  evaluation = config.eval = ml_collections.ConfigDict()
  # Episodes per seed, run as one vmapped batch. Also the dataset collection's batch: eval.py
  # then loads the env programs that train.py's collection compiled (the compilation cache).
  evaluation.episodes = 20
  evaluation.seeds = 3  # evaluation seeds (initial states); success is averaged over them
  evaluation.tasks = "all"  # tasks to evaluate: "all" or comma-separated names
  evaluation.gifs_per_task = 2  # episodes per task saved as GIFs
  evaluation.temporal_ensemble = False  # System 1 every step, its overlapping chunks averaged
  evaluation.workers = 2  # tasks rolled out at once, a thread each (an MJX step uses one core)

  # The policy server (python -m fisjax.serve; docs/design.md, "Policy server").
  serve = config.serve = ml_collections.ConfigDict()
  # The client's observation keys -> fisjax's, "client=fisjax,..." (a prefix maps the keys under
  # it). LIBERO-style clients: "observation/image=images/front,observation/state=state".
  serve.obs_keys = ""
  return config
