"""The built-in base's action expert through ``torch.compile`` (inductor), for serving on a CPU.

Why: a chunk is one prefix encoding and ``num_steps`` expert steps. At this model's size, one
step on a CPU core costs more in Python dispatch and per-operator overhead than in arithmetic;
inductor fuses the step's operators into generated code. The graphs are static (one per input
shape, gradient mode and flow-time form) and are made before the first request by
:func:`warm_up_expert`, so no request pays the compile. The weights stay the module's: the
compiled step reads the same parameters, and the eager method is one ``del`` away
(:func:`restore_expert`).
"""

from __future__ import annotations

import time

import torch

from cueflow_rt.policy.model import CueflowVLA, PrefixCache

_ATTRIBUTE = "expert_feature"


def is_compiled(base: CueflowVLA) -> bool:
    return _ATTRIBUTE in vars(base)


def compile_expert(base: CueflowVLA) -> None:
    """Shadow ``base.expert_feature`` with its compiled form (an instance attribute over the
    method, which ``step`` and training both call). Idempotent."""
    if not is_compiled(base):
        setattr(base, _ATTRIBUTE, torch.compile(base.expert_feature, dynamic=False))


def restore_expert(base: CueflowVLA) -> None:
    """Back to the eager method."""
    vars(base).pop(_ATTRIBUTE, None)


def warm_up_expert(base: CueflowVLA, prefix: PrefixCache, batch: int = 1) -> float:
    """Make every graph a served chunk can ask for, on ``prefix``: a whole-chunk flow time
    (plain sampling), a per-position one (committed prefixes, training-time real-time
    chunking), and the gradient of the first (inference-time real-time chunking's guidance).
    Returns the seconds it took."""
    c = base.config
    start = time.perf_counter()
    x = torch.zeros(batch, c.horizon, c.action_dim)
    with torch.no_grad():
        base.step(prefix, x, torch.full((batch,), 0.5))
        base.step(prefix, x, torch.full((batch, c.horizon), 0.5))
    with torch.enable_grad():
        guided = x.clone().requires_grad_(True)
        velocity, _ = base.step(prefix, guided, torch.full((batch,), 0.5))
        torch.autograd.grad(velocity.sum(), guided)
    return time.perf_counter() - start
