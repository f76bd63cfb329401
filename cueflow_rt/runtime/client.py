"""The robot side's client: few dependencies (numpy, msgpack, websockets), no torch.

Speaks the same protocol as openpi's ``WebsocketClientPolicy``: the server's metadata arrives on
connect; each ``infer`` sends one observation and returns the reply. A text reply is the server
refusing the observation: it raises :class:`ServerError` with the server's words.

A ``wss://`` URI speaks TLS: the server's certificate is checked against the system's CAs, or
against ``ssl_context`` (e.g. ``ssl.create_default_context(cafile=...)`` for a site's own CA).
"""

from __future__ import annotations

import contextlib
import ssl
import time
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.sync.client import ClientConnection, connect

from cueflow_rt._rust import CueflowError
from cueflow_rt.runtime import wire
from cueflow_rt.runtime.spec import ActionSpec, ObservationSpec


class ServerError(CueflowError, RuntimeError):
    """The server refused an observation or its policy failed; the text is the server's."""


class LinkError(CueflowError, ConnectionError):
    """No server could be reached within the retry budget, or the link dropped mid-request."""


class PolicyClient:
    def __init__(
        self,
        uri: str,
        *,
        api_key: str | None = None,
        connect_timeout_s: float = 5.0,
        retries: int = 3,
        backoff_s: float = 0.2,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        self.uri = uri
        if ssl_context is not None and not uri.startswith("wss://"):
            raise ValueError(f"{uri}: a TLS context needs a wss:// URI")
        self._ssl = ssl_context
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else {}
        self._timeout = connect_timeout_s
        self._retries, self._backoff = retries, backoff_s
        self._ws: ClientConnection | None = None
        self._session = contextlib.ExitStack()  # owns the connection's context
        self.metadata: dict[str, Any] = {}
        self.connect()

    def connect(self) -> None:
        """(Re)connect with bounded exponential backoff; raises :class:`LinkError` at the end."""
        self.close()
        delay, last_error = self._backoff, "no attempt"
        for attempt in range(self._retries + 1):
            try:
                connection = connect(
                    self.uri,
                    additional_headers=self._headers,
                    open_timeout=self._timeout,
                    compression=None,
                    max_size=wire.MAX_MESSAGE_BYTES,
                    ssl=self._ssl,
                )
                self._ws = self._session.enter_context(connection)
                greeting = self._ws.recv(timeout=self._timeout)
                if isinstance(greeting, str):
                    raise ServerError(greeting)
                self.metadata = wire.unpack(greeting)
                return
            # The server said no (401, 503) or spoke something else (plain ws:// to a TLS port):
            # retrying won't help.
            except InvalidHandshake as error:
                raise LinkError(f"{self.uri}: {error}") from error
            except (OSError, TimeoutError, ConnectionClosed) as error:
                last_error = f"{type(error).__name__}: {error}"
            if attempt < self._retries:
                time.sleep(delay)
                delay *= 2
        raise LinkError(f"{self.uri}: no server after {self._retries + 1} attempts ({last_error})")

    @property
    def observation_spec(self) -> ObservationSpec:
        return ObservationSpec.from_dict(self.metadata["observation_spec"])

    @property
    def action_spec(self) -> ActionSpec:
        return ActionSpec.from_dict(self.metadata["action_spec"])

    def infer(self, obs: dict[str, Any], timeout_s: float | None = None) -> dict[str, Any]:
        if self._ws is None:
            raise LinkError("not connected")
        try:
            self._ws.send(wire.pack(obs))
            reply = self._ws.recv(timeout=timeout_s)
        except (OSError, TimeoutError, ConnectionClosed) as error:
            raise LinkError(f"{self.uri}: {type(error).__name__}: {error}") from error
        if isinstance(reply, str):
            raise ServerError(reply)
        result: dict[str, Any] = wire.unpack(reply)
        return result

    def reset(self) -> None:
        """Nothing to reset on the wire (as in openpi); kept for the Policy interface."""

    def close(self) -> None:
        self._session.close()
        self._ws = None
