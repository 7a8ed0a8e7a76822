"""Evaluates a trained policy in batched MJX environments.

Not implemented yet: issue 5 (evaluation) brings it. Exits with an error instead of pretending.
"""

import sys

if __name__ == "__main__":
  sys.exit("eval.py is not implemented yet (issue 5: policy_fn, the runner and batched eval).")
