"""The arm side's pieces timed inside the live 200 Hz ticks (instance attributes shadow the
bridge's methods for the run, and are restored after it)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from cueflow_rt.bench.e2e.measure import Segment, Series, percentiles


class _TimedQueue:
    """The bridge's ChunkQueue with ``sample`` and ``push`` timed; everything else forwarded."""

    def __init__(self, queue: Any, sample: Series, push: Series) -> None:
        self._queue, self._sample, self._push = queue, sample, push

    def sample(self, t: float) -> Any:
        t0 = time.perf_counter()
        out = self._queue.sample(t)
        self._sample.add(time.perf_counter() - t0)
        return out

    def push(self, chunk: Any, k_obs: int) -> Any:
        t0 = time.perf_counter()
        out = self._queue.push(chunk, k_obs)
        self._push.add(time.perf_counter() - t0)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._queue, name)


def _timed(fn: Callable[..., Any], series: Series) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        series.add(time.perf_counter() - t0)
        return out

    return wrapper


class ArmProbes:
    """Times the tick's pieces in place (instance attributes shadow the bridge's methods)."""

    def __init__(self) -> None:
        names = ("queue_sample", "queue_push", "limits", "ruckig", "codec", "bus_send_tick")
        self.series = {n: Series() for n in names}
        self._send_acc = 0.0
        self._restore: list[Callable[[], None]] = []
        self.segment: Segment | None = None

    def attach(self, bridge: Any) -> None:
        import cueflow_rt.arm.bridge as bridge_module

        s = self.series
        if not isinstance(bridge.queue, _TimedQueue):
            bridge.queue = _TimedQueue(bridge.queue, s["queue_sample"], s["queue_push"])
        bridge._checked_target = _timed(bridge._checked_target, s["limits"])
        self.attach_smoother(bridge)
        original_encode = getattr(bridge_module, "encode_joint_command_into")  # noqa: B009
        setattr(bridge_module, "encode_joint_command_into", _timed(original_encode, s["codec"]))  # noqa: B010
        self._restore.append(
            lambda: setattr(bridge_module, "encode_joint_command_into", original_encode)
        )
        bus = bridge.link.bus
        original_send = bus.send

        def send(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            out = original_send(*args, **kwargs)
            self._send_acc += time.perf_counter() - t0
            return out

        bus.send = send
        self._restore.append(lambda: setattr(bus, "send", original_send))
        timer = bridge.timer
        original_record = timer.record

        def record(start: float, work: float) -> None:
            original_record(start, work)
            if self._send_acc > 0.0:
                s["bus_send_tick"].add(self._send_acc)
                self._send_acc = 0.0
            seg = self.segment
            if seg is not None:
                seg.tick_start.add(start)
                seg.tick_work.add(work)

        timer.record = record
        self._restore.append(lambda: setattr(timer, "record", original_record))

    def attach_smoother(self, bridge: Any) -> None:
        """After every ``activate`` (it builds a new smoother)."""
        smoother = bridge.smoother
        if smoother is not None and not getattr(smoother, "_bench_timed", False):
            smoother.update = _timed(smoother.update, self.series["ruckig"])
            smoother._bench_timed = True

    def detach(self) -> None:
        for undo in reversed(self._restore):
            undo()
        self._restore.clear()

    def summary(self) -> dict[str, dict[str, float]]:
        return {n: percentiles(s.values, 1e6) for n, s in self.series.items()}
