"""Checkpoints: a directory with ``model.safetensors`` (weights and buffers) and ``config.json``
(the frozen config dataclass, tagged with a kind). Training runs add ``train_state.pt``
(optimizer, step, RNG states) beside the last checkpoint so they resume after an interruption.

Loading is strict: a missing or unexpected tensor is an error, never a silently partial model.

A checkpoint is written as one unit (:func:`checkpoint_unit`): every file goes to a ``.tmp``
beside its place and is fsynced, then ``manifest.pending.json`` - the step and the sha256 of
every file - is renamed into place (the commit point), the files are renamed over the old ones,
and the pending manifest becomes ``manifest.json``. A kill before the commit leaves the old
checkpoint whole (the ``.tmp`` files are garbage); a kill after it leaves a write that
:func:`complete_interrupted_write` finishes (every new file is on disk by then), which the
trainers do before they resume. Loading checks each file against ``manifest.json`` and refuses a
mismatch or an unfinished write (:class:`CheckpointError`). A directory without a manifest (a
checkpoint written before manifests existed) loads as before, unchecked.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal, TypeVar

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from cueflow_rt._rust import CueflowError
from cueflow_rt.policy.config import BaseConfig, read_config, write_config
from cueflow_rt.policy.errors import CheckpointKindError
from cueflow_rt.policy.model import CueflowVLA

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
TRAIN_STATE = "train_state.pt"
MANIFEST = "manifest.json"
PENDING = "manifest.pending.json"
BASE_KIND = "cueflow_base"
MANIFEST_FORMAT = 1
TMP = ".tmp"
LEROBOT_PREFIX = "lerobot:"  # a base given as lerobot:DIR must be a LeRobot policy directory
BaseCheckpointKind = Literal["cueflow_base", "lerobot"]


class CheckpointError(CueflowError, ValueError):
    """A checkpoint whose files do not belong together (a torn write), or one still being
    written."""


C = TypeVar("C")


def save_checkpoint(directory: str | Path, module: nn.Module, config: object, kind: str) -> Path:
    """Write weights and config (one unit, or part of the unit open on ``directory``)."""
    path = Path(directory)
    tensors = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    with checkpoint_unit(path):
        write_file(path, WEIGHTS, lambda tmp: save_file(tensors, str(tmp), metadata={"kind": kind}))
        write_file(path, CONFIG, lambda tmp: write_config(config, tmp, kind))
    return path


def load_checkpoint(
    directory: str | Path, cls: type[C], kind: str
) -> tuple[C, dict[str, torch.Tensor]]:
    path = Path(directory)
    verify_files(path, CONFIG, WEIGHTS)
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
    with checkpoint_unit(path, step=state.get("step")):
        write_file(path, TRAIN_STATE, lambda tmp: torch.save(state, tmp))


def load_train_state(directory: str | Path) -> dict[str, Any] | None:
    path = Path(directory) / TRAIN_STATE
    if not path.exists():
        return None
    verify_files(path.parent, TRAIN_STATE)
    # On the CPU first: every rank of a multi-GPU run reads it, onto its own device (the
    # optimizer moves each state to its parameter's), not all onto the GPU it was saved from.
    state: dict[str, Any] = torch.load(path, weights_only=True, map_location="cpu")
    return state


# ---- one checkpoint, one unit -------------------------------------------------------------------


class _Unit:
    """The files of one checkpoint, staged as ``.tmp`` beside their places until committed."""

    def __init__(self, directory: Path, step: int | None) -> None:
        self.directory, self.step = directory, step
        self.staged: dict[str, str] = {}  # name -> sha256

    def stage(self, name: str, write: Callable[[Path], object]) -> None:
        tmp = self.directory / (name + TMP)
        write(tmp)
        _fsync(tmp)
        self.staged[name] = file_sha256(tmp)

    def commit(self) -> None:
        files = {**_manifest_files(self.directory), **self.staged}
        pending = {"format": MANIFEST_FORMAT, "step": self.step, "files": files,
                   "staged": sorted(self.staged)}  # fmt: skip
        tmp = self.directory / (PENDING + TMP)
        tmp.write_text(json.dumps(pending, indent=2) + "\n")
        _fsync(tmp)
        os.replace(tmp, self.directory / PENDING)  # the commit point
        _fsync(self.directory)
        _roll_forward(self.directory, pending)

    def discard(self) -> None:
        for name in self.staged:
            (self.directory / (name + TMP)).unlink(missing_ok=True)


_open_units: dict[Path, _Unit] = {}


@contextlib.contextmanager
def checkpoint_unit(directory: str | Path, step: int | None = None) -> Iterator[None]:
    """Every :func:`write_file` into ``directory`` inside this block belongs to one checkpoint,
    committed at its end. Nested blocks on the same directory join the outer one."""
    path = Path(directory)
    key = path.resolve()
    outer = _open_units.get(key)
    if outer is not None:
        if step is not None:
            outer.step = step
        yield
        return
    path.mkdir(parents=True, exist_ok=True)
    unit = _open_units[key] = _Unit(path, step)
    try:
        yield
        unit.commit()
    except Exception:  # an error, not a kill: nothing of this unit stays behind
        unit.discard()
        raise
    finally:
        del _open_units[key]


def write_file(directory: str | Path, name: str, write: Callable[[Path], object]) -> None:
    """Writes ``name`` in ``directory`` with ``write(tmp_path)``, as part of the open unit (or
    as a unit of its own)."""
    with checkpoint_unit(directory):
        _open_units[Path(directory).resolve()].stage(name, write)


def complete_interrupted_write(directory: str | Path) -> bool:
    """Finishes a committed write a kill interrupted and removes the ``.tmp`` files of one that
    never committed; True when there was something to finish. For the writer (a trainer about
    to resume); loaders only check."""
    path = Path(directory)
    pending_path = path / PENDING
    if pending_path.exists():
        _roll_forward(path, json.loads(pending_path.read_text()))
        finished = True
    else:
        finished = False
    for leftover in path.glob("*" + TMP):  # staged, never committed
        leftover.unlink()
    return finished


def verify_files(directory: Path, *names: str) -> None:
    """Raises :class:`CheckpointError` unless each of ``names`` matches ``manifest.json``."""
    if (directory / PENDING).exists():
        raise CheckpointError(
            f"{directory}: a checkpoint write was interrupted; resuming the training finishes it"
        )
    files = _manifest_files(directory)
    if not (directory / MANIFEST).exists():
        return  # written before manifests: nothing to check against
    for name in names:
        expected = files.get(name)
        if expected is None:
            raise CheckpointError(f"{directory}: {name} is not part of the checkpoint's manifest")
        if not (directory / name).exists():
            raise CheckpointError(f"{directory}: {name} is missing (the manifest lists it)")
        if file_sha256(directory / name) != expected:
            raise CheckpointError(
                f"{directory}: {name} does not match the manifest: the files are from "
                "different writes (was the directory written by hand or by an older version?)"
            )


def manifest_step(directory: str | Path) -> int | None:
    """The step of the last committed checkpoint in ``directory`` (None: none recorded)."""
    path = Path(directory) / MANIFEST
    if not path.exists():
        return None
    step = json.loads(path.read_text()).get("step")
    return None if step is None else int(step)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _manifest_files(directory: Path) -> dict[str, str]:
    path = directory / MANIFEST
    if not path.exists():
        return {}
    manifest = json.loads(path.read_text())
    if manifest.get("format") != MANIFEST_FORMAT:
        raise CheckpointError(f"{path}: manifest format {manifest.get('format')!r} is unknown")
    return {str(k): str(v) for k, v in manifest["files"].items()}


def _roll_forward(directory: Path, pending: dict[str, Any]) -> None:
    """Moves the committed files into place (idempotent: a file already moved is skipped), then
    makes the pending manifest the manifest."""
    for name in pending["staged"]:
        tmp = directory / (name + TMP)
        if tmp.exists():
            os.replace(tmp, directory / name)
    _fsync(directory)
    os.replace(directory / PENDING, directory / MANIFEST)
    _fsync(directory)


def _fsync(path: Path) -> None:
    """Flushes a file's data, or a directory's entries (the renames), to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
