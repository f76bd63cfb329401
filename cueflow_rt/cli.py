"""The ``cueflow`` command. Subcommands import their modules lazily, so the robot side starts
without the workstation's dependencies."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable

# name -> (module, help). Each module exposes main(argv) -> int.
BENCHMARKS: dict[str, tuple[str, str]] = {
    "integrate": (
        "cueflow_rt.bench.integrate",
        "steered Euler step and loop: Rust vs numpy vs torch",
    ),
    "codec": ("cueflow_rt.bench.codec", "PiPER joint-command encoding: ours vs piper-sdk"),
    "queue": ("cueflow_rt.bench.queue", "action-chunk queue push and sample costs"),
    "tick": (
        "cueflow_rt.bench.tick",
        "the 200 Hz tick against the emulator, alone and beside torch",
    ),
    "policy": ("cueflow_rt.bench.policy", "10-step sampling latency, steered vs unsteered"),
    "grounding": ("cueflow_rt.bench.grounding", "offline System 2 accuracy on seeded scenes"),
    "e2e": (
        "cueflow_rt.bench.e2e",
        "server, bridge and emulator at 15 Hz: obs -> chunk, underruns, tick jitter; RTT, RTC",
    ),
    "latency-success": (
        "cueflow_rt.eval.latency",
        "delivery success in sim vs injected round trip, with and without RTC (--base CKPT)",
    ),
}

# name -> (module, function, help) for subcommands that own their argument parsing.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "smoke": (
        "cueflow_rt.smoke",
        "main",
        "drive the three Rust pieces from Python and print what they did",
    ),
    "ground": (
        "cueflow_rt.grounding.cli",
        "ground_main",
        "ground an instruction on an image; write the cue overlay",
    ),
    "emulate-arm": (
        "cueflow_rt.arm.emulator",
        "emulate_arm_main",
        "run the PiPER firmware emulator on a python-can bus",
    ),
    "snapshot": ("cueflow_rt.sim.snapshot", "snapshot_main", "render a seeded sim scene to PNG"),
    "gen-data": (
        "cueflow_rt.sim.corpora",
        "corpora_main",
        "generate the demonstration corpora (pretrain, finetune, counterfactual)",
    ),
    "export-lerobot": (
        "cueflow_rt.sim.lerobot_export",
        "export_lerobot_main",
        "write a demonstration corpus as a LeRobot v3.0 dataset (parquet, PNG cameras)",
    ),
    "eval": (
        "cueflow_rt.eval.cli",
        "eval_main",
        "success rates per method and setting (table, JSON, bar plot)",
    ),
    "serve": (
        "cueflow_rt.runtime.serve",
        "serve_main",
        "serve the steered policy over openpi's websocket protocol",
    ),
    "bridge": (
        "cueflow_rt.bridge.cli",
        "bridge_main",
        "run one task on an arm against a policy server (checks, cameras, 200 Hz tick)",
    ),
    "demo": (
        "cueflow_rt.demo.cli",
        "demo_main",
        "one delivery request on the embedded default: emulator, sim, server and bridge",
    ),
}

# Two-word commands: `cueflow train base`, `cueflow train adapter`.
GROUPS: dict[str, dict[str, tuple[str, str, str]]] = {
    "train": {
        "base": ("cueflow_rt.cli", "train_base_main", "pretrain or fine-tune the base"),
        "adapter": (
            "cueflow_rt.steer.train",
            "train_adapter_main",
            "train the cue adapter on a frozen base",
        ),
    },
}


def _load(module: str, function: str) -> Callable[[list[str]], int]:
    entry: Callable[[list[str]], int] = getattr(importlib.import_module(module), function)
    return entry


def train_base_main(argv: list[str]) -> int:
    """``cueflow train base``: the base trainer, with the baselines' objectives as its flags
    (``--visual-prompt``). Composed here, above both: the policy does not import the baselines."""
    # Inside the function, as every command's module is: they load torch.
    from cueflow_rt.baselines.visual_prompt import VisualPromptOption
    from cueflow_rt.policy.train import train_base_main as train

    return train(argv, [VisualPromptOption()])


def run_benchmarks(argv: list[str]) -> int:
    # No automatic -h here: `cueflow bench tick --help` must reach the benchmark's own parser.
    parser = argparse.ArgumentParser(
        prog="cueflow bench", description="Timing benchmarks.", add_help=False
    )
    parser.add_argument("name", nargs="?", choices=[*BENCHMARKS, "all"])
    args, rest = parser.parse_known_args(argv)
    if args.name is None and {"-h", "--help"} & set(rest):
        parser.print_help()
        print("\nbenchmarks:\n" + "\n".join(f"  {k:10} {v[1]}" for k, v in BENCHMARKS.items()))
        return 0
    names = list(BENCHMARKS) if args.name in (None, "all") else [args.name]
    status = 0
    for name in names:
        module, description = BENCHMARKS[name]
        print(f"\n## {name}: {description}\n", flush=True)
        status |= _load(module, "main")(rest)
    return status


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="cueflow", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("bench", help="timing benchmarks", add_help=False)
    for name, (_, _, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    for group, members in GROUPS.items():
        group_parser = sub.add_parser(group, help=f"{group}: {', '.join(members)}")
        group_sub = group_parser.add_subparsers(dest="member", required=True)
        for name, (_, _, help_text) in members.items():
            group_sub.add_parser(name, help=help_text, add_help=False)
    args, rest = parser.parse_known_args(argv)
    if args.command == "bench":
        return run_benchmarks(rest)
    if args.command in GROUPS:
        module, function, _ = GROUPS[args.command][args.member]
    else:
        module, function, _ = COMMANDS[args.command]
    return _load(module, function)(rest)


if __name__ == "__main__":
    raise SystemExit(main())
