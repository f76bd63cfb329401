"""The cue adapter that steers a frozen ``FlowPolicy`` (paper §3.3): cue encoder, projection
heads, FiLM head, losses, steered sampling and the phase schedule of the steering strength.

Imports torch; the robot side never imports this package (the import contracts in
pyproject.toml, checked by scripts/test.sh).
"""

from cueflow_rt.steer.adapter import CueAdapter, CueContext, load_adapter, save_adapter
from cueflow_rt.steer.config import AdapterConfig
from cueflow_rt.steer.objective import ContrastiveConfig, LossWeights, adapter_objective
from cueflow_rt.steer.predictor import ChunkPredictor
from cueflow_rt.steer.sampling import SteeredSampler, SteerOptions
from cueflow_rt.steer.schedule import ConstantStrength, PhaseSchedule

__all__ = [
    "AdapterConfig",
    "ChunkPredictor",
    "ConstantStrength",
    "ContrastiveConfig",
    "CueAdapter",
    "CueContext",
    "LossWeights",
    "PhaseSchedule",
    "SteerOptions",
    "SteeredSampler",
    "adapter_objective",
    "load_adapter",
    "save_adapter",
]
