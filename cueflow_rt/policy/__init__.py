"""System 1: the ``FlowPolicy`` protocol and the built-in flow-matching VLA.

Imports torch; the robot side never imports this package (the import contracts in
pyproject.toml, checked by scripts/test.sh).
"""

from cueflow_rt.policy.checkpoint import load_base, save_base
from cueflow_rt.policy.config import BaseConfig, tiny_base_config
from cueflow_rt.policy.data import Batch, FlowSample, collate_samples
from cueflow_rt.policy.model import CueflowVLA, PrefixCache
from cueflow_rt.policy.protocol import FlowPolicy, Observation, PolicySpec
from cueflow_rt.policy.sampling import integrate_torch, sample_actions
from cueflow_rt.policy.tokenizer import WordTokenizer

__all__ = [
    "BaseConfig",
    "Batch",
    "CueflowVLA",
    "FlowPolicy",
    "FlowSample",
    "Observation",
    "PolicySpec",
    "PrefixCache",
    "WordTokenizer",
    "collate_samples",
    "integrate_torch",
    "load_base",
    "sample_actions",
    "save_base",
    "tiny_base_config",
]
