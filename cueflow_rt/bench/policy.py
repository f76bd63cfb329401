"""Benchmark: the built-in policy's chunk latency on one CPU thread, steered vs unsteered, and
the Rust vs torch integrator inside the real sampling loop.

``cueflow bench policy`` (or ``python -m cueflow_rt.bench.policy``). Untrained weights (the cost
does not depend on their values) with a non-zero adapter head, so steering does real work. All
variants run interleaved, one chunk each per round in a rotating order, so drift in the machine's
load hits them alike. A chunk is ``encode_prefix`` + N flow steps, steered chunks with the same
cue every chunk (an episode grounded once, so the sampler reuses its cue context) except in the
"new cue each chunk" row, which pays the adapter's ``prepare`` every time; the ``loop`` rows
time the N steps alone, with the prefix and cue context prepared beforehand.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cueflow_rt.noise_scale import chunk_samples_arg


@dataclass(frozen=True)
class Percentiles:
    min_ms: float
    p50_ms: float
    p99_ms: float
    mean_ms: float


@dataclass(frozen=True)
class BenchConfig:
    horizon: int
    action_dim: int
    num_steps: int
    rounds: int
    threads: int
    cpus: int | None
    # Other processes on the machine show up in the p99; the 1-minute load says how many.
    load_average_1min_before: float
    load_average_1min_after: float


@dataclass(frozen=True)
class ParameterCounts:
    base: int
    expert: int
    adapter: int
    adapter_deployed: int  # what runs at deployment


@dataclass(frozen=True)
class Ratios:
    """Chunk latency of one variant over another (p50 unless named otherwise)."""

    steered_over_unsteered_rust_p50: float
    steered_over_unsteered_rust_mean: float
    # The best chunk of each: the least disturbed by other processes on a shared machine.
    steered_over_unsteered_rust_min: float
    new_cue_each_chunk_over_unsteered_rust_p50: float
    per_position_over_unsteered_rust_p50: float
    steered_over_unsteered_loop_p50: float
    torch_over_rust_steered_p50: float
    torch_over_rust_unsteered_p50: float
    # With --compile: the action expert through torch.compile against the eager one.
    compiled_over_eager_steered_p50: float | None = None
    compiled_over_eager_unsteered_p50: float | None = None
    # With --chunk-samples K ...: a steered chunk averaging K draws against one draw.
    draws_over_one_steered_p50: dict[int, float] | None = None


@dataclass(frozen=True)
class PolicyBenchResult:
    config: BenchConfig
    parameters: ParameterCounts
    latency: dict[str, Percentiles]  # per variant, in the order they run
    ratios: Ratios

    def to_json(self) -> dict[str, object]:
        """The ``--json`` figures."""
        return {
            "config": asdict(self.config),
            "parameters": asdict(self.parameters),
            "latency": {name: asdict(p) for name, p in self.latency.items()},
            "ratios": asdict(self.ratios),
        }


def _percentiles(samples_ms: list[float]) -> Percentiles:
    a = np.asarray(samples_ms)
    return Percentiles(
        min_ms=float(a.min()),
        p50_ms=float(np.percentile(a, 50)),
        p99_ms=float(np.percentile(a, 99)),
        mean_ms=float(a.mean()),
    )


def run(
    rounds: int = 300,
    warmup: int = 20,
    num_steps: int = 10,
    seed: int = 0,
    compiled: bool = False,
    chunk_samples: tuple[int, ...] = (),
) -> PolicyBenchResult:
    # torch loads when the benchmark runs, not when `cueflow bench` lists or helps.
    import torch

    from cueflow_rt.policy import BaseConfig, CueflowVLA, WordTokenizer, collate_samples
    from cueflow_rt.policy.model import count_parameters
    from cueflow_rt.policy.sampling import flow_times, integrate_torch
    from cueflow_rt.policy.synthetic import SyntheticFlowDataset
    from cueflow_rt.steer import AdapterConfig, CueAdapter, SteeredSampler

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    load_before = os.getloadavg()
    cfg = BaseConfig()
    base = CueflowVLA(cfg).eval()
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, cfg.cue_grid)).eval()
    per_position = CueAdapter(
        AdapterConfig.for_policy(base.spec, cfg.cue_grid, "per_position")
    ).eval()
    with torch.no_grad():
        adapter.film.out.weight.normal_(0.0, 0.05)
        per_position.film.out.weight.normal_(0.0, 0.05)
    sample = SyntheticFlowDataset(cfg, episodes=1, frames_per_episode=1)[0]
    batch = collate_samples([sample])
    obs = batch.observation(WordTokenizer(cfg.vocab, cfg.max_tokens))
    cue = batch.cue
    noise = torch.randn(1, cfg.horizon, cfg.action_dim)

    unsteered = SteeredSampler(base, None, "rust")
    steered_rust = SteeredSampler(base, adapter, "rust")
    steered_torch = SteeredSampler(base, adapter, "torch")
    unsteered_torch = SteeredSampler(base, None, "torch")
    steered_per_position = SteeredSampler(base, per_position, "rust")
    steered_new_cue = SteeredSampler(base, adapter, "rust")
    cues = [cue, cue.flip(1)]  # alternated: a new cue context every chunk (the worst case)
    calls = [0]

    def new_cue_chunk() -> object:
        calls[0] += 1
        return steered_new_cue.sample(obs, cues[calls[0] % 2], noise, num_steps)

    with torch.no_grad():
        prefix = base.encode_prefix(obs)
        context = adapter.prepare(cue, flow_times(num_steps))

    def loop_only(modulate: bool) -> Callable[[], object]:
        def field(
            x: torch.Tensor, tau: float
        ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
            v, feature = base.step(prefix, x, torch.full((1,), tau))
            if not modulate:
                return v, None, None
            g, b = adapter.modulation(context, feature, tau)
            return v, g, b

        def go() -> object:
            with torch.no_grad():
                return integrate_torch(noise, num_steps, field)

        return go

    variants: dict[str, Callable[[], object]] = {
        "chunk unsteered (rust)": lambda: unsteered.sample(obs, None, noise, num_steps),
        "chunk steered (rust)": lambda: steered_rust.sample(obs, cue, noise, num_steps),
        "chunk steered per-position (rust)": lambda: steered_per_position.sample(
            obs, cue, noise, num_steps
        ),
        "chunk steered, new cue each chunk (rust)": new_cue_chunk,
        "chunk unsteered (torch)": lambda: unsteered_torch.sample(obs, None, noise, num_steps),
        "chunk steered (torch)": lambda: steered_torch.sample(obs, cue, noise, num_steps),
        "loop unsteered (torch, prefix cached)": loop_only(False),
        "loop steered (torch, prefix+cue cached)": loop_only(True),
    }
    if compiled:
        variants |= _compiled_variants(base, adapter, obs, cue, noise, num_steps, chunk_samples)
    for k in chunk_samples:
        variants[_draws_name(k)] = _draws_variant(steered_rust, obs, cue, num_steps, k)
    names = list(variants)
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(warmup + rounds):
        for i in range(len(names)):
            name = names[(r + i) % len(names)]
            t0 = time.perf_counter_ns()
            variants[name]()
            dt = (time.perf_counter_ns() - t0) / 1e6
            if r >= warmup:
                times[name].append(dt)
    stats = {n: _percentiles(t) for n, t in times.items()}
    load_after = os.getloadavg()

    def ratio(a: str, b: str, best: bool = False) -> float:
        if best:
            return stats[a].min_ms / stats[b].min_ms
        return stats[a].p50_ms / stats[b].p50_ms

    def compiled_ratio(kind: str) -> float | None:
        name = f"chunk {kind}, compiled expert (rust)"
        return ratio(name, f"chunk {kind} (rust)") if name in stats else None

    steered_chunk = np.asarray(times["chunk steered (rust)"])
    plain_chunk = np.asarray(times["chunk unsteered (rust)"])
    return PolicyBenchResult(
        config=BenchConfig(
            horizon=cfg.horizon,
            action_dim=cfg.action_dim,
            num_steps=num_steps,
            rounds=rounds,
            threads=torch.get_num_threads(),
            cpus=os.cpu_count(),
            load_average_1min_before=load_before[0],
            load_average_1min_after=load_after[0],
        ),
        parameters=ParameterCounts(
            base=count_parameters(base),
            expert=count_parameters(base.expert_parameters()),
            adapter=count_parameters(adapter),
            adapter_deployed=adapter.deployment_parameters(),
        ),
        latency=stats,
        ratios=Ratios(
            steered_over_unsteered_rust_p50=ratio("chunk steered (rust)", "chunk unsteered (rust)"),
            steered_over_unsteered_rust_mean=float(steered_chunk.mean() / plain_chunk.mean()),
            steered_over_unsteered_rust_min=ratio(
                "chunk steered (rust)", "chunk unsteered (rust)", best=True
            ),
            new_cue_each_chunk_over_unsteered_rust_p50=ratio(
                "chunk steered, new cue each chunk (rust)", "chunk unsteered (rust)"
            ),
            per_position_over_unsteered_rust_p50=ratio(
                "chunk steered per-position (rust)", "chunk unsteered (rust)"
            ),
            steered_over_unsteered_loop_p50=ratio(
                "loop steered (torch, prefix+cue cached)", "loop unsteered (torch, prefix cached)"
            ),
            torch_over_rust_steered_p50=ratio("chunk steered (torch)", "chunk steered (rust)"),
            torch_over_rust_unsteered_p50=ratio(
                "chunk unsteered (torch)", "chunk unsteered (rust)"
            ),
            compiled_over_eager_steered_p50=compiled_ratio("steered"),
            compiled_over_eager_unsteered_p50=compiled_ratio("unsteered"),
            draws_over_one_steered_p50={
                k: ratio(_draws_name(k), "chunk steered (rust)") for k in chunk_samples
            }
            or None,
        ),
    )


def _compiled_variants(
    base: Any,
    adapter: Any,
    obs: Any,
    cue: Any,
    noise: Any,
    num_steps: int,
    chunk_samples: tuple[int, ...] = (),
) -> dict[str, Callable[[], object]]:
    """The plain and steered chunk on a copy of the base whose action expert is compiled
    (``policy.compiled``), its graphs made before timing starts."""
    import copy

    import torch._dynamo

    from cueflow_rt.policy.compiled import compile_expert, warm_up_expert
    from cueflow_rt.steer import SteeredSampler

    # Three graphs per batch size (plain, per-position, gradient): raise dynamo's limit so that
    # no timed variant falls back to the eager expert.
    limit = torch._dynamo.config.recompile_limit
    torch._dynamo.config.recompile_limit = max(limit, 3 * (1 + len(chunk_samples)))
    twin = copy.deepcopy(base)
    compile_expert(twin)
    prefix = twin.encode_prefix(obs)
    warm_up_expert(twin, prefix)
    plain = SteeredSampler(twin, None, "rust")
    steered = SteeredSampler(twin, adapter, "rust")
    draws: dict[str, Callable[[], object]] = {}
    for k in chunk_samples:
        warm_up_expert(twin, prefix.broadcast(k), batch=k)
        draws[_draws_name(k, compiled=True)] = _draws_variant(steered, obs, cue, num_steps, k)
    return {
        "chunk unsteered, compiled expert (rust)": lambda: plain.sample(
            obs, None, noise, num_steps
        ),
        "chunk steered, compiled expert (rust)": lambda: steered.sample(obs, cue, noise, num_steps),
    } | draws


def _draws_name(k: int, compiled: bool = False) -> str:
    expert = ", compiled expert" if compiled else ""
    return f"chunk steered, {k} draws averaged{expert} (rust)"


def _draws_variant(
    sampler: Any, obs: Any, cue: Any, num_steps: int, k: int
) -> Callable[[], object]:
    """A steered chunk as ``ChunkPredictor(samples=k)`` samples it: the prefix encoded once and
    shared by k noise draws, integrated as one batch, then their mean."""
    import torch

    spec = sampler.policy.spec
    noise = torch.randn(k, spec.horizon, spec.action_dim)
    return lambda: sampler.sample(obs, cue, noise, num_steps).mean(dim=0)


def format_report(result: PolicyBenchResult) -> str:
    config, params = result.config, result.parameters
    lines = [
        f"{config.rounds} chunks per variant, {config.num_steps} flow steps, "
        f"{config.threads} torch thread; load average {config.load_average_1min_before:.2f} "
        f"before, {config.load_average_1min_after:.2f} after, on {config.cpus} CPUs",
        "",
        "| variant | min ms | p50 ms | p99 ms | mean ms |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, s in result.latency.items():
        lines.append(
            f"| {name} | {s.min_ms:.2f} | {s.p50_ms:.2f} | {s.p99_ms:.2f} | {s.mean_ms:.2f} |"
        )
    lines.append("")
    for k, v in asdict(result.ratios).items():
        if isinstance(v, dict):
            lines += [f"- {k}[{draws}]: {r:.3f}" for draws, r in v.items()]
        elif v is not None:
            lines.append(f"- {k}: {v:.3f}")
    lines.append(
        f"- parameters: base {params.base:,}, expert {params.expert:,}, adapter "
        f"{params.adapter:,} ({100 * params.adapter / params.base:.1f} % of the base; "
        f"{params.adapter_deployed:,} run at deployment)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow bench policy", description=__doc__)
    parser.add_argument("--rounds", type=int, default=300, help="timed chunks per variant")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--steps", type=int, default=10, help="flow steps per chunk")
    parser.add_argument(
        "--compile", action="store_true", help="also time chunks with a compiled action expert"
    )
    parser.add_argument(
        "--chunk-samples", type=chunk_samples_arg, nargs="*", default=[], metavar="K",
        help="also time steered chunks that average K noise draws (ChunkPredictor(samples=K))",
    )  # fmt: skip
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args(argv)
    result = run(
        args.rounds,
        args.warmup,
        args.steps,
        compiled=args.compile,
        chunk_samples=tuple(args.chunk_samples),
    )
    print(format_report(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result.to_json(), f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
