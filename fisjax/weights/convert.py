"""Convert pretrained checkpoints into fisjax params on disk.

::

    python -m fisjax.weights.convert --config configs/fis7b.py --from /ckpt/openvla-7b \\
        --out /ckpt/fis7b-init [--dtype bfloat16] [--allow-unexpected]

``--from`` may be given several times (e.g. a LLaMA-2 directory, a SigLIP and a DINOv2
checkpoint). Writes ``<out>/params`` (orbax), ``<out>/load_report.json`` and ``<out>/config.json``
(layout: :mod:`fisjax.weights.checkpoint`) and prints the report. Tensors are read one at a time;
the output is held in host memory in ``--dtype`` until written.
"""

from __future__ import annotations

import argparse
import sys

from fisjax.config import load_config, parse_overrides
from fisjax.weights import checkpoint
from fisjax.weights.load import CheckpointMismatch, load_pretrained


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m fisjax.weights.convert",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--config", required=True, help="a configs/*.py file")
  parser.add_argument("--from", dest="sources", action="append", required=True,
                      help="checkpoint file or directory (repeatable)")
  parser.add_argument("--out", required=True, help="output directory")
  parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
  parser.add_argument("--layout", default=None, help="force a source layout (one --from only)")
  parser.add_argument("--allow-unexpected", action="store_true",
                      help="warn about checkpoint keys no rule explains instead of failing")
  parser.add_argument("--set", dest="overrides", action="append", default=[],
                      metavar="FIELD=VALUE", help="config override, e.g. model.s1_blocks=4")
  args = parser.parse_args(argv)
  config = load_config(args.config, parse_overrides(args.overrides))
  try:
    params, report = load_pretrained(config, args.sources, dtype=args.dtype, layout=args.layout,
                                     allow_unexpected=args.allow_unexpected)
  except CheckpointMismatch as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  path = checkpoint.save_params(args.out, params, report, config)
  print(report.summary())
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
