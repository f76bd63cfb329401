"""The policy server on a real loopback websocket: openpi's protocol, several clients, bad input."""

from __future__ import annotations

import http.client
import logging
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import numpy as np
import pytest

from cueflow_rt.runtime import wire
from cueflow_rt.runtime.client import LinkError, PolicyClient, ServerError
from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerConfigError, ServerThread
from cueflow_rt.runtime.spec import ActionSpec, FieldSpec, ObservationSpec

# How long a client that must connect may wait for the handshake (TLS included): a bound, not a
# timing claim, generous so that a busy machine delays a test instead of failing it.
PATIENCE_S = 30.0

HORIZON, DIM = 16, 7


class StateEchoPolicy:
    """A tiny deterministic policy: the chunk holds the state, shifted by the prompt's length.

    It is a real policy for the transport's purposes: each reply depends on its own request, so
    crossed wires between clients show.
    """

    observation_spec = ObservationSpec(
        arrays={
            "observation/image": FieldSpec((24, 32, 3), "uint8"),
            "observation/state": FieldSpec((DIM,), "float32"),
        }
    )
    action_spec = ActionSpec(
        joint_names=("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper"),
        units=("rad",) * 6 + ("m",),
        action_rate_hz=15.0,
        horizon=HORIZON,
        zero_convention="new",
    )

    def __init__(self) -> None:
        self.calls = 0

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self.calls += 1
        state = obs["observation/state"] + np.float32(len(obs["prompt"]))
        return {"actions": np.repeat(state[None, :], HORIZON, axis=0)}

    def reset(self) -> None:
        self.calls = 0


def observation(state: float, prompt: str = "give me the red bag") -> dict[str, Any]:
    return {
        "observation/image": np.zeros((24, 32, 3), np.uint8),
        "observation/state": np.full(DIM, state, np.float32),
        "prompt": prompt,
    }


@pytest.fixture
def server() -> Iterator[ServerThread]:
    with ServerThread(PolicyServer(StateEchoPolicy(), ServerConfig(port=0))) as running:
        yield running


def test_wire_round_trip_and_refusals() -> None:
    msg = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": np.array([1, 2], np.uint8),
        "s": np.float64(2.5),
        "nested": {"x": [1, "two", np.int16(3)]},
    }
    back = wire.unpack(wire.pack(msg))
    np.testing.assert_array_equal(back["a"], msg["a"])
    assert back["a"].dtype == np.float32 and back["b"].dtype == np.uint8
    assert back["s"] == 2.5  # np.float64 is a Python float: it travels as a plain double
    assert back["nested"]["x"][2] == 3 and isinstance(back["nested"]["x"][2], np.int16)
    with pytest.raises(wire.WireError, match="object"):
        wire.pack({"o": np.array([object()])})
    short = {b"__ndarray__": True, b"data": bytes(12), b"dtype": "<f4", b"shape": [4]}
    with pytest.raises(wire.WireError, match="needs 16 bytes"):
        wire.unpack(msgpack.packb(short))
    with pytest.raises(wire.WireError, match="object"):
        wire.unpack(msgpack.packb({**short, b"dtype": "|O"}))
    with pytest.raises(wire.WireError, match="msgpack"):
        wire.unpack(b"\xc1")


def test_wire_matches_openpi_msgpack_numpy() -> None:
    from openpi_client import msgpack_numpy as openpi

    msg = {"actions": np.linspace(0, 1, 14, dtype=np.float32).reshape(2, 7), "k": np.int64(3)}
    theirs = openpi.unpackb(wire.pack(msg))
    np.testing.assert_array_equal(theirs["actions"], msg["actions"])
    ours = wire.unpack(openpi.packb(msg))
    np.testing.assert_array_equal(ours["actions"], msg["actions"])
    assert ours["k"] == 3


def test_metadata_and_actions(server: ServerThread) -> None:
    client = PolicyClient(server.uri)
    assert client.action_spec == StateEchoPolicy.action_spec
    obs = client.observation_spec.example()
    obs["prompt"] = "abc"
    reply = client.infer(obs)
    np.testing.assert_array_equal(reply["actions"], np.full((HORIZON, DIM), 3.0, np.float32))
    assert reply["server_timing"]["infer_ms"] >= 0.0
    client.close()


