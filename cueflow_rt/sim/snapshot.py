"""Render a seeded scene to PNG for people to look at:
``cueflow snapshot --setting III --seed 3 -o scene.png``."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Setting, Viewpoint, wrist_camera
from cueflow_rt.sim.setup import CameraSetup, build_scene


def save_png(path: str | Path, rgb: npt.NDArray[np.uint8]) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")


def snapshot_main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow snapshot", description="Render a seeded scene.")
    parser.add_argument("--setting", choices=[s.value for s in Setting], default="III")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--viewpoint", choices=[v.value for v in Viewpoint], default="training")
    parser.add_argument("--camera", choices=("third_person", "wrist"), default="third_person")
    parser.add_argument("-o", "--output", type=Path, default=Path("scene.png"))
    args = parser.parse_args(argv)
    kinematics = PiperKinematics.from_profile("piper")
    scene = build_scene(
        Setting(args.setting), args.seed, Viewpoint(args.viewpoint), CameraSetup.from_profiles()
    )
    camera = (
        scene.third_person.camera(0)
        if args.camera == "third_person"
        else wrist_camera(scene, kinematics.flange_pose(scene.world.arm.q))
    )
    frame = Renderer(kinematics).render(scene.world, camera)
    save_png(args.output, frame.rgb)
    print(f"{args.output}: setting {args.setting}, seed {args.seed}, target {scene.target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(snapshot_main())
