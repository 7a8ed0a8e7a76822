"""FiS-VLA on the built-in MJX suite, sized and trained for one GPU.

    python train.py --config configs/sim_gpu.py --workdir runs/sim_gpu
    python eval.py  --config configs/sim_gpu.py --workdir runs/sim_gpu --tasks all

`configs/tiny.py` (same data, same options after ``:``) with a larger model and batch and more
steps; results and their cost in docs/results.md ("On one GPU") and
docs/experiments/gpu_scaling.md. The evaluation runs on the CPU as well.
"""

from fisjax.config import load_sibling


def get_config(arg: str | None = None):
  """configs/tiny.py's config for ``arg`` with the GPU recipe's sizes and schedule."""
  config = load_sibling(__file__, "tiny.py", arg)
  model = config.model
  for tower in (model.vision.siglip, model.vision.dino):
    tower.width, tower.depth, tower.mlp_dim = 128, 4, 512  # tiny: 96 x 3 blocks
  model.llm.width, model.llm.depth, model.llm.mlp_dim = 256, 6, 768  # tiny: 192 x 4 blocks
  model.pointcloud.fps = "auto"  # the Pallas kernel on a GPU, the XLA loop elsewhere
  config.data.batch_size = 64  # tiny: 16; the batch moved success most (gpu_scaling.md)
  # The data's min/max, not q01/q99 (tiny, the paper): q01/q99 clip away the rotation tasks'
  # single-step tilts; 0.533-0.552 over three seeds (H100, full schedule; 0.487-0.532 stopped
  # at ~5500 steps) against 0.435 (gpu_scaling.md).
  config.data.normalization = "min_max"
  config.train.steps = 6000  # 3000: 0.365-0.397 over three seeds; 6000: 0.435 (q01/q99, one seed)
  config.train.checkpoint_every = 1500
  return config