# openpi's client connects without a context manager, which websockets 17 deprecates.
@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")
def test_unmodified_openpi_client_gets_actions(server: ServerThread) -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    meta = client.get_server_metadata()
    assert meta["action_spec"]["horizon"] == HORIZON
    reply = client.infer(observation(1.0, prompt="xy"))
    np.testing.assert_array_equal(reply["actions"][0], np.full(DIM, 3.0, np.float32))
    assert "server_timing" in reply


def test_healthz(server: ServerThread) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
    conn.request("GET", "/healthz")
    assert conn.getresponse().status == 200


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda o: o.pop("observation/state"), "missing 'observation/state'"),
        (lambda o: o.update({"observation/state": np.zeros(6, np.float32)}), "shape"),
        (lambda o: o.update({"observation/image": np.zeros((24, 32, 3), np.float32)}), "dtype"),
        (lambda o: o.update({"observation/state": np.full(DIM, np.nan, np.float32)}), "NaN"),
        (lambda o: o.update({"prompt": 7}), "string"),
    ],
)
def test_bad_observation_gets_an_error_and_others_are_unaffected(
    server: ServerThread, mutate: Any, message: str
) -> None:
    good, bad = PolicyClient(server.uri), PolicyClient(server.uri)
    obs = observation(0.0)
    mutate(obs)
    with pytest.raises(ServerError, match=message):
        bad.infer(obs)
    with pytest.raises(LinkError):  # the server closed the bad client's connection
        bad.infer(observation(0.0))
    reply = good.infer(observation(2.0, prompt=""))
    np.testing.assert_array_equal(reply["actions"][0], np.full(DIM, 2.0, np.float32))
    good.close()


def test_garbage_bytes_and_text_frames_are_refused(server: ServerThread) -> None:
    from websockets.sync.client import connect

    for payload in (b"\xc1\xc1", "hello"):
        with connect(server.uri) as ws:
            ws.recv()  # metadata
            ws.send(payload)
            reply = ws.recv()
            assert isinstance(reply, str) and "WireError" in reply


