"""Trains FiS-VLA: `python train.py --config configs/tiny.py --workdir runs/tiny`.

Not implemented yet: issue 4 (training) brings it. Exits with an error instead of pretending.
"""

import sys

if __name__ == "__main__":
  sys.exit("train.py is not implemented yet (issue 4: the train step, data and checkpoints).")
