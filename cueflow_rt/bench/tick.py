"""The bridge's 200 Hz tick against the PiPER emulator running as its own process.

Phases (``--seconds`` each, 60 by default):

1. alone: the bridge tracks a slow sinusoid streamed as 15 Hz chunks;
2. the same with a CPU-heavy torch process beside it (one thread, matrix products);
3. silent-feedback detection: the emulator is told to go silent (SIGUSR1) with the arm at rest;
   the time until the bridge's tick declares the feedback stale and e-stops, then recovery at
   rest, ``--trials`` times.

Work per tick is the tick's own time (drain feedback, checks, Ruckig, codec, send); jitter is
|tick-start period - 5 ms|. The bus is udp_multicast inside a private network namespace that
holds only ``lo`` (the process re-executes itself under ``unshare -n``), or any interface given
with ``--interface``/``--channel`` (e.g. socketcan vcan0) where the kernel has CAN.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import can
import numpy as np

from cueflow_rt._rust import encode_frame
from cueflow_rt.arm.bridge import ArmBridge, BridgeState, TickResult
from cueflow_rt.arm.can_bus import DEFAULT_MULTICAST_GROUP, open_bus
from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.arm.errors import BridgeError, SafetyStopError
from cueflow_rt.arm.realtime import lock_memory, use_fifo_scheduling
from cueflow_rt.arm.safety import Fault
from cueflow_rt.arm.tick_timing import TimingSummary
from cueflow_rt.config import ArmProfile, load_arm_profile

_NETNS_ENV = "CUEFLOW_BENCH_PRIVATE_NETNS"
_TORCH_LOAD = """
import sys, torch
torch.set_num_threads(1)
a = torch.randn(384, 384)
print("ready", flush=True)
while True:
    a = torch.tanh(a @ a)
"""


@dataclass(frozen=True)
class PhaseResult:
    """One timed phase: the tick's figures, and why it ended early ("" if it did not)."""

    timing: TimingSummary
    stopped: str

    def to_json(self) -> dict[str, object]:
        return asdict(self.timing) | {"stopped": self.stopped}


@dataclass(frozen=True)
class DetectionTrials:
    """Silent feedback to e-stop, per trial: from the silence request, and from the last joint
    frame the bridge received (a trial without one has no second figure)."""

    from_signal_s: tuple[float, ...] = ()
    from_last_joint_frame_s: tuple[float, ...] = ()

    def to_json(self) -> dict[str, object]:
        return {
            "from_signal_s": list(self.from_signal_s),
            "from_last_joint_frame_s": list(self.from_last_joint_frame_s),
        }


@dataclass(frozen=True)
class TickBenchResult:
    interface: str
    seconds_per_phase: float
    cpus: int | None
    scheduling: str  # the bridge's scheduling policy, as set (and memory locking)
    no_bus_io: TimingSummary  # the tick's computation alone, in-process
    alone: PhaseResult
    with_torch: PhaseResult | None  # None: not run (--no-torch, no torch, or e-stopped before)
    torch_missing: bool  # the torch phase was asked for, but torch is not installed
    detection: DetectionTrials  # empty where a phase e-stopped the arm away from rest

    def to_json(self) -> dict[str, object]:
        """The ``--json`` figures (the torch phase's key only where it ran)."""
        out: dict[str, object] = {
            "interface": self.interface,
            "seconds_per_phase": self.seconds_per_phase,
            "cpus": self.cpus,
            "scheduling": self.scheduling,
            "no_bus_io": asdict(self.no_bus_io),
            "alone": self.alone.to_json(),
        }
        if self.with_torch is not None:
            out["with_torch"] = self.with_torch.to_json()
        out["detection"] = self.detection.to_json()
        return out

    @property
    def stopped(self) -> str:
        """Why the last phase run ended early ("" if none did)."""
        return (self.with_torch or self.alone).stopped


