"""``cueflow serve``'s transport: openpi's websocket protocol in front of a :class:`Policy`.

Per connection: the server sends its metadata (msgpack), then answers every observation with
``policy.infer(obs)`` plus ``server_timing``. A bad observation gets the error as a text frame
and its connection is closed with code 1011, as openpi does; other clients are not affected.
The text is one line, ``<code>: <type>: <message>``, with a stable code (:class:`ErrorCode`);
a traceback goes to the server's log, never to the client. ``GET /healthz`` answers 200.
Binding anything but loopback requires an API key, which clients send as
``Authorization: Api-Key <key>`` (openpi's client does); with ``tls_cert``/``tls_key`` the
server speaks ``wss://``, so the key does not cross the network in clear.

Messages are decoded on a worker thread within limits sized from the observation spec
(:meth:`~cueflow_rt.runtime.spec.ObservationSpec.wire_limits`), so a hostile message can
neither blow up memory nor stall the event loop. Inference runs on one other worker thread, so
a policy need not be thread-safe and the event loop stays free to serve health checks and other
connections while a chunk is computed. A connection that sends no request for
``idle_timeout_s`` (after connecting or after its last reply) is closed, so idle clients cannot
hold every slot; one that leaves while its chunk is computed has the chunk dropped (a request
still queued never runs).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import hmac
import ipaddress
import itertools
import logging
import ssl
import threading
import time
from collections.abc import Hashable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from cueflow_rt._rust import CueflowError
from cueflow_rt.runtime import wire
from cueflow_rt.runtime.policy import PerClientPolicy, Policy
from cueflow_rt.runtime.spec import ObservationError

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 1


class ServerConfigError(CueflowError, ValueError):
    """A server configuration that would be unsafe (e.g. a public bind without an API key)."""


class ErrorCode(enum.StrEnum):
    """The first word of an error text frame: what went wrong, stable across versions."""

    BAD_MESSAGE = "bad_message"  # not msgpack-numpy, or beyond the wire limits
    BAD_OBSERVATION = "bad_observation"  # decoded, but not an observation the policy takes
    POLICY_REFUSED = "policy_refused"  # the policy refused it with a typed error
    INTERNAL = "internal"  # anything else: the details are in the server's log only


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000  # openpi's default; 0 = pick a free port
    api_key: str | None = None
    max_clients: int = 8
    max_message_bytes: int = wire.MAX_MESSAGE_BYTES
    # A bridge asks every few action steps (well under a second); a minute without a request
    # is a client holding a slot. The bridge reconnects on its own when it is closed.
    idle_timeout_s: float = 60.0
    tls_cert: str | None = None  # PEM certificate chain: serve wss://
    tls_key: str | None = None  # its private key (PEM)

    def check(self) -> None:
        if not is_loopback(self.host) and not self.api_key:
            raise ServerConfigError(
                f"binding {self.host!r} exposes the policy beyond this machine: pass an API key"
            )
        if self.max_clients < 1:
            raise ServerConfigError("max_clients must be at least 1")
        if not self.idle_timeout_s > 0:
            raise ServerConfigError("idle_timeout_s must be positive")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ServerConfigError("TLS needs both a certificate and its key")

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    def ssl_context(self) -> ssl.SSLContext | None:
        if self.tls_cert is None:
            return None
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        try:
            context.load_cert_chain(self.tls_cert, self.tls_key)
        except (OSError, ssl.SSLError) as error:
            raise ServerConfigError(f"cannot load the TLS certificate or key: {error}") from None
        return context


def is_loopback(host: str) -> bool:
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
        self._ssl = self.config.ssl_context()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cueflow-infer")
        self._decoder = ThreadPoolExecutor(max_workers=2, thread_name_prefix="cueflow-decode")
        self._limits = policy.observation_spec.wire_limits()
        self._clients = 0
        self._client_ids = itertools.count(1)
        self._metadata = wire.pack(self.metadata())
        self.inferences_submitted = 0  # counters for the log and the tests
        self.inferences_dropped = 0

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
            ssl=self._ssl,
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
        client = f"client {next(self._client_ids)} ({_peer(connection)})"
        try:
            await connection.send(self._metadata)
            await self._serve_client(connection, client)
        except ConnectionClosed:
            log.info("%s: connection lost", client)
        finally:
            self._clients -= 1
            if isinstance(self.policy, PerClientPolicy):  # on the policy's own thread
                with contextlib.suppress(RuntimeError):  # the server shut down: nothing to keep
                    self._executor.submit(self.policy.forget, client)

    async def _serve_client(self, connection: ServerConnection, client: str) -> None:
        loop = asyncio.get_running_loop()
        previous_total_ms = 0.0
        while (message := await self._next_request(connection, client)) is not None:
            start = time.perf_counter()
            try:
                obs = await loop.run_in_executor(self._decoder, self._decode, message)
                result = await self._infer(connection, client, obs)
                if result is None:  # the client left while its chunk was computed
                    return
                infer_ms = (time.perf_counter() - start) * 1e3
                timing = {"infer_ms": infer_ms, "prev_total_ms": previous_total_ms}
                reply = wire.pack({**result, "server_timing": timing})
            except Exception as error:  # reported to this client only; others are unaffected
                await _refuse(connection, _error_text(error, client))
                return
            await connection.send(reply)
            previous_total_ms = (time.perf_counter() - start) * 1e3

    async def _next_request(self, connection: ServerConnection, client: str) -> str | bytes | None:
        """The next message, or None once the client left or idled past the timeout."""
        timeout = self.config.idle_timeout_s
        try:
            return await asyncio.wait_for(connection.recv(), timeout)
        except TimeoutError:  # recv() is cancellation-safe: nothing is lost by timing out
            log.info("%s: no request for %.1f s, closing", client, timeout)
            await connection.close(code=1000, reason=f"idle for {timeout:g} s")
        except ConnectionClosed:
            pass
        return None

    def _decode(self, message: str | bytes) -> dict[str, Any]:
        if isinstance(message, str):
            raise wire.WireError("observations are binary msgpack, not text")
        return self.policy.observation_spec.check(wire.unpack(message, self._limits))

    async def _infer(
        self, connection: ServerConnection, client: Hashable, obs: dict[str, Any]
    ) -> dict[str, Any] | None:
        """The policy's reply, or None when the connection closed first (the reply dropped)."""
        loop = asyncio.get_running_loop()
        self.inferences_submitted += 1
        job = loop.run_in_executor(self._executor, self._call_policy, client, obs)
        closed: asyncio.Future[Any] = asyncio.ensure_future(connection.wait_closed())
        either: set[asyncio.Future[Any]] = {job, closed}
        try:
            await asyncio.wait(either, return_when=asyncio.FIRST_COMPLETED)
        finally:
            closed.cancel()
        if job.done():
            return job.result()
        # Cancelling stops a request still queued behind another client's; one already running
        # cannot be interrupted, so its result is dropped when it ends.
        job.cancel()
        job.add_done_callback(_retrieve)
        self.inferences_dropped += 1
        log.info("%s: left during inference; its chunk is dropped", client)
        return None

    def _call_policy(self, client: Hashable, obs: dict[str, Any]) -> dict[str, Any]:
        if isinstance(self.policy, PerClientPolicy):
            return self.policy.infer_for(client, obs)
        return self.policy.infer(obs)

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._decoder.shutdown(wait=False, cancel_futures=True)


