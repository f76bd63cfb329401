"""Resolving a ``--dataset`` argument to a Dataset without importing the simulator up front.

``synthetic[:EPISODES]`` builds :class:`SyntheticFlowDataset` for the model's config (smoke
runs); ``synthetic-two[:EPISODES]`` the two-target set whose target only the cue tells. ``package.module:factory`` imports the module when called and returns
``factory(**kwargs)``, with ``kwargs`` from repeated ``--dataset-arg key=value`` (values stay
strings; the factory parses them). The simulator's corpora plug in this way.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence

from torch.utils.data import Dataset

from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.data import FlowSample
from cueflow_rt.policy.synthetic import SyntheticFlowDataset, TwoTargetDataset


def parse_dataset_args(pairs: Sequence[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--dataset-arg expects key=value, got {pair!r}")
        out[key] = value
    return out


def resolve_dataset(
    spec: str, config: BaseConfig, kwargs: dict[str, str] | None = None
) -> Dataset[FlowSample]:
    kwargs = kwargs or {}
    name, _, arg = spec.partition(":")
    if name in ("synthetic", "synthetic-two"):
        episodes = int(arg) if arg else 16
        cls = SyntheticFlowDataset if name == "synthetic" else TwoTargetDataset
        return cls(config, episodes=episodes, seed=int(kwargs.get("seed", 0)))
    if not arg:
        raise ValueError(f"dataset spec {spec!r}: expected 'synthetic[:N]' or 'module:factory'")
    factory = getattr(importlib.import_module(name), arg)
    dataset: Dataset[FlowSample] = factory(**kwargs)
    return dataset
