"""The robot bridge: drives a PiPER from action chunks at 200 Hz, safely.

Lifecycle (as ros2_control's hardware components)::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
         ^                          |   ^                    |
         +--------cleanup()---------+   +---deactivate()-----+
                                    ^
    any fault of the e-stop tier -> ESTOPPED --recover() (at rest)--+

* ``configure``: feedback arriving, firmware version accepted by the profile, firmware-side
  limits written and read back (:mod:`cueflow_rt.arm.configure`). Nothing moves.
* ``activate``: enable as the SDK does (repeat 0x471 until all six joints report enabled),
  enable the gripper where it is, and hold the measured pose: the first command is where the arm
  already is (no jump).
* ``tick`` (200 Hz, paced by ``run``): queue target -> limits and keep-out -> Ruckig -> keep-out
  of the command -> per-tick step clamp against the latest joint feedback (the very last
  check) -> codec -> bus. It returns what was actually sent (LeRobot's ``send_action`` style)
  and never raises for a fault: it reacts in the profile's tiers (:mod:`cueflow_rt.arm.safety`).
* ``disable`` and ``recover`` cut the motor power (the arm drops): allowed only at rest.

The step clamp bounds every command to within ``step_clamp_joint`` of the measured joints, so
a host that dies at any moment leaves at most one tick of motion commanded.

Stop signals (SIGINT, SIGTERM): inside ``run`` they end the run as a fault of the signal tier
(hold, then damped e-stop; ``run`` returns). From the first ``configure``/``activate`` on the
main thread until ``close``, the bridge also handles them everywhere else: one that arrives
during a call of the bridge's (``configure``, ``activate``, ``deactivate``, ``fail_safe``,
``tick``, ...) waits for that call to finish or raise, never breaking it off half-way; then an
active arm gets the same hold and damped e-stop, and only after it the signal has its usual
effect (KeyboardInterrupt; SIGTERM's default, the process ending, as SystemExit(143)).

Layering: nothing here imports torch, the policy, steering, grounding or the simulator.
"""

from __future__ import annotations

import collections
import enum
import functools
import gc
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Concatenate, ParamSpec, TypeVar

import can
import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import (
    ArmState,
    ChunkQueue,
    CueflowError,
    FirmwareVersion,
    PushResult,
    encode_joint_command_into,
)
from cueflow_rt.arm.bus_io import BRIDGE_FEEDBACK_FILTERS, ArmLink
from cueflow_rt.arm.can_bus import SendFailure, classify_send_error, open_bus
from cueflow_rt.arm.configure import (
    FirmwareLimitsReadBack,
    check_firmware,
    wait_for_feedback,
    write_firmware_limits,
)
from cueflow_rt.arm.errors import (
    BridgeError,
    BusOffError,
    EnableTimeoutError,
    FeedbackTimeoutError,
    LifecycleError,
    NotAtRestError,
)
from cueflow_rt.arm.fault_state import (
    ESTOP_RESENDS,
    FaultInputs,
    FaultState,
    clear_faults,
    confirm_estop,
    enter_estop,
    estop_done,
    estop_send_result,
    flag_rejected_frame,
    latch,
    note_faults,
    send_failed,
    send_succeeded,
    step_faults,
)
from cueflow_rt.arm.fields import text
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.arm.pacing import deadlines, install_stop_signals
from cueflow_rt.arm.realtime import short_gil_switch
from cueflow_rt.arm.safety import Fault, at_rest
from cueflow_rt.arm.signal_guard import SignalGuard
from cueflow_rt.arm.smoothing import Smoother
from cueflow_rt.arm.tick_timing import TickTimer
from cueflow_rt.config import ArmProfile

__all__ = ["ArmBridge", "BridgeState", "Motion", "TickResult"]

FloatArray = npt.NDArray[np.float64]
N_JOINTS = 6
P = ParamSpec("P")
R = TypeVar("R")


class BridgeState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"  # bus up, feedback arriving, state readable; nothing commanded
    ACTIVE = "active"  # enabled, commands flowing every tick
    ESTOPPED = "estopped"  # damped e-stop sent; leaves only by recover() at rest