def _error_text(error: Exception, client: str) -> str:
    """The one-line text frame for ``error``; what the client must not see goes to the log."""
    if isinstance(error, wire.WireError):
        code = ErrorCode.BAD_MESSAGE
    elif isinstance(error, ObservationError):
        code = ErrorCode.BAD_OBSERVATION
    elif isinstance(error, CueflowError):
        code = ErrorCode.POLICY_REFUSED
    else:
        log.error("%s: the policy failed", client, exc_info=error)
        return (
            f"{ErrorCode.INTERNAL}: {type(error).__name__}: the policy failed (see the server log)"
        )
    log.info("%s: refused (%s): %s", client, code, _one_line(error))
    return f"{code}: {type(error).__name__}: {_one_line(error)}"


def _one_line(error: BaseException, limit: int = 300) -> str:
    lines = str(error).splitlines()
    return lines[0][:limit] if lines else ""


def _retrieve(future: asyncio.Future[Any]) -> None:
    """Reads a dropped inference's outcome, so an error in it is not reported as unretrieved."""
    if not future.cancelled():
        future.exception()


def _peer(connection: ServerConnection) -> str:
    address = connection.remote_address
    return f"{address[0]}:{address[1]}" if address else "?"


def _authorized(headers: Headers, api_key: str) -> bool:
    # Header values arrive as latin-1 text (bytes beyond ASCII surrogate-escaped), and
    # compare_digest refuses non-ASCII str: compare the bytes, in constant time.
    sent = headers.get("Authorization", "").encode("utf-8", "surrogateescape")
    prefix = b"Api-Key "
    return sent.startswith(prefix) and hmac.compare_digest(
        sent[len(prefix) :].strip(), api_key.encode("utf-8")
    )


async def _refuse(connection: ServerConnection, text: str) -> None:
    with contextlib.suppress(ConnectionClosed):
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
        scheme = "wss" if self.server.config.tls else "ws"
        return f"{scheme}://{self.server.config.host}:{self.port}"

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
