"""A run's results as the report renders them and ``results.json`` / ``raw.json`` save them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cueflow_rt.bench.e2e.measure import ConfigSummary
from cueflow_rt.bench.e2e.options import BenchResultError


@dataclass(frozen=True)
class RunInfo:
    """What the run learned about itself: scheduling, the server's chunk shape, the task's
    grounding, and the e-stops. None: not reached (the run ended first, or a saved run from a
    version of the benchmark that did not record it)."""

    scheduling: str | None = None  # the tick's policy, as set
    producer_scheduling: str | None = None  # the controller and inference threads'
    first_request_ms: float | None = None  # System 2 grounding + the first chunk, over the wire
    # The server's grounding reply, passed through as sent: its keys are the server's to choose.
    grounding: dict[str, object] | None = None
    horizon: int | None = None
    execution_horizon: int | None = None
    rtc_mode: str | None = None  # the server's declared real-time chunking method
    flow_steps: int | None = None  # the server's declared Euler steps per chunk
    compiled_expert: bool | None = None  # the server's action expert through torch.compile
    cpus: str | None = None  # "shared", or how the server and the robot side were split
    estops: tuple[str, ...] = ()
    aborted: str | None = None  # an e-stop the arm could not be recovered from
    # Keys a saved run has that this version does not record: kept so that a re-render writes
    # the saved file back unchanged.
    recorded_elsewhere: dict[str, object] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        """The ``info`` object: the keys that were recorded, none for what was not reached."""
        values: dict[str, object] = {k: getattr(self, k) for k in _INFO_KEYS}
        values["estops"] = list(self.estops) or None
        return {k: v for k, v in values.items() if v is not None} | self.recorded_elsewhere

    @classmethod
    def from_json(cls, saved: dict[str, Any]) -> RunInfo:
        """A saved ``info`` object (decoded JSON, hence untyped)."""
        known = {k: v for k, v in saved.items() if k in _INFO_KEYS}
        known["estops"] = tuple(known.get("estops", ()))
        other = {k: v for k, v in saved.items() if k not in _INFO_KEYS}
        return cls(**known, recorded_elsewhere=other)


# In field order, so that results.json lists them as the dataclass declares them.
_INFO_KEYS = tuple(k for k in RunInfo.__dataclass_fields__ if k != "recorded_elsewhere")


@dataclass(frozen=True)
class Machine:
    cpus: int | None
    load_before: tuple[float, ...]  # the 1, 5 and 15 minute load averages

    def to_json(self) -> dict[str, object]:
        return {"cpus": self.cpus, "load_before": list(self.load_before)}


@dataclass(frozen=True)
class RawSeries:
    """Per configuration (``mode@rtt``): every chunk's latency and every tick's jitter, for the
    histograms (``raw.json``)."""

    latency_ms: dict[str, list[float]]
    jitter_us: dict[str, list[float]]

    def to_json(self) -> dict[str, object]:
        return {"latency_ms": self.latency_ms, "jitter_us": self.jitter_us}


@dataclass(frozen=True)
class E2EResult:
    # The options as recorded (JSON values): a saved run re-renders with the options it ran
    # with, also where the benchmark's Options have changed since.
    options: dict[str, object]
    machine: Machine
    period_ms: float
    info: RunInfo
    configs: tuple[ConfigSummary, ...]
    components_us: dict[str, dict[str, float]]  # per component: n, p50, p99, max
    raw: RawSeries

    def to_json(self) -> dict[str, object]:
        """``results.json`` (the raw series go to ``raw.json``: :meth:`RawSeries.to_json`)."""
        return {
            "options": self.options,
            "machine": self.machine.to_json(),
            "period_ms": self.period_ms,
            "info": self.info.to_json(),
            "configs": [c.to_json() for c in self.configs],
            "components_us": self.components_us,
        }

    @classmethod
    def from_json(cls, saved: dict[str, Any], raw: dict[str, Any]) -> E2EResult:
        """A saved run: ``results.json`` and ``raw.json`` as decoded."""
        try:
            machine = saved["machine"]
            return cls(
                options=dict(saved["options"]),
                machine=Machine(machine["cpus"], tuple(machine["load_before"])),
                period_ms=float(saved["period_ms"]),
                info=RunInfo.from_json(saved["info"]),
                configs=tuple(ConfigSummary.from_json(c) for c in saved["configs"]),
                components_us=dict(saved["components_us"]),
                raw=RawSeries(dict(raw["latency_ms"]), dict(raw["jitter_us"])),
            )
        except (KeyError, TypeError, ValueError) as error:
            if isinstance(error, BenchResultError):
                raise
            raise BenchResultError(f"saved results are incomplete: {error!r}") from error