class Motion(enum.Enum):
    IDLE = "idle"  # not active: nothing commanded
    TRACKING = "tracking"  # following the queue's target
    HOLDING = "holding"  # a hold-tier fault: decelerating to, or holding, a stop (powered)


@dataclass(frozen=True, slots=True)
class TickResult:
    state: BridgeState
    motion: Motion
    sent: FloatArray | None  # (7,) joints rad + gripper m put on the bus this tick, or None
    new_faults: frozenset[Fault]  # conditions that started this tick
    faults: frozenset[Fault]  # conditions present this tick
    step_clamped: bool  # the last check moved the command
    queue_status: str  # the queue sample's status ("tracking", "holding", ...) or ""


def _bridge_call(
    method: Callable[Concatenate[ArmBridge, P], R],
) -> Callable[Concatenate[ArmBridge, P], R]:
    """A call of the bridge's: a stop signal that arrives in it waits until it ends (returns or
    raises), so that no activation or tick is broken off half-way (``_on_stop_signal``)."""

    @functools.wraps(method)
    def call(self: ArmBridge, /, *args: P.args, **kwargs: P.kwargs) -> R:
        self._calls += 1
        try:
            return method(self, *args, **kwargs)
        finally:
            self._calls -= 1
            if self._calls == 0 and self._stop_signal is not None:
                self._stop_for_signal()

    return call


