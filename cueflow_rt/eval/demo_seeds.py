"""The demo's request on chosen scene seeds, in the fast simulation, with several noise draws.

``cueflow demo`` runs one real-time episode per seed: whether it delivers depends on the scene
and on the chunks' noise, so ten demo runs say little about a pair. This runs the demo's
instruction on the same scenes through the evaluation's closed loop (synchronous chunking, no
clock), each scene with ``--draws`` noise seeds: the first is the demo's own (the scene seed),
the others fixed. The episode limit defaults to the demo's 60 s (900 steps at 15 Hz), not the
evaluation protocol's 400 steps. It prints each seed's deliveries and the expected number of
seeds a single demo run per seed delivers (the sum over seeds of each seed's delivery rate).

    python -m cueflow_rt.eval.demo_seeds --base CKPT --adapter CKPT [--noise-scale 0.75] \\
        [--seeds 5402,6434,...] [--draws 5] [--max-steps 900] [instruction]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from cueflow_rt.demo.world import instructed_bag, setting_for
from cueflow_rt.eval.episode import EpisodeSpec
from cueflow_rt.eval.methods import MethodKind, MethodSpec
from cueflow_rt.eval.runner import RunSettings, run_one
from cueflow_rt.eval.stats import wilson
from cueflow_rt.noise_scale import add_chunk_samples_argument, noise_scale_arg
from cueflow_rt.sim.scene import Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene

# The README's ten seeds: numpy.random.default_rng(20261223).integers(0, 10000, 10).
README_SEEDS = (5402, 6434, 7846, 8178, 8303, 8492, 8568, 9058, 9397, 9709)
DEMO_INSTRUCTION = "Give me the bag with order number 2"
DEMO_STEPS = 900  # the demo's 60 s episode limit at 15 Hz
OTHER_DRAWS_FROM = 1000  # noise seeds of the draws after the demo's own


@dataclass(frozen=True)
class SeedResult:
    seed: int
    target: str | None  # None: no bag of the scene is the one asked for (System 2 refuses)
    delivered: tuple[bool, ...]

    @property
    def rate(self) -> float:
        return sum(self.delivered) / len(self.delivered) if self.delivered else 0.0


def noise_seeds(scene_seed: int, draws: int) -> list[int]:
    return [scene_seed, *(OTHER_DRAWS_FROM + k for k in range(1, draws))]


def run_seeds(
    spec: MethodSpec, instruction: str, seeds: list[int], draws: int, max_steps: int
) -> list[SeedResult]:
    setting = setting_for(instruction)
    results = []
    for index, seed in enumerate(seeds):
        scene = build_scene(setting, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())
        target = instructed_bag(scene, instruction)
        if target is None:
            results.append(SeedResult(seed, None, ()))
            continue
        episode = EpisodeSpec(setting.value, Viewpoint.TRAINING.value, seed, instruction, target,
                              index)  # fmt: skip
        delivered = []
        for noise_seed in noise_seeds(seed, draws):
            settings = RunSettings(max_steps=max_steps, noise_seed=noise_seed)
            record = run_one(spec, episode, settings)
            delivered.append(record.success)
        results.append(SeedResult(seed, target, tuple(delivered)))
    return results


def report(results: list[SeedResult], draws: int) -> dict[str, object]:
    asked = [r for r in results if r.target is not None]
    runs = [d for r in asked for d in r.delivered]
    pooled = wilson(sum(runs), len(runs))
    return {
        "draws": draws,
        "seeds": [
            {"seed": r.seed, "target": r.target, "delivered": list(r.delivered)} for r in results
        ],
        "refused": [r.seed for r in results if r.target is None],
        "expected_deliveries": sum(r.rate for r in asked),
        "seeds_asked": len(asked),
        "episodes": {
            "delivered": pooled.successes,
            "runs": pooled.trials,
            "wilson_low": pooled.low,
            "wilson_high": pooled.high,
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cueflow_rt.eval.demo_seeds",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("instruction", nargs="?", default=DEMO_INSTRUCTION)
    parser.add_argument("--base", required=True)
    parser.add_argument("--adapter", required=True)
    parser.add_argument("--noise-scale", type=noise_scale_arg, default=1.0)
    add_chunk_samples_argument(parser)
    parser.add_argument("--seeds", default=",".join(map(str, README_SEEDS)))
    parser.add_argument("--draws", type=int, default=5, help="noise seeds per scene")
    parser.add_argument("--max-steps", type=int, default=DEMO_STEPS)
    parser.add_argument("--out", type=Path, help="write the report as JSON here")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds is a comma-separated list of integers, got {args.seeds!r}")
    if not seeds or args.draws < 1 or args.max_steps < 1:
        parser.error("give at least one seed, --draws >= 1 and --max-steps >= 1")
    for name in (args.base, args.adapter):
        if not Path(name).is_dir():
            print(f"demo_seeds: no checkpoint at {name}", file=sys.stderr)
            return 2
    import torch

    torch.set_num_threads(1)
    spec = MethodSpec("Ours", MethodKind.POLICY.value, args.base, args.adapter,
                      noise_scale=args.noise_scale, chunk_samples=args.chunk_samples)  # fmt: skip
    results = run_seeds(spec, args.instruction, seeds, args.draws, args.max_steps)
    for r in results:
        shown = "refused (no such bag)" if r.target is None else "".join(
            "x" if d else "." for d in r.delivered)  # fmt: skip
        print(f"seed {r.seed}: {shown}")
    out = report(results, args.draws)
    refused = sum(r.target is None for r in results)
    print(f"expected deliveries, one run per seed: {out['expected_deliveries']:.1f} of "
          f"{out['seeds_asked']} seeds asked ({refused} refused)")  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


__all__ = ["README_SEEDS", "SeedResult", "main", "noise_seeds", "report", "run_seeds"]

if __name__ == "__main__":
    raise SystemExit(main())
