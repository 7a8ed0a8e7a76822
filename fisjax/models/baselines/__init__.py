"""The paper's baselines as model variants: OpenVLA-like and CogACT-like (fisjax/models/interface.py)."""
