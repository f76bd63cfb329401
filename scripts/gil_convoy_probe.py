"""How a busy Python thread in the bridge's process delays the 200 Hz tick and ages its feedback.

The emulated arm runs in its own process (SCHED_FIFO 40) on udp_multicast, the bridge ticks at
SCHED_FIFO 50 for 8 s, and a second thread of the bridge's process (SCHED_FIFO 30, as the
producer of ``cueflow bench e2e``) loads it: ``idle`` (sleeps), ``python`` (a pure-Python loop)
or ``render`` (the simulator's renderer, numpy calls that keep the GIL). Per tick it records the
drain's duration, the age of the newest joint feedback right after it, and the frames drained.
The profile's stale-feedback limit is lifted to 5 s, so the run measures rather than e-stops.

    unshare -n sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo &&
        .venv/bin/python scripts/gil_convoy_probe.py python'

The multicast bus must not leave the machine: run it only inside such a private namespace.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time

import numpy as np

from cueflow_rt.arm.bridge import ArmBridge
from cueflow_rt.arm.can_bus import DEFAULT_MULTICAST_GROUP, open_bus
from cueflow_rt.arm.realtime import use_fifo_scheduling
from cueflow_rt.bench.e2e.scene import scene_first_frame
from cueflow_rt.bench.tick import _start_emulator
from cueflow_rt.config import load_arm_profile

SECONDS = 8.0


def busy(load: str, stop: threading.Event) -> None:
    use_fifo_scheduling(30)
    while not stop.is_set():
        if load == "render":
            scene_first_frame()
        elif load == "python":
            total = 0
            for i in range(200_000):
                total += i
        else:
            time.sleep(0.01)


def main(load: str) -> None:
    profile = load_arm_profile("piper_emulated")
    safety = dataclasses.replace(profile.safety, feedback_stale_timeout_s=5.0)
    profile = dataclasses.replace(profile, safety=safety)
    emulator = _start_emulator("udp_multicast", DEFAULT_MULTICAST_GROUP, 60, True)
    bridge = ArmBridge(profile, open_bus("udp_multicast", DEFAULT_MULTICAST_GROUP))
    bridge.configure()
    bridge.activate()
    link, drain = bridge.link, bridge.link.drain
    records: list[tuple[float, float, int]] = []

    def timed_drain() -> int:
        t0 = time.monotonic()
        n = drain()
        spent = time.monotonic() - t0
        joints = link.joints()
        records.append((spent, joints[1] if joints else float("inf"), n))
        return n

    link.drain = timed_drain  # type: ignore[method-assign]
    stop = threading.Event()
    worker = threading.Thread(target=busy, args=(load, stop), daemon=True)
    scheduling = use_fifo_scheduling(50)
    worker.start()
    try:
        bridge.run(SECONDS)
    finally:
        stop.set()
        worker.join()
        bridge.close()
        emulator.terminate()
    a = np.array(records)
    ms = [50, 99, 100]
    print(json.dumps({
        "load": load, "tick": scheduling, "ticks": len(a), "expected": int(SECONDS * 200),
        "drain_ms_p50_p99_max": [round(float(np.percentile(a[:, 0], q)) * 1e3, 2) for q in ms],
        "age_ms_p50_p99_max": [round(float(np.percentile(a[:, 1], q)) * 1e3, 2) for q in ms],
        "ticks_with_age_over_50ms": int((a[:, 1] > 0.05).sum()),
        "frames_per_drain_p50_max": [int(np.percentile(a[:, 2], 50)), int(a[:, 2].max())],
    }))  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "python")