class ArmBridge:
    """One PiPER on one bus. Use from one thread (the tick's); ``push_chunk`` may be called
    from a producer thread.

    ``handle_signals=False``: the bridge installs no SIGINT/SIGTERM handlers of its own outside
    ``run`` (for a host that owns them, e.g. rclpy); see the module docstring."""

    def __init__(
        self,
        profile: ArmProfile,
        bus: can.BusABC | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        kinematics: PiperKinematics | None = None,
        configure_timeout_s: float = 2.0,
        enable_timeout_s: float = 3.0,
        handle_signals: bool = True,
    ) -> None:
        self.profile = profile
        self._owns_bus = bus is None
        if bus is None:  # opened here: only the frames the bridge reads (kernel-side on SocketCAN)
            bus = open_bus(
                profile.can.interface, profile.can.channel, can_filters=BRIDGE_FEEDBACK_FILTERS
            )
        self.link = ArmLink(bus, clock=clock)
        self.clock = clock
        self.kinematics = kinematics or PiperKinematics(profile)
        self.configure_timeout_s = configure_timeout_s
        self.enable_timeout_s = enable_timeout_s
        self.state = BridgeState.UNCONFIGURED
        self.motion = Motion.IDLE
        self.firmware: FirmwareVersion | None = None
        self.firmware_limits: FirmwareLimitsReadBack | None = None
        self.queue: ChunkQueue | None = None
        self.smoother: Smoother | None = None
        self.timer = TickTimer(profile.rates.command_dt)

        s = profile.safety
        self._clamp = np.asarray(s.step_clamp_joint, dtype=np.float64)
        self._lower = np.asarray(profile.limits.lower, dtype=np.float64)
        self._upper = np.asarray(profile.limits.upper, dtype=np.float64)
        self._effort = profile.gripper.effort
        self._safe_lower = profile.limits.safe_lower
        self._safe_upper = profile.limits.safe_upper
        self._gripper_min = profile.gripper.width_min
        self._gripper_max = profile.gripper.width_max
        self._goal_step = -1  # the queue step whose action was last keep-out checked
        self._goal_clear = True
        # Preallocated wire buffers: 5 frames (0x151, 0x155-0x157, 0x159) of 8 bytes.
        self._buffer = bytearray(40)
        self._messages = [can.Message(is_extended_id=False, dlc=8) for _ in range(5)]

        # Fault bookkeeping: plain state, one step_faults per active tick (arm/fault_state.py).
        self.fault_state = FaultState()
        self._braking = False  # the smoother is braking (stop() called, not yet resumed)
        self._hold_requested = False  # deactivate(): brake and hold whatever the queue says

        self._t_activated = 0.0
        self._step0 = 0
        self._last_fresh_chunk = 0.0
        self.last_sent: FloatArray | None = None

        # Stop signals outside run() (_on_stop_signal): installed by configure()/activate().
        self._signals = SignalGuard(self._on_stop_signal)
        self._handle_signals = handle_signals
        self._calls = 0  # calls of the bridge's in progress (nested: run -> tick)
        self._stop_signal: int | None = None  # a stop signal waiting for them to end

    # --- lifecycle ------------------------------------------------------------------------------

    @_bridge_call
    def configure(self) -> None:
        """UNCONFIGURED -> INACTIVE: check the arm before anything can move."""
        self._install_signals()
        self._require(BridgeState.UNCONFIGURED, "configure")
        if self.link.bus_off():
            raise BusOffError("the CAN bus is off: bring the interface up before configuring")
        wait_for_feedback(self.link, self.profile, self.configure_timeout_s)
        self.firmware = check_firmware(self.link, self.profile, self.configure_timeout_s)
        if self.profile.firmware_limits.write_at_configure:
            self.firmware_limits = write_firmware_limits(
                self.link, self.profile, self.configure_timeout_s
            )
        self.state = BridgeState.INACTIVE

    @_bridge_call
    def activate(self) -> None:
        """INACTIVE -> ACTIVE: enable, then hold the measured pose.

        A failure before the first enable frame leaves the bridge INACTIVE and the arm as it
        was. One after it (joints that do not all report enabled, feedback gone, a pose outside
        the limits, a failed send) e-stops the arm, damped, and leaves the bridge ESTOPPED
        before the error is raised: never a powered arm that nothing commands while the bridge
        reads INACTIVE. ``recover()`` at rest, then ``activate()`` again."""
        self._install_signals()
        self._require(BridgeState.INACTIVE, "activate")
        state = wait_for_feedback(self.link, self.profile, self.configure_timeout_s)
        faults = self._arm_reported_faults(state)
        if faults:
            names = ", ".join(sorted(f.value for f in faults))
            raise LifecycleError(f"the arm reports {names}: clear it (recover() at rest) first")
        try:
            self._enable_and_hold()
        except BaseException:
            self._abort_activation()
            raise

    def _enable_and_hold(self) -> None:
        self._enable_joints()
        q, gripper = self._measured_pose()
        # The gripper is enabled where it is, with the profile's grip effort.
        self.link.send_fields(
            0x159, {"stroke_m": gripper, "effort_nm": self._effort, "enable": "enable"}
        )
        hold = np.array([*q, gripper], dtype=np.float64)
        self.smoother = Smoother(self.profile, hold)
        hold32 = hold.astype(np.float32)
        if self.queue is None:
            self.queue = ChunkQueue(hold32)
        else:
            self.queue.reset(hold32)
        now = self.clock()
        self._t_activated = now
        self._step0 = self.queue.next_step
        self._last_fresh_chunk = now
        self._clear_faults()
        self.last_sent = None
        self.state = BridgeState.ACTIVE
        self.motion = Motion.TRACKING

    def _abort_activation(self) -> None:
        """The damped e-stop of an activation that failed once enabling began, sent until the
        arm confirms it (or ESTOP_RESENDS times)."""
        self._enter_estop(None)  # raised by activate() itself: no last_error
        for _ in self._paced():
            self.tick()  # the e-stopped tick: resend until confirmed
            if self._estop_done():
                break

    @_bridge_call
    def deactivate(self, timeout_s: float = 3.0) -> None:
        """ACTIVE -> INACTIVE: brake to a stop within the smoothing limits and hold it, powered
        (the arm keeps its last target). Use ``disable()`` at rest to power down."""
        self._require(BridgeState.ACTIVE, "deactivate")
        assert self.smoother is not None
        self._hold_requested = True
        deadline = self.clock() + timeout_s
        try:
            for _ in self._paced():
                self.tick()
                if self.state is not BridgeState.ACTIVE:
                    return  # a fault e-stopped the arm while braking
                stopped = bool(np.all(np.abs(self.smoother.velocity) < 1e-9))
                # A stop signal while braking: hold on until its e-stop (as run() does), rather
                # than leave an enabled arm behind when the signal ends the program.
                book = self.fault_state
                signalled = Fault.SIGNAL in book.latched and book.estop_deadline is not None
                if (stopped or self.clock() > deadline) and not signalled:
                    break
        finally:
            self._hold_requested = False
        self.state = BridgeState.INACTIVE
        self.motion = Motion.IDLE

    @_bridge_call
    def disable(self, timeout_s: float = 1.0) -> None:
        """Power the joints down (0x471 disable): the arm drops, so only at the rest pose."""
        self._require(BridgeState.INACTIVE, "disable")
        self._require_rest("disable")
        self.link.send_fields(0x471, {"motor": 7, "action": "disable"})
        self.link.wait(lambda s: not any(s.enabled), timeout_s)

    def cleanup(self) -> None:
        """INACTIVE -> UNCONFIGURED. Sends nothing: an enabled arm keeps holding its target."""
        self._require(BridgeState.INACTIVE, "cleanup")
        self.state = BridgeState.UNCONFIGURED

    @_bridge_call
    def estop(self) -> None:
        """Operator e-stop (damped: the motors become dampers), from any state. Tick (or
        ``run``) afterwards: the frame is resent until the arm's status confirms it."""
        self.fault_state.last_error = None
        self._enter_estop(None)

    @_bridge_call
    def recover(self, timeout_s: float = 2.0) -> None:
        """ESTOPPED (or an arm that reports an error) -> INACTIVE. An operator's call, at rest:
        the reset (0x150 = 2) that clears the e-stop cuts the motor power and drops the arm."""
        if self.state not in (BridgeState.ESTOPPED, BridgeState.INACTIVE):
            raise LifecycleError(f"recover() from {self.state.value}: only when e-stopped")
        if self.link.bus_off():
            raise BusOffError("the CAN bus is still off: restore it before recovering")
        wait_for_feedback(self.link, self.profile, timeout_s)
        self._require_rest("reset")
        self.link.send_fields(0x150, {"estop": "resume"})
        state = self.link.wait(
            lambda s: s.status is not None and not self._arm_reported_faults(s), timeout_s
        )
        if state is None:
            raise FeedbackTimeoutError("the arm did not leave its e-stop/error state after reset")
        self._clear_faults()
        self.state = BridgeState.INACTIVE if self.firmware is not None else BridgeState.UNCONFIGURED
        self.motion = Motion.IDLE

    def close(self) -> None:
        """Put the stop signals' previous handlers back, and close the bus if it opened it."""
        self._signals.restore()
        if self._owns_bus:
            self.link.bus.shutdown()

    def __enter__(self) -> ArmBridge:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc is not None and self.state is BridgeState.ACTIVE:
                self.fail_safe(Fault.USER_EXCEPTION)
        finally:
            self.close()

    # --- chunks -------------------------------------------------------------------------------

    def push_chunk(
        self, chunk: npt.ArrayLike, k_obs: int, *, next_due: float | None = None
    ) -> PushResult:
        """Hand a chunk (H, 7: joints rad + gripper m) to the queue; an accepted one is fresh.

        ``next_due``: when the producer plans its next chunk (a client that executes ``s`` steps
        of each); the command timeout then counts from it rather than from now, so the planned
        gap is no fault. It is capped at the time this chunk's last step is due: the timeout
        never waits past the end of the plan it was given."""
        if self.queue is None:
            raise LifecycleError("push_chunk before the first activate()")
        array = np.asarray(chunk, dtype=np.float32)
        result = self.queue.push(array, k_obs)
        if result.accepted:
            now = self.clock()
            fresh = now
            if next_due is not None:
                plan_end = (
                    self._t_activated
                    + (k_obs + array.shape[0] - self._step0) / self.profile.rates.action_hz
                )
                fresh = max(now, min(next_due, plan_end))
            self._last_fresh_chunk = fresh
            self._goal_step = -1  # the plan changed: check the goal action again
        return result

    def request_hold(self, hold: bool = True) -> None:
        """While set, the tick brakes within the smoothing limits and holds (powered),
        whatever the queue says, as for a hold-tier fault; cleared, it follows the queue again
        without a jump. For a producer that knows its chunks stopped (a stalled policy link)."""
        self._hold_requested = hold

    # --- the tick -------------------------------------------------------------------------------

    @_bridge_call
    def tick(self) -> TickResult:
        """One control cycle. Never raises for a fault; see the module docstring."""
        start = self.clock()
        self.link.drain()
        if self.state is BridgeState.ACTIVE:
            result = self._tick_active(start)
        elif self.state is BridgeState.ESTOPPED:
            result = self._tick_estopped()
        else:
            result = TickResult(self.state, Motion.IDLE, None, frozenset(), frozenset(), False, "")
        self.timer.record(start, self.clock() - start)
        return result

    def _tick_active(self, now: float) -> TickResult:
        assert self.smoother is not None and self.queue is not None
        s = self.profile.safety
        joints = self.link.joints()
        t_steps = self._step0 + (now - self._t_activated) * self.profile.rates.action_hz
        sample = self.queue.sample(t_steps)
        goal, goal_ok = self._checked_target(sample.target, sample.next_step)
        seen = FaultInputs(
            now=now,
            feedback_stale=joints is None or joints[1] > s.feedback_stale_timeout_s,
            status=self._changed_status(),
            drivers=self._changed_drivers(),
            no_fresh_chunk=now - self._last_fresh_chunk > s.command_timeout_s,
            bus_off=self.link.bus_off(),
            bus_off_frames=self.link.bus_off_frames,
            target_rejected=not goal_ok,
        )
        verdict = step_faults(self.fault_state, seen, s)
        new = verdict.new
        if verdict.estop is not None:
            self._enter_estop(verdict.estop)
            return self._result(None, new, False, sample.status)
        if joints is None:
            return self._result(None, new, False, sample.status)  # nothing to clamp against
        # (A profile that maps feedback_stale to "hold" gets here with old feedback: the step
        # clamp then uses the newest joints there are.)

        if self._hold_requested or verdict.hold:
            if not self._braking:
                self.smoother.stop()
                self._braking = True
            self.motion = Motion.HOLDING
        else:
            if self._braking:
                self.smoother.resume()
                self._braking = False
            self.motion = Motion.TRACKING
        position = self.smoother.update(goal).position  # the goal is ignored while braking

        # Keep-out of the command itself: Ruckig's path between two clear targets may cut a box.
        if self.kinematics.keep_out_hits(position[:N_JOINTS]):
            rejected = verdict.conditions | {Fault.TARGET_REJECTED}
            new |= note_faults(self.fault_state, rejected, now, s)
            held = self.last_sent if self.last_sent is not None else position
            self.smoother.reset(held)  # stop dead at the boundary: safety over smoothness
            self._braking = False
            self.motion = Motion.HOLDING
            position = held
        return self._send_command(position, np.asarray(joints[0]), new, sample.status)

    def _checked_target(
        self, sampled: npt.NDArray[np.float32], next_step: int
    ) -> tuple[FloatArray, bool]:
        """The queue's target into the safe limits, and whether it may be followed.

        Keep-out is checked on each planned action once, when it becomes the goal the
        interpolation moves toward (15 Hz, not 200), so a refused action brakes the arm early;
        the command itself is checked every tick after Ruckig.
        """
        assert self.queue is not None
        goal = sampled.astype(np.float64)
        if not np.all(np.isfinite(goal)):  # the queue refuses non-finite chunks; belt and braces
            return goal, False
        goal[:N_JOINTS] = np.clip(goal[:N_JOINTS], self._safe_lower, self._safe_upper)
        goal[N_JOINTS] = min(max(goal[N_JOINTS], self._gripper_min), self._gripper_max)
        if next_step != self._goal_step:
            self._goal_step = next_step
            plan = self.queue.leftover()
            action = plan.actions[0] if plan.real_steps > 0 else sampled
            q = np.clip(action[:N_JOINTS].astype(np.float64), self._safe_lower, self._safe_upper)
            self._goal_clear = bool(np.all(np.isfinite(q))) and not self.kinematics.keep_out_hits(q)
        return goal, self._goal_clear

    def _send_command(
        self, position: FloatArray, measured: FloatArray, new: frozenset[Fault], qstatus: str
    ) -> TickResult:
        """The last check (step clamp against feedback), then codec and bus."""
        s = self.profile.safety
        q = np.clip(position[:N_JOINTS], measured - self._clamp, measured + self._clamp)
        gripper = float(position[N_JOINTS])
        measured_gripper = self.link.gripper_width
        if measured_gripper is not None:
            gripper = min(
                max(gripper, measured_gripper - s.step_clamp_gripper),
                measured_gripper + s.step_clamp_gripper,
            )
        clamped = bool(np.any(q != position[:N_JOINTS])) or gripper != float(position[N_JOINTS])
        # Never a frame that is not finite and inside the vendor limits (the codec checks
        # finiteness again and raises; this check keeps it a status value).
        inside = bool(((q >= self._lower) & (q <= self._upper)).all())  # NaN compares False
        if not (inside and self._gripper_min <= gripper <= self._gripper_max):
            flag_rejected_frame(self.fault_state)
            return self._result(None, new, clamped, qstatus)
        try:
            ids = encode_joint_command_into(
                self._buffer,
                q.tolist(),
                gripper,
                self._effort,
                "enable",
                s.speed_percent,
            )
        except CueflowError:
            flag_rejected_frame(self.fault_state)
            return self._result(None, new, clamped, qstatus)
        try:
            for k, can_id in enumerate(ids):
                msg = self._messages[k]
                msg.arbitration_id = can_id
                msg.data = self._buffer[8 * k : 8 * k + 8]
                msg.timestamp = 0.0
                self.link.bus.send(msg)
        except (can.CanError, OSError) as exc:
            bus_off = classify_send_error(exc, self.link.bus) is SendFailure.BUS_OFF
            send_failed(self.fault_state, exc, bus_off=bus_off)
            return self._result(None, new, clamped, qstatus)
        send_succeeded(self.fault_state)
        sent = np.array([*q, gripper])
        self.last_sent = sent
        return self._result(sent, new, clamped, qstatus)

    def _tick_estopped(self) -> TickResult:
        # Resend the e-stop until the arm's status confirms it (a frame lost to a failing bus
        # must not leave the arm running); after that, send nothing.
        # A send that fails (bus-off) is retried on every tick for as long as it fails.
        book = self.fault_state
        if not book.estop_confirmed:
            status = self.link.status_bytes
            if status is not None and status[1] == 0x01:  # 0x2A1 arm_status: emergency_stop
                confirm_estop(book)
            elif book.estop_delivered < ESTOP_RESENDS:
                self._send_estop()
        return self._result(None, frozenset(), False, "")

    def _send_estop(self) -> None:
        try:
            self.link.send_fields(0x150, {"estop": "quick_stop"})
        except (can.CanError, OSError):
            estop_send_result(self.fault_state, delivered=False)
            return
        estop_send_result(self.fault_state, delivered=True)

    def _enter_estop(self, fault: Fault | None) -> None:
        self.state = BridgeState.ESTOPPED
        self.motion = Motion.IDLE
        self._braking = False
        enter_estop(self.fault_state, fault)
        self._send_estop()

    # --- faults -------------------------------------------------------------------------------

    def _changed_status(self) -> bytes | None:
        """The arm's 0x2A1 status if it changed since the last tick (decoded only then)."""
        link = self.link
        if not (link.status_changed and link.status_bytes is not None):
            return None
        link.status_changed = False
        return link.status_bytes

    def _changed_drivers(self) -> dict[int, bytes] | None:
        """The drivers' 0x261-0x266 frames if one changed since the last tick."""
        if not self.link.driver_changed:
            return None
        self.link.driver_changed = False
        return self.link.driver_bytes

    def _arm_reported_faults(self, state: ArmState) -> frozenset[Fault]:
        out: set[Fault] = set()
        if state.status is not None:
            name = text(state.status, "arm_status")
            if name == "collision":
                out.add(Fault.ARM_COLLISION)
            elif name != "normal":
                out.add(Fault.ARM_ERROR)
        return frozenset(out)

    def _clear_faults(self) -> None:
        clear_faults(self.fault_state, self.link.bus_off_frames)

    # What the fault bookkeeping holds, read-only: the faults present at the last tick, how
    # often each started and when, what e-stopped the arm and its typed error.

    @property
    def faults(self) -> frozenset[Fault]:
        return self.fault_state.faults

    @property
    def fault_counts(self) -> collections.Counter[Fault]:
        return self.fault_state.counts

    @property
    def fault_log(self) -> collections.deque[tuple[float, Fault]]:
        return self.fault_state.log

    @property
    def stop_fault(self) -> Fault | None:
        return self.fault_state.stop_fault

    @property
    def last_error(self) -> BridgeError | None:
        return self.fault_state.last_error

    def raise_for_fault(self) -> None:
        """Raise the typed error of an e-stop the tick made (after it made the arm safe)."""
        if self.state is BridgeState.ESTOPPED and self.last_error is not None:
            raise self.last_error

    # --- helpers ------------------------------------------------------------------------------

    def _result(
        self, sent: FloatArray | None, new: frozenset[Fault], clamped: bool, qstatus: str
    ) -> TickResult:
        return TickResult(self.state, self.motion, sent, new, self.faults, clamped, qstatus)

    def _require(self, state: BridgeState, call: str) -> None:
        if self.state is not state:
            raise LifecycleError(f"{call}() needs the {state.value} state; the bridge is "
                                 f"{self.state.value}")  # fmt: skip

    def _require_rest(self, what: str) -> None:
        self.link.drain()
        joints = self.link.joints()
        fresh = joints is not None and joints[1] <= self.profile.safety.feedback_stale_timeout_s
        if not fresh or joints is None or not at_rest(joints[0], self.profile):
            where = "unknown (no fresh feedback)" if not fresh or joints is None else joints[0]
            raise NotAtRestError(
                f"{what} drops the arm: refused away from the rest pose "
                f"{self.profile.safety.rest_pose} (±{self.profile.safety.rest_tolerance} rad); "
                f"the arm is at {where}"
            )

    def _enable_joints(self) -> None:
        """Repeat 0x471 (all joints, enable) until all six report enabled, as piper-sdk does."""
        deadline = self.clock() + self.enable_timeout_s
        fresh = 0.1  # s; the enable bits come at 40 Hz
        while True:
            self.link.send_fields(0x471, {"motor": 7, "action": "enable"})
            if self.link.wait(lambda s: _all_enabled_since(s, fresh), 0.05) is not None:
                return
            if self.clock() > deadline:
                raise EnableTimeoutError(
                    f"the joints did not all report enabled within {self.enable_timeout_s} s "
                    f"(last: {self.link.state().enabled})"
                )

    def _measured_pose(self) -> tuple[list[float], float]:
        joints = self.link.joints()
        if joints is None or joints[1] > 2 * self.profile.safety.feedback_stale_timeout_s:
            raise FeedbackTimeoutError("no fresh joint feedback to hold at activation")
        q = joints[0]
        if not all(
            lo - 0.01 <= v <= hi + 0.01
            for v, lo, hi in zip(q, self._lower, self._upper, strict=True)
        ):
            raise LifecycleError(f"the measured pose {q} is outside the vendor joint limits")
        g = self.link.gripper_width or 0.0
        grip = self.profile.gripper
        return q, min(max(g, grip.width_min), grip.width_max)

    # --- running --------------------------------------------------------------------------------

    def _paced(self) -> Iterator[int]:
        return deadlines(self.clock, self.profile.rates.command_dt, self._count_overruns)

    def _count_overruns(self, skipped: int) -> None:
        self.timer.overruns += skipped

    def _on_signal(self, signum: int) -> None:
        latch(self.fault_state, Fault.SIGNAL)  # the next tick holds, then e-stops

    def _install_signals(self) -> None:
        if self._handle_signals:
            self._signals.install()

    def _on_stop_signal(self, signum: int) -> None:
        """SIGINT/SIGTERM outside run()'s own handlers (the lifetime ones, ``_install_signals``).
        Python runs it on the main thread, between two bytecodes of whatever runs there."""
        if self.state is BridgeState.ACTIVE:
            self._on_signal(signum)  # a tick loop in progress (deactivate, fail_safe) reacts
        self._stop_signal = signum
        if self._calls == 0:  # no call of the bridge's interrupted: act now
            self._stop_for_signal()
        # else the outermost call in progress acts when it ends (_bridge_call)

    def _stop_for_signal(self) -> None:
        """The end run() gives a stop signal: hold, then the damped e-stop, for an active arm
        (an e-stop still being resent is finished); then the signal's own effect."""
        signum, self._stop_signal = self._stop_signal, None
        assert signum is not None
        # (The signal tier always ends in an e-stop: FaultReactions refuses a plain hold.)
        if self.state is BridgeState.ACTIVE or not self._estop_done():
            self.fail_safe(Fault.SIGNAL)
        self._signals.pass_on(signum)  # raises KeyboardInterrupt, SystemExit, ... (or not)

    @_bridge_call
    def fail_safe(self, fault: Fault) -> None:
        """Hold, then e-stop, per the fault's tier (user exception, signal): ticks until done."""
        latch(self.fault_state, fault)
        for _ in self._paced():
            self.tick()
            if self.state is not BridgeState.ACTIVE and self._estop_done():
                return

    def _estop_done(self) -> bool:
        """Not e-stopped, or the e-stop confirmed or sent ESTOP_RESENDS times."""
        return self.state is not BridgeState.ESTOPPED or estop_done(self.fault_state)

    @_bridge_call
    def run(
        self,
        seconds: float | None = None,
        *,
        on_tick: Callable[[TickResult], None] | None = None,
        until: Callable[[], bool] | None = None,
        handle_signals: bool = True,
    ) -> None:
        """Tick at the command rate for ``seconds`` (or until ``until()``), calling ``on_tick``
        (user code) after each tick. An exception in ``on_tick``, SIGINT or SIGTERM holds, then
        e-stops (``hold_then_estop``); the exception is re-raised afterwards. An e-stop for a
        fault ends the run with its typed error (``raise_for_fault``).

        ``handle_signals=False``: no handlers of run's own; with the bridge's lifetime handlers
        in place (the module docstring) a signal then also holds and e-stops the arm, but is
        raised afterwards (KeyboardInterrupt, SystemExit) instead of ending the run quietly."""
        self._require(BridgeState.ACTIVE, "run")
        # Everything alive now (modules, the URDF model, profiles) is long-lived: move it out of
        # the collector's sight while the loop runs. A full collection of it takes 10-30 ms
        # here and would land in some tick as jitter; frozen, collections scan only what the
        # loop allocates. (No gc.collect() first: with the GIL held for that long, other
        # threads, an in-process emulator among them, would stall.) Unfrozen when run() ends.
        gc.freeze()
        user_error: BaseException | None = None
        restore = install_stop_signals(self._on_signal) if handle_signals else None
        end = None if seconds is None else self.clock() + seconds
        try:
            with short_gil_switch():  # the tick's waits for the GIL: see realtime.py
                user_error = self._tick_until(end, until, on_tick)
        finally:
            gc.unfreeze()  # back to normal collection (and a clean interpreter exit)
            if restore is not None:
                restore()
        if user_error is not None:
            raise user_error
        if self.stop_fault is not Fault.SIGNAL:
            self.raise_for_fault()

    def _tick_until(
        self,
        end: float | None,
        until: Callable[[], bool] | None,
        on_tick: Callable[[TickResult], None] | None,
    ) -> BaseException | None:
        """run()'s loop; the exception ``on_tick`` raised, if it did."""
        user_error: BaseException | None = None
        for _ in self._paced():
            result = self.tick()
            if on_tick is not None and user_error is None and self.state is BridgeState.ACTIVE:
                try:
                    on_tick(result)
                except Exception as exc:  # user code: make the arm safe, then re-raise
                    user_error = exc
                    latch(self.fault_state, Fault.USER_EXCEPTION)
            if self.state is not BridgeState.ACTIVE:
                if self._estop_done():
                    break
                continue
            pending = self.fault_state.estop_deadline is not None
            if not pending and (
                (end is not None and self.clock() >= end) or (until is not None and until())
            ):
                break
        return user_error


def _all_enabled_since(state: ArmState, fresh_s: float) -> bool:
    return state.all_enabled and all(
        age is not None and age <= fresh_s for age in state.enabled_age_s
    )
