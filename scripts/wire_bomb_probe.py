"""Probe: how much memory and event-loop time one hostile msgpack message costs the policy server.

The message is a legal msgpack array of N empty arrays (``0xdd N`` then ``0x90`` x N): a few
bytes each on the wire, a Python list each once decoded. ``--shape nested`` sends a tree of
32-element arrays instead, every container within a small length cap, so only an object budget
stops it. For every size a fresh server process
starts on 127.0.0.1 (so its peak RSS is the attack's alone), one client sends the message, and a
second thread polls ``GET /healthz`` meanwhile. Printed per size: the server's peak RSS growth
over its idle RSS, the longest ``/healthz`` answer during the attack, and how the server replied.

    python scripts/wire_bomb_probe.py                 # 4 and 16 MiB
    python scripts/wire_bomb_probe.py --sizes-mib 4 --shape nested

Bounded: at most four sizes of at most 64 MiB, each attack given at most 60 s; loopback only.
The server process imports only the transport (no torch): its policy is a stand-in with the
steered policy's observation spec.
"""

from __future__ import annotations

import argparse
import http.client
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

MAX_SIZES, MAX_MIB, ATTACK_TIMEOUT_S = 4, 64, 60.0
HOST = "127.0.0.1"


def serve(port: int) -> None:
    """The server process: the real PolicyServer in front of a stand-in policy."""
    import numpy as np

    from cueflow_rt.runtime.server import PolicyServer, ServerConfig
    from cueflow_rt.runtime.spec import PIPER_JOINT_NAMES, ActionSpec, FieldSpec, ObservationSpec

    class StandIn:
        observation_spec = ObservationSpec(
            arrays={
                "observation/images": FieldSpec((2, 64, 64, 3), "uint8"),
                "observation/state": FieldSpec((7,), "float32"),
                "task/first_frame": FieldSpec((-1, -1, 3), "uint8"),
                "rtc/leftover": FieldSpec((-1, 7), "float32"),
            },
            text=("prompt", "task/id"),
            optional=("task/first_frame", "rtc/leftover"),
        )
        action_spec = ActionSpec(PIPER_JOINT_NAMES, ("rad",) * 6 + ("m",), 15.0, 16, "new")

        def infer(self, obs: dict[str, object]) -> dict[str, object]:
            return {"actions": np.zeros((16, 7), np.float32)}

        def reset(self) -> None:
            pass

    PolicyServer(StandIn(), ServerConfig(host=HOST, port=port)).serve_forever()


@dataclass
class Outcome:
    size_mib: int
    rss_growth_mib: float
    worst_healthz_s: float
    healthz_failures: int
    reply: str


def bomb(n: int) -> bytes:
    return b"\xdd" + struct.pack(">I", n) + b"\x90" * n


def nested_bomb(size: int, branching: int = 32) -> bytes:
    """As many complete trees of ``branching``-element arrays as fit in ``size`` bytes."""
    header = b"\xdc" + struct.pack(">H", branching)
    tree, depth = b"\x90", 0
    while len(header) + len(tree) * branching * 2 <= size:
        tree, depth = header + tree * branching, depth + 1
    count = min(branching, (size - 3) // len(tree))
    return b"\xdc" + struct.pack(">H", count) + tree * count


def rss_kib(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} for {pid}")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        return int(probe.getsockname()[1])


def healthz_once(port: int, timeout_s: float) -> float | None:
    start = time.perf_counter()
    try:
        conn = http.client.HTTPConnection(HOST, port, timeout=timeout_s)
        conn.request("GET", "/healthz")
        ok = conn.getresponse().status == 200
        conn.close()
    except OSError:
        return None
    return time.perf_counter() - start if ok else None


def wait_up(port: int) -> None:
    for _ in range(200):
        if healthz_once(port, 1.0) is not None:
            return
        time.sleep(0.05)
    raise RuntimeError("the server did not come up")


def attack(size_mib: int, shape: str) -> Outcome:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    port = free_port()
    server = subprocess.Popen([sys.executable, __file__, "--serve", str(port)])
    try:
        wait_up(port)
        idle_kib = rss_kib(server.pid, "VmRSS")
        latencies: list[float | None] = []
        stop = threading.Event()

        def poll() -> None:
            while not stop.is_set():
                latencies.append(healthz_once(port, ATTACK_TIMEOUT_S))
                time.sleep(0.02)

        poller = threading.Thread(target=poll, daemon=True)
        size = size_mib * 1024 * 1024
        message = bomb(size - 5) if shape == "flat" else nested_bomb(size)
        with connect(f"ws://{HOST}:{port}", max_size=None, open_timeout=10) as ws:
            ws.recv(timeout=10)  # metadata
            poller.start()
            ws.send(message)
            try:
                got = ws.recv(timeout=ATTACK_TIMEOUT_S)
                reply = got[:80] if isinstance(got, str) else f"{len(got)} binary bytes"
            except ConnectionClosed as closed:
                reply = f"closed {closed.rcvd.code if closed.rcvd else '?'}"
            except TimeoutError:
                reply = f"no reply within {ATTACK_TIMEOUT_S} s"
        stop.set()
        poller.join(timeout=ATTACK_TIMEOUT_S + 1)
        peak_kib = rss_kib(server.pid, "VmHWM")
        answered = [t for t in latencies if t is not None]
        return Outcome(
            size_mib,
            (peak_kib - idle_kib) / 1024,
            max(answered, default=float("nan")),
            sum(t is None for t in latencies),
            str(reply).replace("\n", " "),
        )
    finally:
        server.terminate()
        server.wait(timeout=10)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes-mib", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--shape", choices=["flat", "nested"], default="flat")
    parser.add_argument("--serve", type=int, help=argparse.SUPPRESS)  # the server process
    args = parser.parse_args()
    if args.serve is not None:
        serve(args.serve)
        return 0
    sizes = args.sizes_mib[:MAX_SIZES]
    if any(not 1 <= s <= MAX_MIB for s in sizes):
        parser.error(f"sizes are 1..{MAX_MIB} MiB")
    print("| message | peak RSS growth | worst /healthz | /healthz failures | reply |")
    print("|---|---|---|---|---|")
    for size in sizes:
        o = attack(size, args.shape)
        print(
            f"| {o.size_mib} MiB | +{o.rss_growth_mib:.0f} MiB | {o.worst_healthz_s * 1e3:.0f} ms"
            f" | {o.healthz_failures} | {o.reply} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
