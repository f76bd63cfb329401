"""``cueflow eval``: success rates per method, setting and viewpoint, as a table shaped like the
paper's Table 2 (markdown and JSON) and a bar plot PNG; and the cue-swap, reactivity and
ablation tests. See docs/eval.md.

    cueflow eval --base CKPT [--base-l CKPT] [--adapter CKPT] [--vp CKPT] [--geometric] \\
        [--oracle-cue] [--expert] [--protocol paper|random --episodes N] \\
        [--viewpoints training mobile_base] [--test table|cue-swap|reactivity|image-swap|word-swap] \\
        [--strength constant phase] [--ablation LABEL=ADAPTER[:phase] ...] \\
        --workers 2 --out runs/eval/table2

Every method gets the same raw user instruction and the same scenes. The paper protocol runs
24 episodes per setting and viewpoint (6 prompts x 2 layouts x 2 tasks); the random one
``--episodes`` seeded draws. Results are appended per episode to ``OUT/episodes.jsonl``: a rerun
with the same ``--out`` skips what is done, and ``--workers`` processes give the same table.

Steering strength (Ours rows): ``--strength constant`` (default: 1.0 at every chunk, the rows
as before), ``phase`` (lowered as the gripper nears the cue's target on the patch grid, from the
joint state and the nominal camera calibration; rows "Ours [phase]"), or both to compare them.
An ablation row takes one as ``LABEL=ADAPTER:phase`` (``:constant`` or nothing: constant).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace
from pathlib import Path

from cueflow_rt.eval.episode import EvalTest
from cueflow_rt.eval.methods import ORACLE_TAG, MethodKind, MethodSpec
from cueflow_rt.eval.phase import STRENGTH_NAMES
from cueflow_rt.eval.protocol import build_plan
from cueflow_rt.eval.report import build_report, write_report
from cueflow_rt.eval.runner import RunSettings, run_plan
from cueflow_rt.noise_scale import (
    add_chunk_samples_argument,
    add_noise_seed_argument,
    chunk_samples_arg,
    noise_scale_arg,
)
from cueflow_rt.sim.scene import Setting, Viewpoint

ABLATION_EPISODES = 48


COMMAND_ROW = "Base [training command]"


def methods_from_args(args: argparse.Namespace) -> list[MethodSpec]:
    base = str(args.base) if args.base else None
    specs: list[MethodSpec] = []
    policy = MethodKind.POLICY.value
    if base is not None and not args.ablation:
        specs.append(MethodSpec("Base", policy, base))
    if base is not None and args.base_command:
        specs.append(MethodSpec(COMMAND_ROW, policy, base, command_prompt=True))
    for item in args.base_row:
        label, path = parse_base_row(item)
        specs.append(MethodSpec(f"Base [{label}]", policy, path))
    if args.base_l is not None:
        specs.append(MethodSpec("Base-L", policy, str(args.base_l)))
    if args.geometric:
        specs.append(MethodSpec("MOKA-like (geometric)", MethodKind.GEOMETRIC.value))
    if args.vp is not None:
        specs.append(MethodSpec("VP-VLA-style", MethodKind.VISUAL_PROMPT.value, str(args.vp)))
    if args.adapter is not None:
        if base is None:
            raise SystemExit("cueflow eval: --adapter needs --base (the frozen base)")
        adapter = str(args.adapter)
        for strength in dict.fromkeys(args.strength):  # in order, once each
            suffix = "" if strength == "constant" else f" [{strength}]"
            specs.append(MethodSpec(f"Ours{suffix}", policy, base, adapter, strength=strength))
            if args.oracle_cue:
                label = f"Ours {ORACLE_TAG}{suffix}"
                specs.append(
                    MethodSpec(label, policy, base, adapter, oracle_cue=True, strength=strength)
                )
    for item in args.ablation:
        label, path, strength = parse_ablation(item)
        if base is None:
            raise SystemExit("cueflow eval: --ablation needs --base (the frozen base)")
        specs.append(MethodSpec(f"Ours [{label}]", policy, base, path, strength=strength))
    if args.expert:
        specs.append(MethodSpec(f"expert {ORACLE_TAG}", MethodKind.EXPERT.value))
    if args.noise_scale != 1.0 or args.chunk_samples != 1 or args.flow_steps is not None:
        learned = (MethodKind.POLICY.value, MethodKind.VISUAL_PROMPT.value)
        sampling = {
            "noise_scale": args.noise_scale,
            "chunk_samples": args.chunk_samples,
            "flow_steps": args.flow_steps,
        }
        specs = [replace(s, **sampling) if s.kind in learned else s for s in specs]
    if args.ensemble:
        members = tuple(parse_member(item) for item in args.ensemble)
        steered = [s for s in specs if s.kind == policy and s.adapter is not None]
        if not steered:
            raise SystemExit("cueflow eval: --ensemble needs a steered row (--adapter, --ablation)")
        specs = [replace(s, members=members) if s in steered else s for s in specs]
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        # Records are keyed by label: two rows of one label would share (and skip) episodes.
        raise SystemExit(f"cueflow eval: rows of the same label: {labels}")
    return specs


def parse_base_row(item: str) -> tuple[str, str]:
    """``LABEL=CKPT`` -> (label, base checkpoint path)."""
    label, sep, path = item.partition("=")
    if not sep or not label or not path:
        raise SystemExit(f"cueflow eval: --base-row expects LABEL=CKPT, got {item!r}")
    return label, path


def parse_member(item: str) -> tuple[str, str]:
    """``BASE=ADAPTER`` -> (base checkpoint, adapter checkpoint) of an ensemble member."""
    base, sep, adapter = item.partition("=")
    if not sep or not base or not adapter:
        raise SystemExit(f"cueflow eval: --ensemble expects BASE=ADAPTER, got {item!r}")
    return base, adapter


def parse_ablation(item: str) -> tuple[str, str, str]:
    """``LABEL=ADAPTER[:STRENGTH]`` -> (label, adapter path, strength rule name). Only a known
    rule name after the last colon is one, so a path with a colon in it still works."""
    label, sep, path = item.partition("=")
    if not sep or not label or not path:
        raise SystemExit(f"cueflow eval: --ablation expects LABEL=ADAPTER, got {item!r}")
    head, colon, tail = path.rpartition(":")
    if colon and head and tail in STRENGTH_NAMES:
        return label, head, tail
    return label, path, "constant"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cueflow eval", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    m = p.add_argument_group("methods (rows)")
    m.add_argument(
        "--base",
        type=str,
        help="base checkpoint, or lerobot:DIR (a LeRobot policy): the Base row (and Ours' base)",
    )
    m.add_argument("--base-l", type=Path, help="a base fine-tuned on paraphrased prompts: Base-L")
    m.add_argument(
        "--base-row",
        action="append",
        default=[],
        metavar="LABEL=CKPT",
        help="another base checkpoint as a row 'Base [LABEL]' on the same episodes (repeat)",
    )
    m.add_argument(
        "--base-command",
        action="store_true",
        help=f"a row '{COMMAND_ROW}': --base given the standardized command the instruction "
        "parses to (the fine-tuning corpora's one sentence), not the raw instruction",
    )
    m.add_argument("--adapter", type=Path, help="adapter checkpoint: the Ours row")
    m.add_argument("--vp", type=Path, help="a base trained with --visual-prompt: the VP-VLA row")
    m.add_argument("--geometric", action="store_true", help="the MOKA-like geometric row")
    m.add_argument(
        "--oracle-cue", action="store_true", help="add 'Ours (oracle)': ground-truth cue"
    )
    m.add_argument("--expert", action="store_true", help="add the scripted expert (oracle)")
    m.add_argument(
        "--ablation",
        action="append",
        default=[],
        metavar="LABEL=ADAPTER[:phase]",
        help="an adapter to compare (repeat); rows 'Ours [LABEL]' on --base, random protocol,\n"
        f"--episodes per cell (default {ABLATION_EPISODES}); ':phase' steers it at phase strength",
    )
    m.add_argument(
        "--strength",
        nargs="+",
        default=["constant"],
        choices=STRENGTH_NAMES,
        help="steering strength of the Ours rows: constant (1.0, the default) and/or phase\n"
        "(lowered near the cue's target, from joint state + nominal camera): 'Ours [phase]'",
    )
    e = p.add_argument_group("episodes (columns)")
    e.add_argument("--protocol", choices=["paper", "random"], help="default: paper")
    e.add_argument("--episodes", type=int, help="random protocol: episodes per cell")
    e.add_argument("--settings", nargs="+", default=["I", "II", "III"], choices=["I", "II", "III"])
    e.add_argument(
        "--viewpoints",
        "--viewpoint",
        nargs="+",
        default=["training", "mobile_base"],
        choices=[v.value for v in Viewpoint],
    )
    e.add_argument(
        "--test",
        default="table",
        choices=["table", "cue-swap", "reactivity", "image-swap", "word-swap"],
        help="table: Table 2; cue-swap: the instruction names bag A, the cue marks bag B;\n"
        "reactivity: the target moves after grounding; image-swap: --base's chunk from one\n"
        "scene's joint state and another's camera views (--episodes pairs, setting I);\n"
        "word-swap: --base's chunk with the command naming one training bag or the other\n"
        "(--episodes scenes, setting I)",
    )
    e.add_argument("--first-seed", type=int, default=10_000, help="apart from training seeds")
    r = p.add_argument_group("running")
    r.add_argument("--execution-horizon", type=int, default=8)
    r.add_argument("--max-steps", type=int, default=400)
    r.add_argument(
        "--noise-scale",
        type=noise_scale_arg,
        default=1.0,
        help="std of the noise the learned policies' chunks start from (1: the training prior)",
    )
    add_chunk_samples_argument(r)
    r.add_argument(
        "--flow-steps",
        type=chunk_samples_arg,
        default=None,
        metavar="N",
        help="Euler steps per chunk of the learned policies (default: each base's own, 10)",
    )
    r.add_argument(
        "--ensemble",
        action="append",
        default=[],
        metavar="BASE=ADAPTER",
        help="average every steered row's chunks with this pair's, on the same observation and "
        "cue (repeat for more members; steer/ensemble.py)",
    )
    add_noise_seed_argument(r)
    r.add_argument("--workers", type=int, default=1, help="processes (same results as one)")
    r.add_argument("--threads", type=int, default=1, help="torch threads per process")
    r.add_argument("--out", type=Path, default=Path("runs/eval"))
    r.add_argument("--no-progress", action="store_true")
    return p


def _swap_test(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``--test image-swap`` (``--episodes`` pairs, 24 by default) or ``word-swap`` (scenes,
    40): probes of ``--base``'s chunk, each writing ``<name>.md`` and ``<name>.json``."""
    from cueflow_rt.eval.image_swap import image_swap_main
    from cueflow_rt.eval.word_swap import word_swap_main

    run, default = {"image-swap": (image_swap_main, 24), "word-swap": (word_swap_main, 40)}[
        args.test
    ]
    if args.base is None:
        p.error(f"--test {args.test} needs --base")
    text = run(
        args.base, args.episodes or default, args.first_seed, args.out,
        progress=not args.no_progress,
    )  # fmt: skip
    name = args.test.replace("-", "_")
    print(text)
    print(f"\nwrote {args.out}/{name}.md, {name}.json")
    return 0


