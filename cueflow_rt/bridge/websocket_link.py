"""``PolicyClient`` (the websocket client) as a :class:`~cueflow_rt.bridge.policy_link.PolicyLink`:
one connection attempt per call, so the observation loop owns the backoff between attempts (and
never sleeps in them)."""

from __future__ import annotations

from typing import Any

from cueflow_rt.runtime.client import LinkError, PolicyClient

__all__ = ["ClientLink"]


class ClientLink:
    def __init__(
        self, uri: str, *, api_key: str | None = None, connect_timeout_s: float = 2.0
    ) -> None:
        self.uri = uri
        self._api_key = api_key
        self._timeout = connect_timeout_s
        self._client: PolicyClient | None = None

    def reconnect(self) -> None:
        """One attempt; raises :class:`LinkError`."""
        if self._client is None:
            self._client = PolicyClient(
                self.uri, api_key=self._api_key, connect_timeout_s=self._timeout, retries=0
            )
        else:
            self._client.connect()

    @property
    def metadata(self) -> dict[str, Any]:
        if self._client is None:
            raise LinkError(f"{self.uri}: not connected")
        return self._client.metadata

    def infer(self, obs: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        if self._client is None:
            raise LinkError(f"{self.uri}: not connected")
        return self._client.infer(obs, timeout_s=timeout_s)

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
