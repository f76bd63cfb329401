"""Benchmark: the whole loop, observation -> chunk -> 200 Hz tick -> CAN, at the 15 Hz action rate.

``cueflow bench e2e [--cycles 1000] [--rtt-ms 0 40 80] [--modes rtc guided trained async sync]
--out DIR``

Three processes, as on a robot with an off-board workstation:

* the **policy server** (``cueflow_rt.bench.e2e_server``; the steered built-in policy with
  real-time chunking, torch on one thread) on loopback;
* the **emulated PiPER** (its own process on udp_multicast inside a private network namespace, as
  ``cueflow bench tick`` does; ``--bus virtual`` puts it in this process on python-can's virtual
  bus instead);
* this process as the **robot bridge**: the 200 Hz tick (queue.sample -> limits -> Ruckig ->
  codec -> bus send; SCHED_FIFO where permitted) on the main thread, and an asynchronous
  inference thread driving the bridge's own chunk scheduler
  (:class:`~cueflow_rt.runtime.scheduler.ChunkScheduler`): it stamps each observation, decides
  when to send it and what real-time chunking gets, sends it over the websocket with an injected
  network round trip (half before the send, half after the reply), and pushes the chunk into the
  bridge's ChunkQueue with its stamp.

Per injected round trip and client mode (``--cycles`` action periods each, 66.7 ms apart), with
``s`` the execution horizon (``--execution-horizon``, else the server's, else H / 2):

* ``rtc``: real-time chunking, as ``cueflow bridge --rtc``: the next observation ``s - d`` steps
  after an accepted chunk's (``d`` the queue's recent delay); each carries the leftover padded to
  the horizon, its real steps, ``d`` and the steps the plan's chunk has run (the scheduler's
  rules); the server inpaints the chunk onto it. When nothing is planned (the first chunk, or
  after the plan ran out) the request is a plain one. The server honours it its declared way
  (``rtc_mode``).
* ``guided`` / ``trained``: as ``rtc``, each request naming the method (``rtc/method``):
  inference-time guidance onto the leftover, or the leftover as the clean prefix of a base
  trained with committed prefixes (no guidance; only where the server offers it, else the run
  is refused before it starts).
* ``async``: the same loop without the leftover: each chunk replaces the plan, its stale first
  steps dropped by the queue (naive asynchronous chunking; ``cueflow bridge`` without ``--rtc``).
* ``sync``: synchronous chunking (openpi's ActionChunkBroker, ``cueflow eval``): the first ``s``
  steps of a chunk are executed, then the next observation is taken. The clock does not stop
  while it is computed: what arrives late is an underrun.

Reported: obs -> chunk latency p50/p99/max (capture to push, the injected round trip included),
the server's own inference time, deadline misses (a chunk later than one action period), queue
underruns (steps that passed with nothing planned, after the first chunk), the 200 Hz tick's
period jitter and work, the joint jerk of the executed 15 Hz plan across chunk boundaries
(:mod:`~cueflow_rt.bench.e2e.jerk`; beside sync's at the same round trip), and a breakdown by
component. The arm-side components (queue, limits,
Ruckig, codec, bus send) are timed inside the live ticks of this run; the policy-side ones
(System 2 grounding, prefix encoding, sampling unsteered / steered / steered with RTC, the Rust
integrator alone) on the same models in this process after the loop, one torch thread.

Targets (docs/design.md, "Timing budgets"; reported, not asserted): obs -> chunk p99 < 66 ms
and no deadline miss at 0 ms; no underrun at 40 and 80 ms with RTC; tick jitter p99 < 1 ms.

With ``--base``/``--adapter`` it serves those checkpoints; otherwise randomly initialized models
of the default size (timing does not depend on the weights) whose actions stay near the rest pose.
"""

from __future__ import annotations

from cueflow_rt.bench.e2e.cli import main
from cueflow_rt.bench.e2e.components import policy_components
from cueflow_rt.bench.e2e.measure import (
    ChunkRecord,
    ConfigSummary,
    Segment,
    Series,
    percentiles,
    queue_counts,
    summarize,
    underrun_gaps,
)
from cueflow_rt.bench.e2e.options import (
    MODES,
    PERIOD_S,
    BenchConfigError,
    BenchResultError,
    Options,
)
from cueflow_rt.bench.e2e.probes import ArmProbes
from cueflow_rt.bench.e2e.producer import InferenceLoop
from cueflow_rt.bench.e2e.report import markdown, targets, write_outputs
from cueflow_rt.bench.e2e.results import E2EResult, Machine, RawSeries, RunInfo
from cueflow_rt.bench.e2e.runner import run

__all__ = [
    "MODES",
    "PERIOD_S",
    "ArmProbes",
    "BenchConfigError",
    "BenchResultError",
    "ChunkRecord",
    "ConfigSummary",
    "E2EResult",
    "InferenceLoop",
    "Machine",
    "Options",
    "RawSeries",
    "RunInfo",
    "Segment",
    "Series",
    "main",
    "markdown",
    "percentiles",
    "policy_components",
    "queue_counts",
    "run",
    "summarize",
    "targets",
    "underrun_gaps",
    "write_outputs",
]
