"""The bridge's end of the bus: receive into the arm-state aggregator, send checked frames.

One thread uses it (the bridge's): every tick drains what has arrived since the last one, and
no reader thread competes with the tick for the GIL. (A reader thread was tried: with the arm's
3,040 frames/s it did not make the tick cheaper on a 2-core machine, it only moved the cost and
added contention.) The price is python-can's per-frame receive cost inside the tick, about 5-15
us a frame depending on the interface, for ~15 feedback frames per tick.

Each frame is stamped on the bridge's monotonic clock when it is taken off the bus, not when the
drain began: every ``recv`` is a system call that lets go of the GIL, and with a busy Python
thread in the same process each one can wait a switch interval to get it back, so a drain of
20-40 frames took up to 200 ms. Stamped at the drain's start, the newest joints then looked that
old, and the tick e-stopped on stale feedback that had in fact just arrived (``cueflow bench
e2e``; ``realtime.short_gil_switch`` shortens the waits themselves).

Receive filters: a drain is ``recv(0.0)`` until it returns None. Where python-can filters in
Python (every interface that does not set them in the kernel or the driver: virtual,
udp_multicast, slcan, ...), ``recv(0.0)`` also returns None at the first frame the filters
reject, with frames still queued behind it: a drain would stop there, the tick would fall
further behind the arm every period (9 of the 15 feedback frames per tick are rejected) and the
backlog would be stamped as new when it finally came through. So the link takes such filters
over and applies them itself after receiving; filters the kernel or the driver applies stay
where they are.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import can
from can.typechecking import CanFilters

from cueflow_rt._rust import (
    ArmState,
    ArmStateAggregator,
    CueflowError,
    Frame,
    Protocol,
    decode_frame,
    encode_frame,
)
from cueflow_rt.arm.can_bus import CAN_ERR_BUSOFF, is_bus_off

__all__ = ["BRIDGE_FEEDBACK_FILTERS", "ArmLink"]

JOINT_IDS = (0x2A5, 0x2A6, 0x2A7)
STATUS_ID = 0x2A1
GRIPPER_ID = 0x2A8
DRIVER_LOW_IDS = range(0x261, 0x267)
# What the bridge reads: status, joints, gripper, the drivers' enable and fault bits, and the
# configuration replies. Passed as python-can ``can_filters``, SocketCAN applies them in the
# kernel, so the 9 frames per tick it does not need (end pose 0x2A2-0x2A4, high-speed driver
# 0x251-0x256) never reach Python; elsewhere the link drops them after receiving (see above).
_BRIDGE_IDS = (STATUS_ID, *JOINT_IDS, GRIPPER_ID, *DRIVER_LOW_IDS,
               0x473, 0x476, 0x47B, 0x47C, 0x47E, 0x4AF)  # fmt: skip
BRIDGE_FEEDBACK_FILTERS = [
    {"can_id": can_id, "can_mask": 0x7FF, "extended": False} for can_id in _BRIDGE_IDS
]


class ArmLink:
    def __init__(
        self,
        bus: can.BusABC,
        *,
        clock: Callable[[], float] = time.monotonic,
        protocol: Protocol = Protocol.V2,
        max_frames_per_drain: int = 512,
    ) -> None:
        self.bus = bus
        self.clock = clock
        self._accepts = _software_filters(bus)  # None: every frame that recv() returns
        self.aggregator = ArmStateAggregator(protocol)
        self.max_frames_per_drain = max_frames_per_drain
        # The raw bytes of the latest status and driver frames: the tick re-decodes them only
        # when they change (almost never), instead of building a full ArmState every tick.
        self.status_bytes: bytes | None = None
        self.status_changed = False
        self.driver_bytes: dict[int, bytes] = {}
        self.driver_changed = False
        self._gripper_bytes: bytes | None = None
        self.gripper_width: float | None = None  # m, the newest 0x2A8 stroke
        self.last_joint_frame_t: float | None = None  # when the newest 0x2A5-0x2A7 was drained
        self.error_frames = 0
        self.bus_off_frames = 0  # SocketCAN error frames with the bus-off class bit
        self.decode_errors = 0

    def drain(self) -> int:
        """Feed every frame that has arrived (at most ``max_frames_per_drain``); return the
        count."""
        n = 0
        while n < self.max_frames_per_drain:
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            n += 1
            self._take(msg, self.clock())
        return n

    def _take(self, msg: can.Message, now: float) -> None:
        if msg.is_error_frame:
            self.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self.bus_off_frames += 1
            return
        if msg.is_extended_id or msg.is_remote_frame:
            return
        can_id = msg.arbitration_id
        if self._accepts is not None and not self._accepts(can_id):
            return
        data = bytes(msg.data)
        try:
            self.aggregator.feed(can_id, data, now)
        except CueflowError:
            self.decode_errors += 1  # malformed feedback: counted, never trusted
            return
        if can_id in JOINT_IDS:
            self.last_joint_frame_t = now
        elif can_id == STATUS_ID:
            if data != self.status_bytes:
                # Bytes first, then the flag (kept in that order should a reader thread return).
                self.status_bytes, self.status_changed = data, True
        elif can_id == GRIPPER_ID:
            if data != self._gripper_bytes:
                self._gripper_bytes = data
                frame = decode_frame(can_id, data)
                stroke = frame["stroke_m"] if isinstance(frame, Frame) else None
                self.gripper_width = float(stroke) if isinstance(stroke, float) else None
        elif can_id in DRIVER_LOW_IDS and self.driver_bytes.get(can_id) != data:
            self.driver_bytes[can_id] = data
            self.driver_changed = True

    def joints(self) -> tuple[list[float], float] | None:
        """The newest complete joint feedback and its age (s), or None."""
        return self.aggregator.joints(self.clock())

    def state(self) -> ArmState:
        return self.aggregator.state(self.clock())

    def bus_off(self) -> bool:
        return is_bus_off(self.bus)

    def send(self, can_id: int, data: bytes | bytearray) -> None:
        """Send one standard-ID frame; python-can's errors propagate (the caller classifies)."""
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def send_fields(self, can_id: int, fields: Mapping[str, object] | None = None) -> None:
        """Encode with our codec (range-checked) and send."""
        self.send(can_id, encode_frame(can_id, fields or {}))

    def wait(
        self, check: Callable[[ArmState], bool], timeout: float, poll: float = 0.002
    ) -> ArmState | None:
        """Drain until ``check(state)`` holds; the state, or None after ``timeout`` seconds."""
        deadline = self.clock() + timeout
        while True:
            self.drain()
            state = self.state()
            if check(state):
                return state
            if self.clock() >= deadline:
                return None
            time.sleep(poll)