def write_run_settings(
    out: Path, methods: list[MethodSpec], settings: RunSettings, args: argparse.Namespace
) -> None:
    """run.json beside the tables: every row's checkpoints and sampling (noise scale, draws
    and flow steps per chunk), the loop's settings and the scenes, so that a table says how it
    was made. A resumed run rewrites it with the settings it finished under."""
    scenes = {
        "protocol": args.protocol,
        "episodes": args.episodes,
        "settings": list(args.settings),
        "viewpoints": list(args.viewpoints),
        "first_seed": args.first_seed,
        "test": args.test,
    }
    data = {"methods": [asdict(m) for m in methods], "run": asdict(settings), "scenes": scenes}
    (out / "run.json").write_text(json.dumps(data, indent=2) + "\n")


def eval_main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    if args.test in ("image-swap", "word-swap"):
        return _swap_test(p, args)
    methods = methods_from_args(args)
    if not methods:
        p.error("nothing to evaluate: pass --base (and --adapter ...), --geometric or --expert")
    protocol = args.protocol or ("random" if args.ablation or args.episodes else "paper")
    episodes = args.episodes or ABLATION_EPISODES
    if protocol == "paper" and args.episodes is not None:
        p.error("--episodes is for --protocol random (the paper protocol has 24 per cell)")
    if args.ablation and episodes < ABLATION_EPISODES:
        print(f"note: ablation cells of {episodes} episodes (the protocol asks for >= 48)")
    test = EvalTest(args.test.replace("-", "_"))
    plan = build_plan(
        [Setting(s) for s in args.settings],
        [Viewpoint(v) for v in args.viewpoints],
        protocol=protocol,
        episodes=episodes,
        first_seed=args.first_seed,
        test=test,
    )
    settings = RunSettings(args.execution_horizon, args.max_steps, args.threads, args.noise_seed)
    records = run_plan(
        methods, plan, args.out, settings, workers=args.workers, progress=not args.no_progress
    )
    text = write_report(build_report(records, test), args.out)
    write_run_settings(args.out, methods, settings, args)
    print(text)
    print(
        f"\nwrote {args.out}/table.md, results.json, success.png, run.json "
        "(episodes.jsonl: per episode)"
    )
    return 0
