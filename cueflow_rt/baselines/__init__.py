"""Baselines of the paper's Table 2 beside Base: a MOKA-like geometric dual system
(:mod:`cueflow_rt.baselines.geometric`) and a VP-VLA-style visual-prompt policy
(:mod:`cueflow_rt.baselines.visual_prompt`)."""