def _software_filters(bus: can.BusABC) -> Callable[[int], bool] | None:
    """Take over receive filters that python-can would apply in Python (see the module
    docstring): clear them on the bus and return the same test on a standard ID, or None when
    the bus has no filters or the kernel or driver applies them (python-can's ``_is_filtered``,
    set by SocketCAN, Kvaser and Vector when their own filtering took the filters)."""
    filters = bus.filters
    if not filters or getattr(bus, "_is_filtered", False) is True:
        return None
    bus.set_filters(None)
    return _standard_id_matcher(filters)


def _standard_id_matcher(filters: CanFilters) -> Callable[[int], bool]:
    """python-can's filter semantics for standard (11-bit) frames: ``id & mask == can_id &
    mask`` for any filter not restricted to extended IDs."""
    masks = [
        (f["can_id"] & f["can_mask"], f["can_mask"])
        for f in filters
        if not f.get("extended", False)
    ]
    exact = frozenset(can_id for can_id, mask in masks if mask & 0x7FF == 0x7FF)
    partial = [(can_id, mask) for can_id, mask in masks if mask & 0x7FF != 0x7FF]

    def accepts(arbitration_id: int) -> bool:
        if arbitration_id in exact:
            return True
        return any(arbitration_id & mask == can_id for can_id, mask in partial)

    return accepts
