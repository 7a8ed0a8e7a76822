"""fisjax: Fast-in-Slow (FiS-VLA) in JAX/Flax.

System 2 is a whole vision-language model run at a low rate; System 1 is the last ``s1_blocks``
transformer blocks of that same model (the same parameters), run at every control step on the
cached System 2 latent plus fresh observations, and trained with a diffusion loss beside System
2's next-token loss.

Public API::

    config = fisjax.load_config("configs/tiny.py", {"model.s1_blocks": 2})
    params = fisjax.init_params(config, jax.random.key(0))
    fisjax.count_params(params)
"""

# Must come before anything imports JAX's backends: see fisjax/_xla_flags.py.
from fisjax import _xla_flags  # noqa: F401  isort: skip

import importlib

from fisjax.config import apply_overrides, load_config, parse_overrides
from fisjax.utils import count_params

__version__ = "0.1.0"

# Heavier entry points are imported on first use, so `import fisjax` stays cheap.
_LAZY = {
    "init_params": "fisjax.models",
    "make_policy_fn": "fisjax.inference.policy",
    "load_policy": "fisjax.inference.policy",
}


# `fisjax.sim.make(...)`, `fisjax.weights.load_pretrained(...)`, ... after a plain `import fisjax`.
_SUBPACKAGES = ("data", "datagen", "eval", "inference", "models", "sim", "training",
                "weights")


def __getattr__(name):
  if name in _LAZY:
    return getattr(importlib.import_module(_LAZY[name]), name)
  if name in _SUBPACKAGES:
    return importlib.import_module(f"fisjax.{name}")
  raise AttributeError(f"module 'fisjax' has no attribute {name!r}")


__all__ = ["load_config", "apply_overrides", "parse_overrides", "count_params", *_LAZY]
