"""The PiPER emulator's CAN side: :class:`PiperDynamics` behind the arm's real protocol, on any
python-can bus.

It decodes host frames with our codec and answers as the arm's main controller does: feedback at
the arm's rates (0x2A1-0x2A8 and 0x251-0x256 at 200 Hz, 0x261-0x266 at 40 Hz: 3,040 frames/s),
per-joint enable bits, modes (0x151), e-stop and reset (0x150), arm status and error codes,
gripper feedback that reads zero until 0x47D sets the max stroke, the multi-frame firmware
version (0x4AF) and the configuration replies (0x473, 0x47C, 0x47B, 0x47E, 0x476 acks).

One thread owns the bus (receive and send from the same thread: no shared-Bus races, the cause
of piper_sdk#67) and paces itself on a deadline clock: between feedback ticks it blocks in
``recv`` until the next deadline, so queries are answered within a frame time, not a tick.

Fault injection (``faults``, ``inject_*``): drop feedback frames, go silent, delay feedback,
report a collision, an over-limit target or a joint communication error.

Run it in-process (``with PiperEmulator(bus, profile): ...``) or as its own process
(``cueflow emulate-arm``, :func:`emulate_arm_main`).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import gc
import random
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from types import FrameType, TracebackType

import can
import numpy as np

from cueflow_rt._rust import CueflowError, Frame, decode_frame, encode_frame
from cueflow_rt.arm.can_bus import open_bus
from cueflow_rt.arm.emulator_dynamics import N_JOINTS, DynamicsParams, PiperDynamics
from cueflow_rt.arm.emulator_frames import FeedbackExtras, feedback_frames, firmware_reply
from cueflow_rt.arm.fields import number, numbers, optional_number, text
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.arm.realtime import lock_memory
from cueflow_rt.config import ArmProfile, load_arm_profile

__all__ = ["EmulatorCounters", "EmulatorFaults", "PiperEmulator", "emulate_arm_main"]

FEEDBACK_HZ = 200.0
LOW_RATE_DIVIDER = 5  # 0x261-0x266 every 5th tick: 40 Hz
DEFAULT_FIRMWARE = "S-V1.6-3"


@dataclass
class EmulatorFaults:
    """Feedback faults; change fields any time (the bus thread reads them every tick)."""

    drop_probability: float = 0.0  # each feedback frame is dropped with this probability
    drop_ids: frozenset[int] | None = None  # restrict dropping to these IDs (None: all)
    silent: bool = False  # send nothing at all (commands are still received and applied)
    silent_ids: frozenset[int] = frozenset()  # these feedback IDs are never sent
    feedback_delay_s: float = 0.0  # every feedback frame leaves this much later
    ignore_limit_writes: bool = False  # 0x474 is acked but not applied (a read-back mismatch)
    # Fields replaced in the configuration replies (0x473, 0x47C, 0x47B, 0x47E), by CAN ID: a
    # firmware that reads back something other than what was written, out of range included.
    reply_fields: dict[int, dict[str, object]] = field(default_factory=dict)


@dataclass
class EmulatorCounters:
    ticks: int = 0
    feedback_sent: int = 0
    feedback_dropped: int = 0
    send_errors: int = 0
    host_frames: int = 0
    decode_errors: int = 0
    ignored: int = 0  # frames of ours that the emulator does not act on (MIT, trajectories...)
    by_id: dict[int, int] = field(default_factory=lambda: collections.defaultdict(int))


class PiperEmulator:
    """An emulated PiPER on a python-can bus (start/stop, or a context manager)."""

    def __init__(
        self,
        bus: can.BusABC,
        profile: ArmProfile,
        *,
        firmware: str = DEFAULT_FIRMWARE,
        params: DynamicsParams | None = None,
        q0: Iterable[float] | None = None,
        gripper_width: float = 0.0,  # m, the fingers' opening at power-up
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.bus = bus
        self.profile = profile
        self.firmware = firmware
        self._firmware_frames = firmware_reply(firmware)
        self.dynamics = PiperDynamics(
            PiperKinematics(profile),
            params,
            q0=None if q0 is None else list(q0),
            gripper_width=gripper_width,
        )
        self.faults = EmulatorFaults()
        self.counters = EmulatorCounters()
        # Held by the bus thread around every dynamics step and frame; take it to change the
        # dynamics from outside (an operator moving the arm by hand, a test).
        self.lock = threading.Lock()
        self._extras = FeedbackExtras()
        self._crash_levels = (0,) * N_JOINTS
        self._pendant = {"pendant_gain_percent": 100, "max_stroke_mm": 0, "pendant_friction": 1}
        self._joint_parts: list[tuple[float, float] | None] = [None, None, None]
        self._rng = random.Random(seed)
        self._delayed: collections.deque[tuple[float, int, bytes]] = collections.deque()
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None  # what ended the bus thread, if not stop()

    # --- fault injection ------------------------------------------------------------------------

    def inject_collision(self) -> None:
        with self.lock:
            self.dynamics.inject_collision()

    def report_over_limit(self, joints: Iterable[int]) -> None:
        """Report "target over limit" (status 4) with these joints' limit flags."""
        flags = tuple(j in set(joints) for j in range(N_JOINTS))
        with self.lock:
            self._extras = replace(
                self._extras, status_override="target_over_limit", over_limit=flags
            )

    def report_comm_error(self, joints: Iterable[int]) -> None:
        """Report a joint communication error (status 5, err_code bits 0-5)."""
        flags = tuple(j in set(joints) for j in range(N_JOINTS))
        with self.lock:
            self._extras = replace(
                self._extras, status_override="joint_comm_error", comm_error=flags
            )

    def clear_reported_faults(self) -> None:
        with self.lock:
            self._extras = FeedbackExtras(mode_feed=self._extras.mode_feed)

    def move_by_hand(self, q: Iterable[float]) -> None:
        """Put the joints at ``q`` at rest, as an operator guiding the arm would (tests)."""
        with self.lock:
            d = self.dynamics
            d.q = np.clip(np.asarray(list(q), dtype=np.float64), d.firmware_lower, d.firmware_upper)
            d.qd = np.zeros(N_JOINTS)
            d.target = d.q.copy()

    # --- thread ---------------------------------------------------------------------------------

    def start(self) -> PiperEmulator:
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run_guarded, name="piper-emulator", daemon=True
        )
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> PiperEmulator:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _run_guarded(self) -> None:
        try:
            self.run(self._stop)
        except BaseException as exc:  # reported to the owner; a dead emulator goes silent
            self.error = exc

    def run(self, stop: threading.Event) -> None:
        """The bus loop (call directly to run in the current thread, until ``stop`` is set)."""
        dt = 1.0 / FEEDBACK_HZ
        next_tick = self._clock()
        while not stop.is_set():
            now = self._clock()
            self._send_due_delayed(now)
            if now >= next_tick:
                self._tick(dt)
                next_tick += dt
                if now - next_tick > 10 * dt:  # stalled (suspended, overloaded): resync, no burst
                    next_tick = now + dt
                continue
            wait = next_tick - now
            if self._delayed:
                wait = min(wait, max(0.0, self._delayed[0][0] - now))
            msg = self.bus.recv(timeout=wait)
            if msg is not None:
                self.handle(msg)
                self._handle_pending()

    def step(self) -> None:
        """One feedback period driven from outside, with the thread not started: apply the host
        frames received so far, send the delayed feedback now due, then step and send this
        period's feedback. The caller advances the injected clock by one period before each
        call, so a test counts periods, never seconds."""
        if self.running:
            raise RuntimeError("step() drives a stopped emulator; this one runs its own thread")
        self._handle_pending()
        self._send_due_delayed(self._clock())
        self._tick(1.0 / FEEDBACK_HZ)

    def _handle_pending(self) -> None:
        """Apply every host frame already received, without waiting for more."""
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            self.handle(msg)

    # --- feedback ---------------------------------------------------------------------------

    def _tick(self, dt: float) -> None:
        with self.lock:
            state = self.dynamics.step(dt)
            low = self.counters.ticks % LOW_RATE_DIVIDER == 0
            frames = feedback_frames(state, self._extras, with_low_rate=low)
        self.counters.ticks += 1
        self._emit(frames)

    def _emit(self, frames: list[tuple[int, bytes]]) -> None:
        """Feedback through the fault filters (replies to queries too: a silent arm is silent)."""
        f = self.faults
        if f.silent:
            self.counters.feedback_dropped += len(frames)
            return
        due = self._clock() + f.feedback_delay_s
        for can_id, data in frames:
            if can_id in f.silent_ids or (
                f.drop_probability > 0.0
                and (f.drop_ids is None or can_id in f.drop_ids)
                and self._rng.random() < f.drop_probability
            ):
                self.counters.feedback_dropped += 1
                continue
            if f.feedback_delay_s > 0.0 or self._delayed:
                self._delayed.append((due, can_id, data))  # keep order behind delayed frames
            else:
                self._send(can_id, data)

    def _send_due_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, can_id, data = self._delayed.popleft()
            self._send(can_id, data)

    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.counters.feedback_sent += 1
        except can.CanError:
            self.counters.send_errors += 1

    # --- host frames ------------------------------------------------------------------------

    def handle(self, msg: can.Message) -> None:
        """Apply one received frame (frames that are not host commands are ignored: on
        udp_multicast the emulator also receives its own feedback)."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return
        try:
            frame = decode_frame(msg.arbitration_id, bytes(msg.data))
        except CueflowError:
            self.counters.decode_errors += 1
            return
        if not isinstance(frame, Frame) or not frame.is_command:
            return
        self.counters.host_frames += 1
        self.counters.by_id[frame.can_id] += 1
        with self.lock:
            replies = self._apply(frame)
        if replies:
            self._emit(replies)

    def _apply(self, frame: Frame) -> list[tuple[int, bytes]]:
        d, f, can_id = self.dynamics, frame.fields, frame.can_id
        if can_id == 0x150:
            if text(f, "estop") == "quick_stop":
                d.emergency_stop()
            elif text(f, "estop") == "resume":
                d.reset()
                self._extras = FeedbackExtras()
        elif can_id == 0x151:
            d.set_motion_mode(
                text(f, "ctrl_mode") == "can_command", int(number(f, "speed_percent"))
            )
            self._extras = replace(self._extras, mode_feed=text(f, "move_mode"))
        elif 0x155 <= can_id <= 0x157:
            q = numbers(f, "q_rad")
            self._joint_parts[can_id - 0x155] = (q[0], q[1])
            # The SDK and the bridge send all three; apply once the set is complete.
            if all(p is not None for p in self._joint_parts):
                target = [v for p in self._joint_parts if p is not None for v in p]
                self._joint_parts = [None, None, None]
                d.set_joint_target(target)
        elif can_id == 0x159:
            if d.gripper_stroke_configured_mm > 0:  # control reads 0 until 0x47D, as on the arm
                enable = text(f, "enable") in ("enable", "enable_clear_errors")
                d.set_gripper(number(f, "stroke_m"), number(f, "effort_nm"), enable)
        elif can_id == 0x471:
            joints = _motors(int(number(f, "motor")))
            if text(f, "action") == "enable":
                d.enable(joints)
            else:
                d.disable(joints)
            return [_ack(0x71)]
        elif can_id == 0x472:
            return self._limit_replies(int(number(f, "motor")), text(f, "kind"))
        elif can_id == 0x474:
            for j in (
                _motors(int(number(f, "motor"))) if not self.faults.ignore_limit_writes else []
            ):
                d.set_firmware_limits(
                    j,
                    lower=optional_number(f, "min_angle_rad"),
                    upper=optional_number(f, "max_angle_rad"),
                    max_speed=optional_number(f, "max_speed_radps"),
                )
            return [_ack(0x74)]
        elif can_id == 0x475:
            for j in _motors(int(number(f, "motor"))):
                if f["apply_acc"]:
                    d.set_firmware_limits(j, max_acceleration=optional_number(f, "max_acc_radps2"))
            if f["clear_errors"]:
                d.angle_limit_flags[:] = False
            return [(0x476, encode_frame(0x476, {"command_low": 0x75,
                                                 "zero_point_set": bool(f["set_zero"])}))]  # fmt: skip
        elif can_id == 0x477:
            return self._param_replies(text(f, "query"))
        elif can_id == 0x47A:
            self._crash_levels = tuple(int(v) for v in numbers(f, "levels"))
            return [_ack(0x7A)]
        elif can_id == 0x47D:
            self._pendant = {k: int(number(f, k)) for k in self._pendant}
            d.configure_gripper_stroke(self._pendant["max_stroke_mm"])
            return [_ack(0x7D)]
        elif can_id == 0x4AF:
            return list(self._firmware_frames)
        else:
            self.counters.ignored += 1  # MIT, end-pose, trajectories, leader/follower: not emulated
        return []

    def _limit_replies(self, motor: int, kind: str) -> list[tuple[int, bytes]]:
        d = self.dynamics
        out = []
        for j in _motors(motor):
            if kind == "angle_and_speed":
                fields = {
                    "motor": j + 1,
                    "max_angle_rad": float(d.firmware_upper[j]),
                    "min_angle_rad": float(d.firmware_lower[j]),
                    "max_speed_radps": float(d.firmware_max_speed[j]),
                }
                out.append(self._reply(0x473, fields))
            else:
                fields = {"motor": j + 1, "max_acc_radps2": float(d.firmware_max_acceleration[j])}
                out.append(self._reply(0x47C, fields))
        return out

    def _param_replies(self, query: str) -> list[tuple[int, bytes]]:
        if query == "crash_levels":
            return [self._reply(0x47B, {"levels": self._crash_levels}), _ack(0x77)]
        if query == "gripper_pendant":
            return [self._reply(0x47E, dict(self._pendant)), _ack(0x77)]
        return [_ack(0x77)]

    def _reply(self, can_id: int, fields: Mapping[str, object]) -> tuple[int, bytes]:
        return can_id, encode_frame(can_id, {**fields, **self.faults.reply_fields.get(can_id, {})})


def _ack(command_low: int) -> tuple[int, bytes]:
    return 0x476, encode_frame(0x476, {"command_low": command_low, "zero_point_set": False})


def _motors(motor: int) -> list[int]:
    """0x471/0x472/0x474/0x475 motor byte: 1-6 one joint; 7 and 0xFF all six (EnablePiper
    sends 7 and waits for all six joints)."""
    return [motor - 1] if 1 <= motor <= N_JOINTS else list(range(N_JOINTS))


# --- its own process --------------------------------------------------------------------------


def emulate_arm_main(argv: list[str] | None = None) -> int:
    """``cueflow emulate-arm``: an emulated PiPER on a python-can bus until SIGINT/SIGTERM.

    SIGUSR1 makes it go silent (no feedback, no replies), SIGUSR2 brings the feedback back:
    drills and benchmarks of the bridge's feedback watchdog from another process.
    """
    parser = argparse.ArgumentParser(
        prog="cueflow emulate-arm",
        description="An emulated AgileX PiPER on a python-can bus, until SIGINT or SIGTERM "
        "(SIGUSR1: go silent, SIGUSR2: talk again).",
    )
    parser.add_argument("--profile", default="piper_emulated", help="arm profile name or path")
    parser.add_argument("--interface", help="python-can interface (default: the profile's)")
    parser.add_argument("--channel", help="python-can channel (default: the profile's)")
    parser.add_argument("--firmware", default=DEFAULT_FIRMWARE, help="version the arm reports")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this (0: never)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the frame-drop injector")
    parser.add_argument(
        "--lock-memory", action="store_true", help="mlockall, so no page is reclaimed mid-tick"
    )
    args = parser.parse_args(argv)

    profile = load_arm_profile(args.profile)
    interface = args.interface or profile.can.interface
    channel = args.channel or profile.can.channel
    bus = open_bus(interface, channel)
    emulator = PiperEmulator(bus, profile, firmware=args.firmware, seed=args.seed)
    stop = threading.Event()

    def on_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    def on_silence(signum: int, frame: FrameType | None) -> None:
        emulator.faults.silent = signum == signal.SIGUSR1

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGUSR1, on_silence)
    signal.signal(signal.SIGUSR2, on_silence)
    if args.seconds > 0:
        timer = threading.Timer(args.seconds, stop.set)
        timer.daemon = True  # a SIGTERM before it fires must not wait for it
        timer.start()
    if args.lock_memory:
        print(lock_memory(), file=sys.stderr)
    gc.collect()  # set-up objects are long-lived: keep full collections out of the feedback loop
    gc.freeze()
    print(f"emulated PiPER ({args.firmware}) on {interface}:{channel}", flush=True)
    try:
        emulator.run(stop)
    finally:
        bus.shutdown()
    c = emulator.counters
    with contextlib.suppress(BrokenPipeError):  # the parent may have gone first
        print(f"stopped: {c.ticks} ticks, {c.feedback_sent} frames sent, {c.host_frames} received")
    return 0


if __name__ == "__main__":
    sys.exit(emulate_arm_main())
