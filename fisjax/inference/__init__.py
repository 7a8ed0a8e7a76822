"""Inference: the jittable ``policy_fn``, restoring trained policies, closed-loop runners.

    policy = fisjax.load_policy("runs/tiny")          # params, config, norm_stats
    policy_fn = policy.policy_fn()                     # = fisjax.make_policy_fn(config, stats)
    actions, aux = jax.jit(policy_fn)(policy.params, obs)
    runner = Runner(policy_fn, policy.params, asynchronous=True)   # one real robot
"""

from fisjax.inference.policy import Policy, PolicyFn, from_sim_obs, load_policy, make_policy_fn
from fisjax.inference.runner import ControlLoop, LoopState, Runner

__all__ = ["Policy", "PolicyFn", "from_sim_obs", "load_policy", "make_policy_fn", "ControlLoop",
           "LoopState", "Runner"]
