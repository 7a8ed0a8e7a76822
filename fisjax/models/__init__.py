"""The FiS-VLA model: vision towers, point tokenizer, LLaMA, and the System 1 / System 2 wiring.

    from fisjax.models import FiSVLA, init_params, validate_obs
"""

from fisjax.models.fis import (FiSVLA, S1Prefix, S2Output, check_config, dummy_obs,
                               init_params, validate_obs)

__all__ = ["FiSVLA", "S1Prefix", "S2Output", "check_config", "dummy_obs", "init_params",
           "validate_obs"]
