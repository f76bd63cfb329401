"""``cueflow eval``: success rates per method and setting, as a table shaped like the paper's
Table 2 (markdown and JSON) and a bar plot PNG.

    cueflow eval --base CKPT [--adapter CKPT] [--expert] --settings I II III \\
        --viewpoint training --episodes 24 --out runs/eval

Every method gets the same raw user instruction: the paper's prompt templates in turn, filled
with the scene's target. Seeds are ``first_seed .. first_seed + episodes - 1`` for every setting
and method, so the methods see the same scenes.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path

from cueflow_rt.eval.rollout import ChunkMethod, EpisodeResult, run_episode
from cueflow_rt.eval.stats import Rate, wilson


def scene_instruction(setting: object, scene: object, index: int) -> str:
    from cueflow_rt.grounding.templates import prompt_for

    bag = scene.target_bag  # type: ignore[attr-defined]
    value = str(bag.spec.tag_value) if bag.spec.tag_value is not None else bag.spec.descriptor.value
    return prompt_for(setting, value, index)  # type: ignore[arg-type]


def evaluate(
    methods: dict[str, Callable[[], ChunkMethod]],
    settings: list[str],
    viewpoint: str,
    episodes: int,
    first_seed: int,
    execution_horizon: int,
    max_steps: int,
    progress: bool = True,
) -> dict[str, dict[str, list[EpisodeResult]]]:
    from tqdm import tqdm

    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.config import load_arm_profile
    from cueflow_rt.sim.record import Recorder
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    recorder = Recorder(PiperKinematics.from_profile("piper"), load_arm_profile("piper"))
    cameras = CameraSetup.from_profiles()
    results: dict[str, dict[str, list[EpisodeResult]]] = {}
    total = len(methods) * len(settings) * episodes
    with tqdm(total=total, desc="eval", disable=not progress) as bar:
        for name, make in methods.items():
            method = make()
            results[name] = {}
            for setting_name in settings:
                setting = Setting(setting_name)
                runs = []
                for i in range(episodes):
                    scene = build_scene(setting, first_seed + i, Viewpoint(viewpoint), cameras)
                    instruction = scene_instruction(setting, scene, i)
                    horizon = 1 if name == "expert (oracle)" else execution_horizon
                    runs.append(
                        run_episode(
                            scene,
                            method,
                            recorder,
                            instruction,
                            execution_horizon=horizon,
                            max_steps=max_steps,
                        )
                    )
                    bar.update(1)
                results[name][setting_name] = runs
    return results


def rates(results: dict[str, dict[str, list[EpisodeResult]]]) -> dict[str, dict[str, Rate]]:
    return {
        method: {s: wilson(sum(r.success for r in runs), len(runs)) for s, runs in per.items()}
        for method, per in results.items()
    }


def markdown_table(table: dict[str, dict[str, Rate]], viewpoint: str) -> str:
    settings = list(next(iter(table.values())))
    lines = [
        f"| method ({viewpoint}) | " + " | ".join(f"setting {s}" for s in settings) + " |",
        "|---|" + "---:|" * len(settings),
    ]
    for method, per in table.items():
        lines.append(f"| {method} | " + " | ".join(str(per[s]) for s in settings) + " |")
    return "\n".join(lines)


def bar_plot(table: dict[str, dict[str, Rate]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    settings = list(next(iter(table.values())))
    width = 0.8 / len(table)
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for i, (method, per) in enumerate(table.items()):
        x = np.arange(len(settings)) + i * width
        values = [100 * per[s].value for s in settings]
        errors = [
            [100 * (per[s].value - per[s].low) for s in settings],
            [100 * (per[s].high - per[s].value) for s in settings],
        ]
        ax.bar(x, values, width, yerr=errors, capsize=3, label=method)
    ax.set_xticks(
        np.arange(len(settings)) + width * (len(table) - 1) / 2, [f"setting {s}" for s in settings]
    )
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def eval_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow eval", description=__doc__)
    parser.add_argument("--base", type=Path, help="base checkpoint: the Base row")
    parser.add_argument("--adapter", type=Path, help="adapter checkpoint: the Ours row")
    parser.add_argument("--expert", action="store_true", help="add the scripted expert (oracle)")
    parser.add_argument("--settings", nargs="+", default=["I", "II", "III"])
    parser.add_argument("--viewpoint", default="training")
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--first-seed", type=int, default=10_000)  # apart from training seeds
    parser.add_argument("--execution-horizon", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=400)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("runs/eval"))
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    methods = _methods(args)
    if not methods:
        parser.error("nothing to evaluate: pass --base (and --adapter) or --expert")
    results = evaluate(
        methods,
        args.settings,
        args.viewpoint,
        args.episodes,
        args.first_seed,
        args.execution_horizon,
        args.max_steps,
        progress=not args.no_progress,
    )
    table = rates(results)
    args.out.mkdir(parents=True, exist_ok=True)
    text = markdown_table(table, args.viewpoint)
    (args.out / "table.md").write_text(text + "\n")
    report = {
        method: {
            s: {
                "successes": r.successes,
                "trials": r.trials,
                "rate": r.value,
                "low": r.low,
                "high": r.high,
                "outcomes": [
                    e.outcome.value if e.outcome else f"refused: {e.refusal}"
                    for e in results[method][s]
                ],
                # null where the method never moved (a refusal): JSON has no infinity
                "closest_approach_m": [
                    None if math.isinf(e.closest_approach_m) else e.closest_approach_m
                    for e in results[method][s]
                ],
            }
            for s, r in per.items()
        }
        for method, per in table.items()
    }
    (args.out / "results.json").write_text(
        json.dumps({"viewpoint": args.viewpoint, "methods": report}, indent=2)
    )
    bar_plot(
        table, args.out / "success.png", f"success rate, {args.viewpoint} viewpoint, Wilson 95 %"
    )
    print(text)
    print(f"\nwrote {args.out}/table.md, results.json, success.png")
    return 0


def _methods(args: argparse.Namespace) -> dict[str, Callable[[], ChunkMethod]]:
    methods: dict[str, Callable[[], ChunkMethod]] = {}

    def policy(adapter: Path | None) -> Callable[[], ChunkMethod]:
        def make() -> ChunkMethod:
            import torch

            from cueflow_rt.eval.methods import PolicyMethod
            from cueflow_rt.grounding import OfflineBackend
            from cueflow_rt.steer.predictor import ChunkPredictor

            torch.set_num_threads(args.threads)
            predictor = ChunkPredictor.from_checkpoints(args.base, adapter)
            return PolicyMethod(predictor, OfflineBackend() if adapter else None)

        return make

    if args.base is not None:
        methods["Base"] = policy(None)
        if args.adapter is not None:
            methods["Ours"] = policy(args.adapter)
    if args.expert:

        def expert() -> ChunkMethod:
            from cueflow_rt.arm.kinematics import PiperKinematics
            from cueflow_rt.eval.methods import ExpertMethod
            from cueflow_rt.sim.expert import ScriptedExpert

            return ExpertMethod(ScriptedExpert(PiperKinematics.from_profile("piper")))

        methods["expert (oracle)"] = expert
    return methods
