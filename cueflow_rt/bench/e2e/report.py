"""The benchmark's table, targets, saved results and histograms."""

from __future__ import annotations

import json
import math
from pathlib import Path

from cueflow_rt.bench.e2e.measure import ConfigSummary
from cueflow_rt.bench.e2e.options import PERIOD_S
from cueflow_rt.bench.e2e.results import E2EResult


def _f(x: float, digits: int = 1) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


def _compiled(compiled: bool | None) -> str:
    return {True: " (compiled expert)", False: " (eager expert)", None: ""}[compiled]


def markdown(results: E2EResult) -> str:
    o, info = results.options, results.info
    lines = [
        f"End-to-end at 15 Hz: {o['cycles']} action periods per configuration, "
        f"{results.machine.cpus} CPUs (load before {results.machine.load_before[0]:.1f}), "
        f"bus {o['bus']}, tick under {_known(info.scheduling)}, producer threads "
        f"under {_known(info.producer_scheduling)}, H = {_known(info.horizon)}, "
        f"{_known(info.flow_steps)} flow steps{_compiled(info.compiled_expert)}, "
        f"CPUs {_known(info.cpus)}.",
        "",
        "| RTT ms | mode | chunks (RTC, expired) | obs→chunk p50 / p99 / max ms | server infer p50 / p99 ms "
        "| deadline misses | delay steps p50 / max | underruns (+ idle) | stale dropped | hold ticks "
        "| tick jitter p50 / p99 / max µs | tick work p50 / p99 µs | e-stops "
        "| boundary jerk p50 / max rad/s³ (max ÷ sync's) | interior jerk max rad/s³ |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    sync_jerk = {r.rtt_ms: r.boundary_jerk["max"] for r in results.configs
                 if r.mode == "sync" and r.boundary_jerk is not None}  # fmt: skip
    for r in results.configs:
        lat, inf, dl = r.latency_ms, r.server_infer_ms, r.delay_steps
        jit, work = r.tick_jitter_us, r.tick_work_us
        lines.append(
            f"| {r.rtt_ms:g} | {r.mode} | {r.chunks} ({r.chunks_rtc}, "
            f"{r.chunks - r.chunks_accepted}) | "
            f"{_f(lat['p50'])} / {_f(lat['p99'])} / {_f(lat['max'])} | "
            f"{_f(inf['p50'])} / {_f(inf['p99'])} | {r.deadline_misses} / {r.chunks} | "
            f"{_f(dl['p50'], 0)} / {_f(dl['max'], 0)} | {r.underruns} "
            f"(+{r.queue.get('idle_steps', 0)}) | "
            f"{r.queue.get('stale_steps_dropped', 0)} | {r.hold_ticks} | "
            f"{_f(jit['p50'], 0)} / {_f(jit['p99'], 0)} / {_f(jit['max'], 0)} | "
            f"{_f(work['p50'], 0)} / {_f(work['p99'], 0)} | {len(r.estops)} | "
            f"{_jerk(r, sync_jerk.get(r.rtt_ms, math.nan))} |"
        )
    lines += [
        "",
        "Underruns: steps that passed with nothing planned; (+ idle): steps held after the "
        "queue was reset (an e-stop's recovery) until a chunk was accepted again, which are "
        "late steps too. Expired: chunks whose every action was for a step already run. "
        "Jerk: the third difference of the executed 15 Hz plan (rebuilt from the accepted "
        "chunks, holds included) over the period cubed, joints 1-6; at a boundary, across the "
        "first step a new chunk owns; interior: every other window.",
    ]
    first = info.first_request_ms
    if first is not None:
        lines += ["", f"First request of the task (System 2 grounding + first chunk, over the "
                      f"wire): {first:.1f} ms."]  # fmt: skip
    lines += ["", "| component | n | p50 µs | p99 µs | max µs |", "|---|---:|---:|---:|---:|"]
    for name, p in results.components_us.items():
        lines.append(f"| {name} | {p['n']} | {_f(p['p50'])} | {_f(p['p99'])} | {_f(p['max'])} |")
    lines += ["", "Targets (reported, not asserted):"]
    lines += [f"- {t}" for t in targets(results)]
    return "\n".join(lines) + "\n"


def _known(value: object) -> str:
    return "?" if value is None else str(value)


def _jerk(r: ConfigSummary, sync_max: float) -> str:
    jerk = r.boundary_jerk
    if jerk is None:  # a run saved before jerk was measured
        return "- | -"
    ratio = jerk["max"] / sync_max if sync_max > 0 else math.nan
    interior = math.nan if r.interior_jerk_max is None else r.interior_jerk_max
    return f"{_f(jerk['p50'], 0)} / {_f(jerk['max'], 0)} ({_f(ratio, 2)}) | {_f(interior, 0)}"


def targets(results: E2EResult) -> list[str]:
    out = []
    by = {(r.rtt_ms, r.mode): r for r in results.configs}
    for mode in ("rtc", "guided", "trained", "async"):
        r = by.get((0.0, mode))
        if r is not None:
            ok = r.latency_ms["p99"] < 66.0 and r.deadline_misses == 0
            out.append(
                f"0 ms, {mode}: obs→chunk p99 {_f(r.latency_ms['p99'])} ms (< 66), "
                f"{r.deadline_misses} deadline misses (0): {'met' if ok else 'NOT met'}"
            )
    for rtt, mode in ((rtt, mode) for rtt in (40.0, 80.0) for mode in ("rtc", "guided", "trained")):
        r = by.get((rtt, mode))
        if r is not None:
            late = r.underruns + r.queue.get("idle_steps", 0)
            ok = late == 0
            out.append(
                f"{rtt:g} ms, {mode}: {late} steps with nothing planned (underruns + idle) (0): "
                f"{'met' if ok else 'NOT met'}"
            )
    if results.configs:
        worst = max(r.tick_jitter_us["p99"] for r in results.configs)
        out.append(
            f"tick jitter p99, worst configuration: {_f(worst, 0)} µs (< 1000): "
            f"{'met' if worst < 1000 else 'NOT met'}"
        )
    return out


def write_outputs(results: E2EResult, out: Path) -> str:
    """results.json, table.md, latency_hist.png, tick_jitter_hist.png; returns the table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    raw = results.raw.to_json()
    (out / "results.json").write_text(json.dumps(results.to_json(), indent=2, default=float) + "\n")
    (out / "raw.json").write_text(json.dumps(raw) + "\n")
    table = markdown(results)
    (out / "table.md").write_text(table)
    rtts = sorted({r.rtt_ms for r in results.configs})
    series = {"latency_ms": results.raw.latency_ms, "jitter_us": results.raw.jitter_us}
    for key, name, unit, fname in (
        ("latency_ms", "observation → chunk", "ms", "latency_hist.png"),
        ("jitter_us", "200 Hz tick period jitter", "µs", "tick_jitter_hist.png"),
    ):
        fig, axes = plt.subplots(1, max(1, len(rtts)), figsize=(5 * max(1, len(rtts)), 3.6),
                                 squeeze=False)  # fmt: skip
        for ax, rtt in zip(axes[0], rtts, strict=False):
            for r in results.configs:
                if r.rtt_ms != rtt:
                    continue
                values = series[key].get(f"{r.mode}@{rtt:g}", [])
                if values:
                    ax.hist(values, bins=50, histtype="step", label=r.mode, log=True)
            if key == "latency_ms":
                ax.axvline(PERIOD_S * 1e3, color="k", ls="--", lw=0.8, label="one period")
            ax.set_title(f"{name}, RTT {rtt:g} ms")
            ax.set_xlabel(unit)
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
    return table
