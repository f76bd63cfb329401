"""Checkpoints: a directory with ``model.safetensors`` (weights and buffers) and ``config.json``
(the frozen config dataclass, tagged with a kind). Training runs add ``train_state.pt``
(optimizer, step, RNG states) beside the last checkpoint so they resume after an interruption.

Loading is strict: a missing or unexpected tensor is an error, never a silently partial model.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal, TypeVar

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from cueflow_rt.policy.config import BaseConfig, read_config, write_config
from cueflow_rt.policy.errors import CheckpointKindError
from cueflow_rt.policy.model import CueflowVLA

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
TRAIN_STATE = "train_state.pt"
BASE_KIND = "cueflow_base"
LEROBOT_PREFIX = "lerobot:"  # a base given as lerobot:DIR must be a LeRobot policy directory
BaseCheckpointKind = Literal["cueflow_base", "lerobot"]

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


def base_checkpoint_kind(reference: str | Path) -> tuple[BaseCheckpointKind, Path]:
    """Which loader a base reference needs, and its directory: ``lerobot:DIR`` or a directory
    whose ``config.json`` is LeRobot's (a policy ``type`` and ``input_features``) is a LeRobot
    policy; a ``cueflow_base`` checkpoint is the built-in base. Anything else raises
    :class:`CheckpointKindError` naming the file and the kinds a base can be."""
    text = str(reference)
    forced = text.startswith(LEROBOT_PREFIX)
    path = Path(text[len(LEROBOT_PREFIX) :] if forced else text)
    config_path = path / CONFIG
    expected = f"expected a {BASE_KIND!r} checkpoint or a LeRobot policy (lerobot:DIR)"
    try:
        payload = json.loads(config_path.read_text())
    except (OSError, ValueError) as error:
        raise CheckpointKindError(
            f"{config_path}: not readable as JSON ({error}); {expected}"
        ) from error
    if not isinstance(payload, dict):
        raise CheckpointKindError(f"{config_path} holds no JSON object; {expected}")
    lerobot = isinstance(payload.get("type"), str) and "input_features" in payload
    if lerobot:
        return "lerobot", path
    if forced:
        raise CheckpointKindError(
            f"{config_path} is not a LeRobot policy config (no 'type' and 'input_features')"
        )
    if payload.get("kind") == BASE_KIND:
        return "cueflow_base", path
    raise CheckpointKindError(f"{config_path} holds a {payload.get('kind')!r} config; {expected}")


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
