"""``cueflow bench e2e``: the command line (``--render DIR`` re-renders a saved run)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from cueflow_rt.bench.e2e.options import MODES, BenchConfigError, Options
from cueflow_rt.bench.e2e.processes import NETNS_ENV, reexec_in_private_netns
from cueflow_rt.bench.e2e.report import write_outputs
from cueflow_rt.bench.e2e.results import E2EResult
from cueflow_rt.bench.e2e.runner import run

DESCRIPTION = "Benchmark: the whole loop, observation -> chunk -> 200 Hz tick -> CAN, at 15 Hz."


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="cueflow bench e2e", description=DESCRIPTION)
    parser.add_argument("--cycles", type=int, default=1000, help="action periods per configuration")
    parser.add_argument("--rtt-ms", type=float, nargs="+", default=[0.0, 40.0, 80.0])
    parser.add_argument("--modes", nargs="+", default=list(MODES), help=f"of {MODES}")
    parser.add_argument(
        "--execution-horizon", type=int, help="s of every mode (default: the server's, else H / 2)"
    )
    parser.add_argument("--base", type=Path)
    parser.add_argument("--adapter", type=Path)
    parser.add_argument("--tiny", action="store_true", help="a tiny untrained model (tests)")
    parser.add_argument(
        "--flow-steps", type=int, help="Euler steps per chunk (default: the base's)"
    )
    parser.add_argument(
        "--compile", action="store_true", help="the server compiles its action expert first"
    )
    parser.add_argument("--bus", choices=("udp_multicast", "virtual"), default="udp_multicast")
    parser.add_argument("--sched", choices=("fifo", "other"), default="fifo")
    parser.add_argument("--cpus", choices=("split", "shared"), default="split",
                        help="split: the server on the last CPU, the robot side on the others "
                             "(two machines in deployment); shared: the kernel places them")  # fmt: skip
    parser.add_argument("--component-reps", type=int, default=50)
    parser.add_argument("--component-budget-s", type=float, default=180.0)
    parser.add_argument("--out", type=Path, default=Path("runs/bench_e2e"))
    parser.add_argument(
        "--render", type=Path, metavar="DIR", help="re-render DIR's table and plots, run nothing"
    )
    args = parser.parse_args(argv)
    if args.render is not None:
        saved = json.loads((args.render / "results.json").read_text())
        raw = json.loads((args.render / "raw.json").read_text())
        print(write_outputs(E2EResult.from_json(saved, raw), args.render))
        return 0
    options = Options(
        cycles=args.cycles, rtt_ms=tuple(args.rtt_ms), modes=tuple(args.modes),
        execution_horizon=args.execution_horizon, base=args.base, adapter=args.adapter,
        tiny=args.tiny, flow_steps=args.flow_steps, compile_expert=args.compile, bus=args.bus, sched=args.sched, cpus=args.cpus, component_reps=args.component_reps,
        component_budget_s=args.component_budget_s,
    )  # fmt: skip
    try:
        options.check()
    except BenchConfigError as error:
        parser.error(str(error))
    if options.bus == "udp_multicast" and os.environ.get(NETNS_ENV) != "1":
        status = reexec_in_private_netns(argv)
        if status is None:
            print("cannot create a private network namespace (unshare -n) for the emulator's "
                  "udp_multicast bus; pass --bus virtual", file=sys.stderr)  # fmt: skip
            return 1
        return status
    results = run(options)
    print(write_outputs(results, args.out))
    print(
        f"written to {args.out}/ (results.json, table.md, latency_hist.png, tick_jitter_hist.png)"
    )
    return 0
