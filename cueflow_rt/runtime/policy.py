"""The one small interface the server serves, as in openpi: ``infer`` and ``reset``."""

from __future__ import annotations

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
