"""``python -m fisjax.serve --workdir RUN``: serve a training run's policy (see fisjax.serve).

    python -m fisjax.serve --workdir runs/tiny --port 8000 --asynchronous
    python -m fisjax.serve --workdir runs/tiny --host 0.0.0.0 \\
        --obs-keys observation/image=images/front,observation/state=state
"""

from __future__ import annotations

import fisjax  # noqa: F401  isort: skip  (sets XLA flags before JAX starts)

import argparse
import sys

from fisjax.inference import policy as policy_lib
from fisjax.serve import server


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m fisjax.serve", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--workdir", required=True, help="The training run (or a checkpoint step "
                 "directory) to serve.")
  p.add_argument("--host", default="127.0.0.1", help="Interface to listen on (127.0.0.1: this "
                 "machine only; 0.0.0.0: every interface).")
  p.add_argument("--port", type=int, default=8000, help="Port (0: any free port).")
  p.add_argument("--step", type=int, default=None, help="Checkpoint step (default: latest).")
  p.add_argument("--ema", action="store_true", help="Serve the EMA params.")
  p.add_argument("--slow-fast-ratio", type=int, default=None, help="Requests per System 2 "
                 "refresh (default: the model's slow_fast_ratio).")
  p.add_argument("--asynchronous", action="store_true", help="System 2 in a background thread "
                 "per connection: a request waits for it only at an episode's start.")
  p.add_argument("--obs-keys", default=None, help="client_key=fisjax_key,... (default: the "
                 "run's config.serve.obs_keys).")
  p.add_argument("--seed", type=int, default=0, help="Each episode's PRNG seed.")
  p.add_argument("--max-message-mb", type=float, default=64.0, help="Larger messages are "
                 "refused unread.")
  args = p.parse_args(argv)
  try:
    policy = policy_lib.load_policy(args.workdir, step=args.step, ema=args.ema)
  except (FileNotFoundError, KeyError, ValueError) as e:
    print(f"fisjax.serve: cannot load a policy from {args.workdir}: {e}", file=sys.stderr)
    return 1
  try:
    server.serve(policy, host=args.host, port=args.port, slow_fast_ratio=args.slow_fast_ratio,
                 asynchronous=args.asynchronous, obs_keys=args.obs_keys, seed=args.seed,
                 max_message_mb=args.max_message_mb)
  except (ValueError, OSError) as e:
    print(f"fisjax.serve: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