def _reexec_in_private_netns(argv: list[str]) -> int | None:
    """Run this benchmark again inside ``unshare -n`` with lo up and a multicast route.
    Returns its exit status, or None where a private namespace cannot be made."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    inner = " ".join([sys.executable, "-m", "cueflow_rt.bench.tick", *map(_quote, argv)])
    script = f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {inner}"
    env = dict(os.environ, **{_NETNS_ENV: "1"})
    for flags in (["-n"], ["-rn"]):  # root, or an unprivileged user namespace
        probe = subprocess.run(["unshare", *flags, "true"], capture_output=True)
        if probe.returncode == 0:
            return subprocess.call(["unshare", *flags, "sh", "-c", script], env=env)
    return None


def _quote(arg: str) -> str:
    return "'" + arg.replace("'", "'\\''") + "'"


def _start_emulator(
    interface: str, channel: str, seconds: float, fifo: bool
) -> subprocess.Popen[str]:
    """The emulated arm in its own process. With ``fifo`` it runs under SCHED_FIFO 40, below the
    bridge's 50: it stands in for the arm's own real-time controller, which a loaded host
    cannot starve, and it never preempts the bridge when a frame wakes it."""
    cmd = [sys.executable, "-m", "cueflow_rt.arm.emulator", "--interface", interface,
           "--channel", channel, "--seconds", str(seconds)]  # fmt: skip
    if fifo and shutil.which("chrt") is not None:
        cmd = ["chrt", "-f", "40", *cmd, "--lock-memory"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "emulated" not in line:
        proc.kill()
        raise RuntimeError(f"the emulator process did not start: {line!r}")
    return proc


def _default_scheduling() -> None:
    """In a child: back to SCHED_OTHER (a FIFO parent's policy is inherited otherwise)."""
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _start_torch() -> subprocess.Popen[str] | None:
    try:
        proc = subprocess.Popen([sys.executable, "-c", _TORCH_LOAD], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True,
                                preexec_fn=_default_scheduling)  # fmt: skip
    except OSError:
        return None
    assert proc.stdout is not None
    if proc.stdout.readline().strip() != "ready":
        proc.kill()
        return None
    return proc


def _sinusoid_policy(bridge: ArmBridge) -> Callable[[TickResult], None]:
    """15 Hz chunks (30 steps) of a slow sinusoid around a mid pose, as a policy would send."""
    profile = bridge.profile
    centre = np.array([0.0, 0.6, -0.6, 0.0, 0.0, 0.0, 0.03])
    amplitude = np.array([0.3, 0.2, 0.2, 0.3, 0.3, 0.3, 0.02])
    per_tick = profile.rates.action_hz / profile.rates.command_hz
    every = max(1, round(1.0 / per_tick))  # one chunk per action step
    horizon = np.arange(30)[:, None]

    def on_tick(res: TickResult) -> None:
        assert bridge.queue is not None
        if bridge.timer.ticks % every == 0:
            k = bridge.queue.next_step
            t = (k + horizon) / profile.rates.action_hz
            chunk = centre + amplitude * np.sin(2 * math.pi * t / 6.0)
            bridge.push_chunk(chunk.astype(np.float32), k)

    return on_tick


def _to_rest(bridge: ArmBridge, seconds: float = 6.0) -> None:
    assert bridge.queue is not None
    rest = np.array([*bridge.profile.safety.rest_pose, bridge.profile.safety.rest_gripper_width])
    start = bridge.queue.hold_target.astype(np.float64)
    plan = np.linspace(start, rest, 45).astype(np.float32)
    k0 = bridge.queue.next_step

    def on_tick(res: TickResult) -> None:
        assert bridge.queue is not None
        k = bridge.queue.next_step
        if bridge.timer.ticks % 13 == 0:  # the rest of the plan, stamped fresh
            bridge.push_chunk(plan[min(k - k0, len(plan) - 1) :], k)

    def reached() -> bool:
        joints = bridge.link.joints()
        return joints is not None and float(np.abs(np.asarray(joints[0]) - rest[:6]).max()) < 0.01

    bridge.run(seconds, on_tick=on_tick, until=reached)


def _phase(bridge: ArmBridge, seconds: float) -> PhaseResult:
    """Run one phase; the figures, and why it ended early ("" if it did not). An e-stop is a
    result too: e.g. feedback going stale because the machine starved a process for 50 ms."""
    bridge.timer.clear()
    start = time.monotonic()
    try:
        bridge.run(seconds, on_tick=_sinusoid_policy(bridge))
    except BridgeError as exc:
        fault = bridge.stop_fault.value if bridge.stop_fault else type(exc).__name__
        elapsed = time.monotonic() - start
        return PhaseResult(bridge.timer.summary(), f"e-stopped after {elapsed:.1f} s: {fault}")
    return PhaseResult(bridge.timer.summary(), "")


def _torch_phase(bridge: ArmBridge, seconds: float) -> PhaseResult | None:
    """The phase again with a CPU-heavy torch process beside it; None where torch is missing."""
    torch_proc = _start_torch()
    if torch_proc is None:
        return None
    try:
        return _phase(bridge, seconds)
    finally:
        torch_proc.kill()


def _compute_only(ticks: int = 4000) -> TimingSummary:
    """The tick's own computation, without bus I/O: the bridge on a virtual bus nobody else
    listens on (after configure and activate against an in-process emulator), its joint
    feedback fed straight into the aggregator, ticks back to back. What the tick costs when
    receiving and sending are free; the phases above add python-can's share."""
    profile = load_arm_profile("piper_emulated")
    channel = f"bench_tick_{os.getpid()}"
    emulator = PiperEmulator(can.Bus(interface="virtual", channel=channel), profile)
    with emulator:
        bridge = ArmBridge(profile, can.Bus(interface="virtual", channel=channel))
        bridge.configure()
        bridge.activate()
    emulator.bus.shutdown()
    joints = bridge.link.joints()
    assert joints is not None
    q = joints[0]
    frames = [(0x2A5 + i, encode_frame(0x2A5 + i, {"q_rad": (q[2 * i], q[2 * i + 1])}))
              for i in range(3)]  # fmt: skip
    feed, policy = bridge.link.aggregator.feed, _sinusoid_policy(bridge)
    for n in range(ticks + 200):
        if n == 200:
            bridge.timer.clear()  # after a warm-up
        now = time.monotonic()
        for can_id, data in frames:
            feed(can_id, data, now)
        result = bridge.tick()
        policy(result)
    if bridge.state is not BridgeState.ACTIVE:
        raise RuntimeError(f"the compute-only harness stopped: {bridge.stop_fault}")
    summary = bridge.timer.summary()
    bridge.link.bus.shutdown()
    return summary


def _detection_trials(bridge: ArmBridge, emulator: subprocess.Popen[str], trials: int) -> DetectionTrials:  # fmt: skip
    from_signal: list[float] = []
    from_last_frame: list[float] = []
    for _ in range(trials):
        _to_rest(bridge)
        t_signal = time.monotonic()
        emulator.send_signal(signal.SIGUSR1)  # the arm goes silent
        with contextlib.suppress(SafetyStopError):  # the expected end of this run
            bridge.run(2.0)
        emulator.send_signal(signal.SIGUSR2)
        stale = [t for t, f in bridge.fault_log if f is Fault.FEEDBACK_STALE and t >= t_signal]
        if bridge.state is not BridgeState.ESTOPPED or not stale:
            raise RuntimeError("silent feedback was not detected")
        from_signal.append(stale[0] - t_signal)
        last = bridge.link.last_joint_frame_t
        if last is not None:
            from_last_frame.append(stale[0] - last)
        time.sleep(0.1)
        bridge.recover()  # at rest: the reset does not drop anything
        bridge.activate()
    return DetectionTrials(tuple(from_signal), tuple(from_last_frame))


def _row(name: str, s: TimingSummary) -> str:
    us = 1e6
    return (f"{name:26s} {s.work_p50_s * us:8.0f} {s.work_p99_s * us:8.0f} "
            f"{s.jitter_p50_s * us:8.0f} {s.jitter_p99_s * us:8.0f} {s.jitter_max_s * us:8.0f} "
            f"{s.overruns:6d} {s.ticks:7d}")  # fmt: skip


def _phase_row(name: str, phase: PhaseResult) -> str:
    return _row(name, phase.timing) + (f"  {phase.stopped}" if phase.stopped else "")


def format_report(result: TickBenchResult, feedback_stale_timeout_s: float) -> str:
    """The printed table: work and period jitter per phase, then the detection figures."""
    lines = [f"200 Hz tick vs the emulator in its own process, {result.interface}, "
             f"{result.seconds_per_phase:.0f} s per phase, {result.cpus} CPUs, bridge under "
             f"{result.scheduling}",
             f"{'':26s} {'work':>17s} {'period jitter':>26s}",
             f"{'us':26s} {'p50':>8s} {'p99':>8s} {'p50':>8s} {'p99':>8s} {'max':>8s} "
             f"{'overrun':>6s} {'ticks':>7s}",
             _phase_row("alone", result.alone)]  # fmt: skip
    if result.torch_missing:
        lines.append("with torch: torch is not installed, phase skipped")
    elif result.with_torch is not None:
        lines.append(_phase_row("with torch (1 thread)", result.with_torch))
    if result.stopped:  # the arm is not at rest, and only an operator may bring it there
        lines.append("detection trials skipped: the arm was e-stopped away from rest")
    compute = result.no_bus_io
    lines.append(f"{'no bus I/O (work only)':26s} {compute.work_p50_s * 1e6:8.0f} "
                 f"{compute.work_p99_s * 1e6:8.0f}   ({compute.ticks} ticks back to back, in-process)")  # fmt: skip
    sig, last = result.detection.from_signal_s, result.detection.from_last_joint_frame_s
    if sig and last:
        lines.append(f"silent feedback -> e-stop, {len(sig)} trials (timeout "
                     f"{feedback_stale_timeout_s * 1e3:.0f} ms): from the silence request "
                     f"p50 {np.median(sig) * 1e3:.1f} ms, max {max(sig) * 1e3:.1f} ms; from the last joint "
                     f"frame received p50 {np.median(last) * 1e3:.1f} ms, max {max(last) * 1e3:.1f} ms")  # fmt: skip
    return "\n".join(lines)


def _measure(
    args: argparse.Namespace, profile: ArmProfile, emulator: subprocess.Popen[str]
) -> TickBenchResult:
    # The emulator (and torch, started later by this thread's children) keep SCHED_OTHER:
    # a FIFO policy is not inherited by processes spawned before the switch, and torch is
    # started with an explicit reset.
    sched = use_fifo_scheduling() if args.sched == "fifo" else "SCHED_OTHER (asked for)"
    if args.sched == "fifo":
        sched += f", {lock_memory()}"
    compute = _compute_only()
    bridge = ArmBridge(profile, open_bus(args.interface, args.channel))
    bridge.configure()
    bridge.activate()
    bridge.run(1.0, on_tick=_sinusoid_policy(bridge))  # warm-up
    alone = _phase(bridge, args.seconds)
    with_torch: PhaseResult | None = None
    torch_asked = not args.no_torch and not alone.stopped
    if torch_asked:
        with_torch = _torch_phase(bridge, args.seconds)
    last = with_torch or alone
    detection = DetectionTrials()
    if not last.stopped:  # an e-stopped arm is not at rest: the trials need it there
        detection = _detection_trials(bridge, emulator, args.trials)
    bridge.close()
    return TickBenchResult(
        interface=args.interface,
        seconds_per_phase=args.seconds,
        cpus=os.cpu_count(),
        scheduling=sched,
        no_bus_io=compute,
        alone=alone,
        with_torch=with_torch,
        torch_missing=torch_asked and with_torch is None,
        detection=detection,
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="cueflow bench tick", description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="per phase (default 60)")
    parser.add_argument("--trials", type=int, default=5, help="silent-feedback detections")
    parser.add_argument("--interface", default="udp_multicast")
    parser.add_argument("--channel", default=DEFAULT_MULTICAST_GROUP)
    parser.add_argument("--no-torch", action="store_true", help="skip the torch phase")
    parser.add_argument(
        "--sched",
        choices=("fifo", "other"),
        default="fifo",
        help="the bridge's scheduling: SCHED_FIFO 50 where permitted (default), or the default",
    )
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args(argv)

    if args.interface == "udp_multicast" and os.environ.get(_NETNS_ENV) != "1":
        status = _reexec_in_private_netns(argv)
        if status is None:
            print("cannot create a private network namespace (unshare -n); udp_multicast is only "
                  "used inside one. Pass --interface socketcan --channel vcan0 where the kernel "
                  "has CAN.", file=sys.stderr)  # fmt: skip
            return 1
        return status

    profile = load_arm_profile("piper_emulated")
    total = 2 * args.seconds + 10 * args.trials + 60
    emulator = _start_emulator(args.interface, args.channel, total, args.sched == "fifo")
    try:
        result = _measure(args, profile, emulator)
    finally:
        emulator.send_signal(signal.SIGTERM)
        emulator.wait(10)
    print(format_report(result, profile.safety.feedback_stale_timeout_s))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result.to_json(), f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
