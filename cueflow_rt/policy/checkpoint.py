"""Checkpoints: a directory with ``model.safetensors`` (weights and buffers) and ``config.json``
(the frozen config dataclass, tagged with a kind). Training runs add ``train_state.pt``
(optimizer, step, RNG states) beside the last checkpoint so they resume after an interruption.

Loading is strict: a missing or unexpected tensor is an error, never a silently partial model.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from cueflow_rt.policy.config import BaseConfig, read_config, write_config
from cueflow_rt.policy.model import CueflowVLA

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
TRAIN_STATE = "train_state.pt"
BASE_KIND = "cueflow_base"

C = TypeVar("C")


def save_checkpoint(directory: str | Path, module: nn.Module, config: object, kind: str) -> Path:
    """Write weights and config; replaces the files atomically so an interruption mid-write
    leaves the previous checkpoint readable."""
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    _atomic(path / WEIGHTS, lambda tmp: save_file(tensors, str(tmp), metadata={"kind": kind}))
    _atomic(path / CONFIG, lambda tmp: write_config(config, tmp, kind))
    return path


def load_checkpoint(
    directory: str | Path, cls: type[C], kind: str
) -> tuple[C, dict[str, torch.Tensor]]:
    path = Path(directory)
    config = read_config(cls, path / CONFIG, kind)
    return config, load_file(str(path / WEIGHTS))


def save_base(directory: str | Path, model: CueflowVLA) -> Path:
    return save_checkpoint(directory, model, model.config, BASE_KIND)


def load_base(directory: str | Path, device: torch.device | str = "cpu") -> CueflowVLA:
    config, state = load_checkpoint(directory, BaseConfig, BASE_KIND)
    model = CueflowVLA(config)
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


def save_train_state(directory: str | Path, state: dict[str, Any]) -> None:
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    _atomic(path / TRAIN_STATE, lambda tmp: torch.save(state, tmp))


def load_train_state(directory: str | Path) -> dict[str, Any] | None:
    path = Path(directory) / TRAIN_STATE
    if not path.exists():
        return None
    state: dict[str, Any] = torch.load(path, weights_only=True)
    return state


def _atomic(target: Path, write: Any) -> None:
    tmp = target.with_name(target.name + ".tmp")
    write(tmp)
    os.replace(tmp, target)
