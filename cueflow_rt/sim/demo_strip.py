"""A frame strip of one expert demonstration, for people to look at.

    python -m cueflow_rt.sim.demo_strip --setting I --seed 3 -o docs/img/expert_demo.png

Top row: the third-person camera at a reduced size at evenly spaced steps (phase in the corner);
bottom row: the policy's 64 x 64 views of both cameras at the same steps, enlarged.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.sim.record import Recorder
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld


def demo_strip(
    setting: Setting, seed: int, frames: int = 6, width: int = 320
) -> npt.NDArray[np.uint8]:
    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    scene = build_scene(setting, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())
    recorder = Recorder(kinematics, profile)
    world = SimWorld(scene, kinematics, profile)
    expert = recorder.expert
    expert.reset(scene.world, scene.target)
    shots: list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8], str]] = []
    while True:
        full = recorder.renderer.render(scene.world, scene.third_person.camera(world.step_index))
        views = recorder.observe(scene, world.step_index)
        shots.append((full.rgb, views, expert.phase.value))
        if world.step(expert.act(world.arm_position)).done or world.step_index > 400:
            break
    picks = np.linspace(0, len(shots) - 1, frames).round().astype(int)
    top, bottom = [], []
    for i in picks:
        rgb, views, phase = shots[int(i)]
        h = round(rgb.shape[0] * width / rgb.shape[1])
        small = cv2.resize(rgb, (width, h), interpolation=cv2.INTER_AREA)
        label = f"t={i / 15:.1f}s {phase}"
        cv2.putText(small, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
        top.append(small)
        side = width // 2
        pair = [
            cv2.resize(v.transpose(1, 2, 0), (side, side), interpolation=cv2.INTER_NEAREST)
            for v in views
        ]
        bottom.append(np.concatenate(pair, axis=1))
    strip = np.concatenate([np.concatenate(top, axis=1), np.concatenate(bottom, axis=1)], axis=0)
    return np.ascontiguousarray(strip)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Frame strip of one expert demonstration")
    parser.add_argument("--setting", choices=[s.value for s in Setting], default="I")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("-o", "--out", type=Path, required=True)
    args = parser.parse_args(argv)
    strip = demo_strip(Setting(args.setting), args.seed, args.frames)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} ({strip.shape[1]}x{strip.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
