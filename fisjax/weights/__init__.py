"""Pretrained weights: Hugging Face / timm / OpenVLA-Prismatic checkpoints -> fisjax params.

::

    params, report = fisjax.weights.load_pretrained(config, "/ckpt/openvla-7b")
    model, params = fisjax.weights.llama_from_hf("/ckpt/Llama-2-7b-hf")   # parity checks
    python -m fisjax.weights.convert --config configs/fis7b.py --from DIR --out DIR

Files: ``readers.py`` (lazy safetensors, sharded or not), ``mappings.py`` (one key table per
source layout), ``posembed.py`` (bicubic position-embedding resizing), ``load.py`` (the engine,
``load_pretrained``, ``LoadReport``), ``hf_llama.py`` (``llama_from_hf``), ``convert.py`` (the
command line, writing an orbax checkpoint), ``checkpoint.py`` (that checkpoint's layout).
"""

from fisjax.weights.checkpoint import restore_params, save_params
from fisjax.weights.hf_llama import llama_from_hf, llm_config_from_hf
from fisjax.weights.load import CheckpointMismatch, LoadReport, convert_checkpoint, load_pretrained
from fisjax.weights.mappings import LAYOUTS
from fisjax.weights.openvla_stats import read_dataset_statistics
from fisjax.weights.readers import Checkpoint, open_checkpoint

__all__ = ["load_pretrained", "LoadReport", "CheckpointMismatch", "convert_checkpoint",
           "llama_from_hf", "llm_config_from_hf", "open_checkpoint", "Checkpoint", "LAYOUTS",
           "save_params", "restore_params", "read_dataset_statistics"]
