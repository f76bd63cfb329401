"""The one small interface the server serves, as in openpi: ``infer`` and ``reset``."""

from __future__ import annotations

from collections.abc import Hashable
from typing import Any, Protocol, runtime_checkable

from cueflow_rt.runtime.spec import ActionSpec, ObservationSpec


@runtime_checkable
class Policy(Protocol):
    """Maps one observation to ``{"actions": (H, D) array, ...}``. Wrappers stack on it."""

    @property
    def observation_spec(self) -> ObservationSpec: ...

    @property
    def action_spec(self) -> ActionSpec: ...

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]: ...

    def reset(self) -> None: ...


@runtime_checkable
class PerClientPolicy(Protocol):
    """A policy whose state belongs to one client (the steered policy's tasks): the server
    answers each connection with ``infer_for(client, obs)``, ``client`` a token of that
    connection, and calls ``forget(client)`` when it ends. A task id one connection sent then
    means nothing to another."""

    def infer_for(self, client: Hashable, obs: dict[str, Any]) -> dict[str, Any]: ...

    def forget(self, client: Hashable) -> None: ...
