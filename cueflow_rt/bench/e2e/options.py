"""The end-to-end benchmark's options and the constants every part of it shares."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from cueflow_rt._rust import CueflowError

PERIOD_S = 1.0 / 15.0
MODES = ("rtc", "guided", "trained", "async", "sync")
# Per client mode: the scheduler's mode and the real-time-chunking method its requests name
# (None: the server's declared rtc_mode).
SCHEDULER_MODES: dict[str, tuple[str, str | None]] = {
    "rtc": ("rtc", None),
    "guided": ("rtc", "guided"),
    "trained": ("rtc", "trained"),
    "async": ("async", None),
    "sync": ("sync", None),
}


class BenchConfigError(CueflowError, ValueError):
    """Options the benchmark cannot run with."""


class BenchResultError(CueflowError, ValueError):
    """A saved run's results that the report cannot read back."""


@dataclass(frozen=True)
class Options:
    cycles: int = 1000
    rtt_ms: tuple[float, ...] = (0.0, 40.0, 80.0)
    modes: tuple[str, ...] = MODES
    execution_horizon: int | None = None  # s; None: the server's, else H / 2
    base: Path | None = None
    adapter: Path | None = None
    tiny: bool = False  # a tiny untrained model (tests)
    flow_steps: int | None = None  # Euler steps per chunk; None: the base's
    compile_expert: bool = False  # the server compiles its action expert before serving
    bus: str = "udp_multicast"  # or "virtual"
    sched: str = "fifo"  # or "other"
    # "split": the policy server on the last CPU, the robot side (tick, producer, emulated arm)
    # on the others, as a workstation and a robot computer are two machines; "shared": anywhere.
    cpus: str = "split"
    component_reps: int = 50
    component_budget_s: float = 180.0  # the policy-side timings stop after this (>= 1 round)
    warmup_chunks: int = 10

    def check(self) -> None:
        if self.cycles < 1:
            raise BenchConfigError("--cycles must be at least 1")
        if not self.rtt_ms or any(not (math.isfinite(r) and 0 <= r <= 2000) for r in self.rtt_ms):
            raise BenchConfigError("round trips must be finite, in 0..2000 ms")
        bad = [m for m in self.modes if m not in MODES]
        if not self.modes or bad:
            raise BenchConfigError(f"modes must be among {MODES}, got {list(self.modes)}")
        if self.execution_horizon is not None and self.execution_horizon < 1:
            raise BenchConfigError("--execution-horizon must be at least 1")
        if self.flow_steps is not None and self.flow_steps < 1:
            raise BenchConfigError("--flow-steps must be at least 1")
        if self.bus not in ("udp_multicast", "virtual"):
            raise BenchConfigError("--bus is udp_multicast or virtual")
        if self.sched not in ("fifo", "other"):
            raise BenchConfigError("--sched is fifo or other")
        if self.cpus not in ("split", "shared"):
            raise BenchConfigError("--cpus is split or shared")
        if self.component_reps < 1:
            raise BenchConfigError("--component-reps must be at least 1")
        if not self.component_budget_s > 0:
            raise BenchConfigError("--component-budget-s must be > 0")
        if self.adapter is not None and self.base is None:
            raise BenchConfigError("--adapter needs --base")
