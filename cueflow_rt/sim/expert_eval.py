"""The scripted expert's success rate on seeded random scenes, per setting (no rendering: the
expert reads the ground truth, and the rules decide the outcome from stepping).

    python -m cueflow_rt.sim.expert_eval --scenes 500
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from dataclasses import dataclass, field

from tqdm import tqdm

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import ArmProfile, load_arm_profile
from cueflow_rt.sim.expert import PlanError, ScriptedExpert
from cueflow_rt.sim.rules import Outcome
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld

NO_PLAN = "no_plan"


def run_expert(
    scene: Scene,
    kinematics: PiperKinematics,
    profile: ArmProfile,
    expert: ScriptedExpert,
    *,
    go_to: str | None = None,
    max_steps: int = 400,
) -> tuple[str, int]:
    """One episode: (outcome value or ``no_plan``, action steps taken)."""
    bag = go_to or scene.target
    world = SimWorld(scene, kinematics, profile, target=bag)
    try:
        expert.reset(scene.world, bag)
    except PlanError:
        return NO_PLAN, 0
    for _ in range(max_steps):
        if world.step(expert.act(world.arm_position)).done:
            break
    outcome = world.outcome
    return (
        Outcome.TIMEOUT.value if outcome is Outcome.RUNNING else outcome.value
    ), world.step_index


@dataclass
class SettingResult:
    setting: Setting
    outcomes: Counter[str] = field(default_factory=Counter)
    steps: int = 0
    seconds: float = 0.0

    @property
    def scenes(self) -> int:
        return sum(self.outcomes.values())

    @property
    def success_rate(self) -> float:
        return self.outcomes[Outcome.SUCCESS.value] / max(1, self.scenes)


def evaluate(scenes: int, first_seed: int = 0, progress: bool = True) -> list[SettingResult]:
    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    cameras = CameraSetup.from_profiles()
    expert = ScriptedExpert(kinematics)
    results = []
    for setting in Setting:
        result = SettingResult(setting)
        start = time.perf_counter()
        seeds = range(first_seed, first_seed + scenes)
        for seed in tqdm(seeds, desc=f"setting {setting.value}", disable=not progress):
            scene = build_scene(setting, seed, Viewpoint.TRAINING, cameras)
            outcome, steps = run_expert(scene, kinematics, profile, expert)
            result.outcomes[outcome] += 1
            result.steps += steps
        result.seconds = time.perf_counter() - start
        results.append(result)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=500, help="per setting")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    results = evaluate(args.scenes, args.first_seed, not args.no_progress)
    print("| setting | scenes | success | outcomes | mean episode (s of sim) | wall s/episode |")
    print("|---|---|---|---|---|---|")
    for r in results:
        other = ", ".join(f"{k} {v}" for k, v in sorted(r.outcomes.items()) if k != "success")
        mean_s = r.steps / max(1, r.scenes) / 15.0
        print(
            f"| {r.setting.value} | {r.scenes} | {100 * r.success_rate:.1f} % | {other or '-'} "
            f"| {mean_s:.1f} | {r.seconds / max(1, r.scenes):.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