def test_several_bridges_at_once(server: ServerThread) -> None:
    errors: list[str] = []

    def bridge(index: int) -> None:
        client = PolicyClient(server.uri)
        for k in range(25):
            state = float(index * 100 + k)
            reply = client.infer(observation(state, prompt=""))
            if not np.all(reply["actions"] == np.float32(state)):
                errors.append(f"bridge {index} step {k} got someone else's chunk")
        client.close()

    threads = [threading.Thread(target=bridge, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_api_key_is_required_when_configured() -> None:
    config = ServerConfig(port=0, api_key="s3cret")
    with ServerThread(PolicyServer(StateEchoPolicy(), config)) as running:
        with pytest.raises(LinkError, match="401"):
            PolicyClient(running.uri, retries=0)
        with pytest.raises(LinkError, match="401"):
            PolicyClient(running.uri, api_key="wrong", retries=0)
        client = PolicyClient(running.uri, api_key="s3cret")
        assert client.infer(observation(1.0, prompt=""))["actions"].shape == (HORIZON, DIM)
        client.close()


def test_public_bind_without_key_is_refused() -> None:
    for host in ("0.0.0.0", "192.0.2.10", "::"):
        with pytest.raises(ServerConfigError, match="API key"):
            PolicyServer(StateEchoPolicy(), ServerConfig(host=host))
    ServerConfig(host="0.0.0.0", api_key="k").check()  # allowed with a key (not bound here)


def test_client_count_is_bounded() -> None:
    config = ServerConfig(port=0, max_clients=1)
    with ServerThread(PolicyServer(StateEchoPolicy(), config)) as running:
        first = PolicyClient(running.uri)
        with pytest.raises(LinkError, match="503"):
            PolicyClient(running.uri, retries=0)
        first.close()


def test_unreachable_server_is_a_link_error_after_bounded_retries() -> None:
    with pytest.raises(LinkError, match="2 attempts"):
        PolicyClient("ws://127.0.0.1:9", retries=1, backoff_s=0.01, connect_timeout_s=0.5)


# ---- hostile messages -------------------------------------------------------------------------


def empty_array_bomb(total_bytes: int) -> bytes:
    """A legal msgpack array of N empty arrays: one byte each on the wire, a list each decoded."""
    n = total_bytes - 5
    return b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n


def healthz_status(port: int) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request("GET", "/healthz")
        return conn.getresponse().status
    finally:
        conn.close()


def rss_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(field + ":"))


def test_a_decompression_bomb_stays_within_a_memory_bound_and_healthz_answers(
    server: ServerThread,
) -> None:
    """4 MiB of empty arrays decoded into some 290 MiB of lists; within the limits the server
    refuses it at the array's header. Bound: this process's peak RSS grows by less than 8x the
    message (the message itself is held a few times: socket buffer, frame, bytes)."""
    from websockets.sync.client import connect

    try:
        with open("/proc/self/clear_refs", "w") as clear:
            clear.write("5")  # resets VmHWM, the peak RSS, to the current RSS
    except OSError:
        pytest.skip("needs Linux's /proc/self/clear_refs to measure a peak RSS")
    message = empty_array_bomb(4 * 1024 * 1024)
    statuses: list[int] = []
    stop = threading.Event()

    def poll_healthz() -> None:
        while not stop.is_set():
            statuses.append(healthz_status(server.port))

    poller = threading.Thread(target=poll_healthz)
    try:
        with connect(server.uri, max_size=None) as ws:
            ws.recv()  # metadata
            baseline = rss_kib("VmRSS")
            poller.start()
            ws.send(message)
            reply = ws.recv(timeout=60)
            statuses.append(healthz_status(server.port))  # answered right after, too
    finally:
        stop.set()
        if poller.is_alive():
            poller.join()
    growth_bytes = (rss_kib("VmHWM") - baseline) * 1024
    assert growth_bytes < 8 * len(message)
    assert isinstance(reply, str) and reply.startswith("bad_message: WireError")
    assert statuses and all(status == 200 for status in statuses)


def test_messages_are_decoded_off_the_event_loop(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch
) -> None:
    decoded_on: list[str] = []
    unpack = wire.unpack

    def recording_unpack(data: bytes, limits: wire.WireLimits | None = None) -> Any:
        decoded_on.append(threading.current_thread().name)
        return unpack(data, limits)

    monkeypatch.setattr(wire, "unpack", recording_unpack)
    client = PolicyClient(server.uri)
    client.infer(observation(1.0))
    client.close()
    server_side = [name for name in decoded_on if name != threading.current_thread().name]
    assert server_side and all(name.startswith("cueflow-decode") for name in server_side)


def test_wire_limits_refuse_what_would_decode_into_too_much() -> None:
    limits = wire.WireLimits(max_array_len=4, max_map_len=4, max_str_len=8, max_bin_len=8)
    with pytest.raises(wire.WireError, match="max_array_len"):
        wire.unpack(msgpack.packb([[]] * 5), limits)
    with pytest.raises(wire.WireError, match="max_map_len"):
        wire.unpack(msgpack.packb({str(i): i for i in range(5)}), limits)
    with pytest.raises(wire.WireError, match="max_str_len"):
        wire.unpack(msgpack.packb("x" * 9), limits)
    with pytest.raises(wire.WireError, match="max_bin_len"):
        wire.unpack(msgpack.packb(b"x" * 9), limits)
    with pytest.raises(wire.WireError, match="max_ext_len"):
        wire.unpack(msgpack.packb(msgpack.ExtType(1, b"x")))
    # Every container within its cap, but many of them: the object budget stops it.
    nested: list[Any] = [[]]
    for _ in range(8):
        nested = [nested] * 4  # 4^8 leaves in a few kilobytes
    with pytest.raises(wire.WireError, match="objects"):
        wire.unpack(msgpack.packb(nested), wire.WireLimits(max_objects=10_000))
    assert wire.unpack(msgpack.packb([[1, 2], {"a": "b"}]), limits) == [[1, 2], {"a": "b"}]


def test_wire_limits_come_from_the_observation_spec() -> None:
    spec = StateEchoPolicy.observation_spec
    limits = spec.wire_limits()
    assert limits.max_bin_len == 24 * 32 * 3 * 8  # the image, in the widest dtype
    assert limits.max_array_len >= 3 and limits.max_map_len >= len(spec.arrays) + len(spec.text)
    assert wire.unpack(wire.pack(observation(1.0)), limits)["prompt"] == "give me the red bag"
    open_spec = ObservationSpec({"frame": FieldSpec((-1, -1, 3), "uint8")})
    assert open_spec.wire_limits().max_bin_len == wire.MAX_MESSAGE_BYTES


# ---- idle clients, departed clients -----------------------------------------------------------


def eventually(condition: Callable[[], bool], what: str) -> None:
    """Waits (bounded) for something the server does on its own thread."""
    for _ in range(500):
        if condition():
            return
        time.sleep(0.01)
    raise AssertionError(f"never happened: {what}")


def connect_when_a_slot_frees(uri: str) -> PolicyClient:
    """A closed connection's slot is freed once the server's handler returns, a moment after
    the client saw the close: retry the 503 a bounded number of times."""
    for _ in range(100):
        try:
            return PolicyClient(uri, retries=0, connect_timeout_s=PATIENCE_S)
        except LinkError as error:
            if "503" not in str(error):
                raise
            time.sleep(0.02)
    raise AssertionError("the slot was never freed")


def test_an_idle_client_is_closed_and_frees_its_slot() -> None:
    from websockets.exceptions import ConnectionClosed, InvalidStatus
    from websockets.sync.client import connect

    config = ServerConfig(port=0, max_clients=1, idle_timeout_s=0.2)
    with ServerThread(PolicyServer(StateEchoPolicy(), config)) as running:
        with connect(running.uri) as ws:  # connects, then never asks
            ws.recv()  # metadata
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd is not None and "idle" in closed.value.rcvd.reason
        connect_when_a_slot_frees(running.uri).close()  # the slot is free again
        for _ in range(100):  # then one that asks once and idles after its reply
            try:
                ws = connect(running.uri)
                break
            except InvalidStatus:  # a 503 until the last slot is freed (bounded)
                time.sleep(0.02)
        with ws:
            ws.recv()  # metadata
            ws.send(wire.pack(observation(1.0)))
            assert isinstance(ws.recv(timeout=10), bytes)
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd is not None and "idle" in closed.value.rcvd.reason
        connect_when_a_slot_frees(running.uri).close()


class GatedPolicy(StateEchoPolicy):
    """Holds each inference until the test releases it, so a request can be left mid-way."""

    def __init__(self) -> None:
        super().__init__()
        self.entered, self.release = threading.Event(), threading.Event()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self.entered.set()
        assert self.release.wait(timeout=30), "never released"
        return super().infer(obs)


def test_a_client_leaving_mid_inference_delays_no_one(caplog: pytest.LogCaptureFixture) -> None:
    from websockets.sync.client import connect

    policy = GatedPolicy()
    server = PolicyServer(policy, ServerConfig(port=0))
    with ServerThread(server) as running, caplog.at_level(logging.INFO):
        with connect(running.uri) as first, connect(running.uri) as leaving:
            first.recv(), leaving.recv()  # metadata
            first.send(wire.pack(observation(1.0, prompt="")))
            assert policy.entered.wait(timeout=10)  # the first inference is running
            leaving.send(wire.pack(observation(2.0, prompt="")))  # queued behind it
            eventually(lambda: server.inferences_submitted == 2, "the second request queued")
            leaving.close()
            eventually(lambda: server.inferences_dropped == 1, "the departure noticed")
            policy.release.set()
            reply = wire.unpack(first.recv(timeout=10))
        np.testing.assert_array_equal(reply["actions"][0], np.full(DIM, 1.0, np.float32))
        after = PolicyClient(running.uri)
        after.infer(observation(3.0, prompt=""))
        after.close()
    assert policy.calls == 2  # the first and the next client's: the departed one never ran
    left = [r for r in caplog.records if "left during inference" in r.getMessage()]
    assert len(left) == 1
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


# ---- auth edges and TLS -------------------------------------------------------------------------


def test_serve_refuses_a_public_bind_without_a_key_in_one_line(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from cueflow_rt.runtime.serve import serve_main

    monkeypatch.delenv("CUEFLOW_API_KEY", raising=False)
    status = serve_main(["--base", "no-such-checkpoint", "--host", "0.0.0.0"])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and "API key" in err and "Traceback" not in err


def test_serve_reads_the_key_from_a_file_or_the_environment(
    tmp_path: Any, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from cueflow_rt.runtime import serve

    served: list[ServerConfig] = []
    monkeypatch.setattr(serve, "_serve", lambda args, config: served.append(config) or 0)
    monkeypatch.delenv("CUEFLOW_API_KEY", raising=False)
    key_file = tmp_path / "key"
    key_file.write_text("from-a-file\n")
    public = ["--base", "b", "--host", "0.0.0.0"]
    assert serve.serve_main([*public, "--api-key-file", str(key_file)]) == 0
    monkeypatch.setenv("CUEFLOW_API_KEY", "from-the-environment")
    assert serve.serve_main(public) == 0
    assert [c.api_key for c in served] == ["from-a-file", "from-the-environment"]
    (tmp_path / "empty").write_text("\n")
    assert serve.serve_main([*public, "--api-key-file", str(tmp_path / "empty")]) == 2
    assert "empty" in capsys.readouterr().err
    assert serve.serve_main(["--base", "b", "--flow-steps", "0"]) == 2
    assert "--flow-steps" in capsys.readouterr().err and len(served) == 2
    assert serve.serve_main(["--base", "b", "--noise-scale", "nan"]) == 2
    assert "--noise-scale" in capsys.readouterr().err and len(served) == 2


def test_a_non_ascii_authorization_header_is_a_401_not_a_500() -> None:
    import socket

    config = ServerConfig(port=0, api_key="s3cret")
    with (
        ServerThread(PolicyServer(StateEchoPolicy(), config)) as running,
        socket.create_connection(("127.0.0.1", running.port), timeout=10) as sock,
    ):
        sock.sendall(
            b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
            b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            b"Sec-WebSocket-Version: 13\r\nAuthorization: Api-Key s3cr\xc3\xa9t\xff\r\n\r\n"
        )
        status_line = sock.recv(4096).split(b"\r\n", 1)[0]
    assert status_line.startswith(b"HTTP/1.1 401"), status_line


@pytest.fixture
def self_signed(tmp_path: Any) -> tuple[str, str]:
    """A throwaway certificate for 127.0.0.1, made with the openssl command."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("no openssl command to make a test certificate (cryptography not installed)")
    cert, key = str(tmp_path / "cert.pem"), str(tmp_path / "key.pem")
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key,
         "-out", cert, "-days", "1", "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return cert, key


def test_tls_serves_wss_and_the_robot_client_speaks_it(
    self_signed: tuple[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import ssl

    cert, key = self_signed
    config = ServerConfig(port=0, api_key="s3cret", tls_cert=cert, tls_key=key)
    with ServerThread(PolicyServer(StateEchoPolicy(), config)) as running:
        assert running.uri.startswith("wss://127.0.0.1:")
        trust = ssl.create_default_context(cafile=cert)
        client = PolicyClient(
            running.uri, api_key="s3cret", ssl_context=trust, connect_timeout_s=PATIENCE_S
        )
        reply = client.infer(observation(1.0, prompt=""))
        np.testing.assert_array_equal(reply["actions"][0], np.full(DIM, 1.0, np.float32))
        client.close()
        with pytest.raises(LinkError):  # a certificate it has no reason to trust
            PolicyClient(running.uri, api_key="s3cret", retries=0)
        # The bridge passes no context: OpenSSL's SSL_CERT_FILE names a site's own CA.
        monkeypatch.setenv("SSL_CERT_FILE", cert)
        PolicyClient(running.uri, api_key="s3cret", retries=0, connect_timeout_s=PATIENCE_S).close()
        with pytest.raises(LinkError):  # plain websocket to a TLS port
            PolicyClient(running.uri.replace("wss://", "ws://"), api_key="s3cret", retries=0)


def test_tls_needs_both_files_and_readable_ones(self_signed: tuple[str, str]) -> None:
    cert, _ = self_signed
    with pytest.raises(ServerConfigError, match="both"):
        PolicyServer(StateEchoPolicy(), ServerConfig(port=0, tls_cert=cert))
    with pytest.raises(ServerConfigError, match="TLS certificate"):
        PolicyServer(StateEchoPolicy(), ServerConfig(port=0, tls_cert=cert, tls_key=cert))
