"""The benchmark's other processes and its private network: the policy server, the emulated arm
(in-process on the virtual bus, or its own process on udp_multicast), the producer's scheduling."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cueflow_rt.bench.e2e.options import Options

NETNS_ENV = "CUEFLOW_BENCH_E2E_NETNS"


def cpu_split() -> tuple[set[int], set[int]] | None:
    """(the server's CPUs, the robot side's) for ``--cpus split``: the last CPU this process
    may use for the server, the others for the tick, the producer and the emulated arm. None
    with fewer than two CPUs, or where affinity cannot be set."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    return {cpus[-1]}, set(cpus[:-1])


def server_command(options: Options) -> list[str]:
    """The policy server's command line for these options."""
    cmd = [sys.executable, "-m", "cueflow_rt.bench.e2e_server"]
    if options.base is not None:
        cmd += ["--base", str(options.base)]
    if options.adapter is not None:
        cmd += ["--adapter", str(options.adapter)]
    if options.tiny:
        cmd.append("--tiny")
    if options.flow_steps is not None:
        cmd += ["--flow-steps", str(options.flow_steps)]
    if options.compile_expert:
        cmd.append("--compile")
    return cmd


def start_server(
    options: Options, cpus: set[int] | None = None
) -> tuple[subprocess.Popen[str], int]:
    """The policy server in its own process (on ``cpus`` where given), and its port."""
    from cueflow_rt.bench.tick import _default_scheduling

    def child_setup() -> None:
        _default_scheduling()
        if cpus is not None:
            os.sched_setaffinity(0, cpus)

    cmd = server_command(options)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
        preexec_fn=child_setup,
    )  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline()
    try:
        port = int(json.loads(line)["port"])
    except (ValueError, KeyError, TypeError) as error:
        proc.kill()
        raise RuntimeError(f"the policy server did not start: {line!r}") from error
    return proc, port


PRODUCER_PRIORITY = 30  # below the tick (50) and the emulated arm's controller (40)


def producer_scheduling(sched: str) -> str:
    """The calling thread under SCHED_FIFO ``PRODUCER_PRIORITY`` (``sched="fifo"``) or back to
    SCHED_OTHER; what happened."""
    from cueflow_rt.arm.realtime import use_fifo_scheduling
    from cueflow_rt.bench.tick import _default_scheduling

    if sched == "fifo":
        return use_fifo_scheduling(PRODUCER_PRIORITY)
    _default_scheduling()
    return "SCHED_OTHER"


def stop_server(proc: subprocess.Popen[str]) -> None:
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def reexec_in_private_netns(argv: list[str]) -> int | None:
    """This benchmark again inside ``unshare -n`` with lo up and a multicast route (the
    emulator's udp_multicast bus must not leave the machine). None where that is impossible."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    quoted = ["'" + a.replace("'", "'\\''") + "'" for a in argv]
    inner = " ".join([sys.executable, "-m", "cueflow_rt.bench.e2e", *quoted])
    script = f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {inner}"
    env = dict(os.environ, **{NETNS_ENV: "1"})
    for flags in (["-n"], ["-rn"]):
        if subprocess.run(["unshare", *flags, "true"], capture_output=True).returncode == 0:
            return subprocess.call(["unshare", *flags, "sh", "-c", script], env=env)
    return None


@dataclass
class Arm:
    bridge: Any
    close: Callable[[], None]


def open_arm(options: Options, seconds: float) -> Arm:
    import can

    from cueflow_rt.arm.bridge import ArmBridge
    from cueflow_rt.config import load_arm_profile

    profile = load_arm_profile("piper_emulated")
    setup_s = 60.0  # configure and enable: set-up, not measured
    if options.bus == "virtual":
        # The emulator's thread shares this process's GIL (and, in tests, a starved CPU): a
        # feedback timeout with a wide margin; udp_multicast keeps the profile's 50 ms.
        safety = dataclasses.replace(profile.safety, feedback_stale_timeout_s=1.0)
        profile = dataclasses.replace(profile, safety=safety)
        from cueflow_rt.arm.emulator import PiperEmulator

        channel = f"bench_e2e_{os.getpid()}"
        emulator = PiperEmulator(can.Bus(interface="virtual", channel=channel), profile)
        emulator.start()
        bridge = ArmBridge(
            profile,
            can.Bus(interface="virtual", channel=channel),
            configure_timeout_s=setup_s,
            enable_timeout_s=setup_s,
        )

        def close_virtual() -> None:
            bridge.close()
            emulator.stop()
            emulator.bus.shutdown()

        return Arm(bridge, close_virtual)
    from cueflow_rt.arm.can_bus import DEFAULT_MULTICAST_GROUP, open_bus
    from cueflow_rt.bench.tick import _start_emulator

    proc = _start_emulator(
        "udp_multicast", DEFAULT_MULTICAST_GROUP, seconds, options.sched == "fifo"
    )
    bridge = ArmBridge(
        profile,
        open_bus("udp_multicast", DEFAULT_MULTICAST_GROUP),
        configure_timeout_s=setup_s,
        enable_timeout_s=setup_s,
    )

    def close_udp() -> None:
        import signal

        bridge.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()

    return Arm(bridge, close_udp)
