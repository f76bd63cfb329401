"""``cueflow serve``'s transport: openpi's websocket protocol in front of a :class:`Policy`.

Per connection: the server sends its metadata (msgpack), then answers every observation with
``policy.infer(obs)`` plus ``server_timing``. A bad observation gets the error as a text frame
and its connection is closed with code 1011, as openpi does; other clients are not affected.
``GET /healthz`` answers 200. Binding anything but loopback requires an API key, which clients
send as ``Authorization: Api-Key <key>`` (openpi's client does).

Inference runs on one worker thread, so a policy need not be thread-safe and the event loop
stays free to serve health checks and other connections while a chunk is computed.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import logging
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from cueflow_rt.runtime import wire
from cueflow_rt.runtime.policy import Policy
from cueflow_rt.runtime.spec import ObservationError

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 1


class ServerConfigError(ValueError):
    """A server configuration that would be unsafe (e.g. a public bind without an API key)."""


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000  # openpi's default; 0 = pick a free port
    api_key: str | None = None
    max_clients: int = 8
    max_message_bytes: int = wire.MAX_MESSAGE_BYTES

    def check(self) -> None:
        if not _is_loopback(self.host) and not self.api_key:
            raise ServerConfigError(
                f"binding {self.host!r} exposes the policy beyond this machine: pass an API key"
            )
        if self.max_clients < 1:
            raise ServerConfigError("max_clients must be at least 1")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class PolicyServer:
    """Serves one policy to several bridges. Use :meth:`serve_forever` or :class:`ServerThread`."""

    def __init__(self, policy: Policy, config: ServerConfig | None = None) -> None:
        self.config = config or ServerConfig()
        self.config.check()
        self.policy = policy
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cueflow-infer")
        self._clients = 0
        self._metadata = wire.pack(self.metadata())

    def metadata(self) -> dict[str, Any]:
        return {
            "server": "cueflow_rt",
            "protocol_version": PROTOCOL_VERSION,
            "observation_spec": self.policy.observation_spec.to_dict(),
            "action_spec": self.policy.action_spec.to_dict(),
        }

    async def run(self, started: asyncio.Future[int] | None = None) -> None:
        """Serve until cancelled; `started` receives the bound port."""
        async with serve(
            self._handle,
            self.config.host,
            self.config.port,
            process_request=self._process_request,
            max_size=self.config.max_message_bytes,
            compression=None,
        ) as server:
            if started is not None:
                started.set_result(_bound_port(server))
            await server.serve_forever()

    def serve_forever(self) -> None:
        asyncio.run(self.run())

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.config.api_key and not _authorized(request.headers, self.config.api_key):
            return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        if self._clients >= self.config.max_clients:
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "too many clients\n")
        return None

    async def _handle(self, connection: ServerConnection) -> None:
        self._clients += 1
        try:
            await connection.send(self._metadata)
            await self._serve_client(connection)
        finally:
            self._clients -= 1

    async def _serve_client(self, connection: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        previous_total_ms = 0.0
        async for message in connection:
            start = time.perf_counter()
            try:
                if isinstance(message, str):
                    raise wire.WireError("observations are binary msgpack, not text")
                obs = self.policy.observation_spec.check(wire.unpack(message))
                result = await loop.run_in_executor(self._executor, self.policy.infer, obs)
            except (wire.WireError, ObservationError) as error:
                await _refuse(connection, f"{type(error).__name__}: {error}")
                return
            except Exception:  # the policy's own failure: report it to this client only
                log.exception("policy failed on an observation")
                await _refuse(connection, traceback.format_exc())
                return
            infer_ms = (time.perf_counter() - start) * 1e3
            result = {
                **result,
                "server_timing": {"infer_ms": infer_ms, "prev_total_ms": previous_total_ms},
            }
            await connection.send(wire.pack(result))
            previous_total_ms = (time.perf_counter() - start) * 1e3

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


def _authorized(headers: Headers, api_key: str) -> bool:
    sent = headers.get("Authorization", "")
    return sent.startswith("Api-Key ") and hmac.compare_digest(sent[8:].strip(), api_key)


async def _refuse(connection: ServerConnection, text: str) -> None:
    await connection.send(text)
    await connection.close(code=1011, reason="bad observation or policy error")


def _bound_port(server: Server) -> int:
    return int(next(iter(server.sockets)).getsockname()[1])


class ServerThread:
    """A :class:`PolicyServer` on a background event loop: for the demo and the tests."""

    def __init__(self, server: PolicyServer) -> None:
        self.server = server
        self._loop = asyncio.new_event_loop()
        self._task: asyncio.Task[None] | None = None
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="cueflow-serve", daemon=True
        )
        self.port = 0

    def __enter__(self) -> ServerThread:
        self._thread.start()
        started: asyncio.Future[int] = self._loop.create_future()

        def launch() -> None:
            self._task = self._loop.create_task(self.server.run(started))

        self._loop.call_soon_threadsafe(launch)
        self.port = asyncio.run_coroutine_threadsafe(_wait(started), self._loop).result(timeout=10)
        return self

    @property
    def uri(self) -> str:
        return f"ws://{self.server.config.host}:{self.port}"

    def __exit__(self, *exc: object) -> None:
        # Graceful: cancelling `serve_forever` closes every connection with 1001 (going away).
        asyncio.run_coroutine_threadsafe(self._stop(), self._loop).result(timeout=10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)
        self._loop.close()
        self.server.close()

    async def _stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


async def _wait(future: asyncio.Future[int]) -> int:
    return await future
