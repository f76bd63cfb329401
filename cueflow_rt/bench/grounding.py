"""Offline grounding on seeded random scenes: ``cueflow bench grounding``.

For each setting (I, II, III) and viewpoint (training, mobile base), N scenes: the raw instruction
(the paper's templates and our paraphrases, alternating) is parsed, the full-resolution
third-person first frame is rendered (with pixel noise) and grounded by the offline backend,
from pixels alone. Against the simulator's id buffer (never shown to the backend) it reports:

- top-1 target accuracy: the outcome is ``Grounded`` and the object under most of the returned
  mask is the instructed bag (a parse failure, ``NotFound`` or ``Ambiguous`` counts as a miss);
- median centroid error, in policy patches, between the returned mask's centroid and the
  centroid of the bag's visible pixels, both mapped through the policy's image transform;
- the share of Gaussian cues whose peak patch holds pixels of the bag in the policy's view;
- median mask IoU with the bag's visible pixels, and the time to ground one frame.

An occlusion study then puts the arm between the camera and the target on purpose (IK to a point
on the line of sight) until the arm hides 10-60 % of the bag, and reports the same accuracy by
how much is hidden.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from tqdm import tqdm

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding.cue import gaussian_cue
from cueflow_rt.grounding.instruction import ParsedInstruction, TargetSpec, parse_instruction
from cueflow_rt.grounding.offline import OfflineBackend
from cueflow_rt.grounding.templates import prompt_for
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.grounding.types import Grounded
from cueflow_rt.sim.render import Frame, Renderer, RenderOptions, render_policy_view
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint, wrist_camera
from cueflow_rt.sim.setup import CameraSetup, build_scene


@dataclass
class CellResult:
    setting: str
    viewpoint: str
    condition: str  # "first frame" or an occlusion bin
    n: int = 0
    correct: int = 0
    wrong_object: int = 0  # grounded on another object: worse than no cue
    parse_failures: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)
    centroid_errors: list[float] = field(default_factory=list)
    ious: list[float] = field(default_factory=list)
    peak_hits: int = 0
    times_ms: list[float] = field(default_factory=list)
    misses: list[str] = field(
        default_factory=list
    )  # "seed: what happened", for a person to look at

    def summary(self) -> dict[str, object]:
        def med(xs: list[float]) -> float | None:
            return round(statistics.median(xs), 3) if xs else None

        return {
            "setting": self.setting,
            "viewpoint": self.viewpoint,
            "condition": self.condition,
            "n": self.n,
            "top1_accuracy": round(self.correct / self.n, 4) if self.n else None,
            "wrong_object": self.wrong_object,
            "parse_failures": self.parse_failures,
            "outcomes": self.outcomes,
            "median_centroid_error_patches": med(self.centroid_errors),
            "p95_centroid_error_patches": (
                round(float(np.percentile(self.centroid_errors, 95)), 3)
                if self.centroid_errors
                else None
            ),
            "cue_peak_on_target": round(self.peak_hits / self.n, 4) if self.n else None,
            "median_iou": med(self.ious),
            "median_ground_ms": med(self.times_ms),
            "misses": self.misses[:20],
        }


def truth_spec(scene: Scene) -> TargetSpec:
    spec = scene.target_bag.spec
    if spec.tag_value is not None:
        return TargetSpec(tag_value=spec.tag_value)
    return TargetSpec(descriptor=spec.descriptor.value)


def instruction_for(scene: Scene) -> str:
    truth = truth_spec(scene)
    value = str(truth.tag_value) if truth.tag_value is not None else str(truth.descriptor)
    # Alternate the paper's templates and our paraphrases, cycling through each list.
    return prompt_for(scene.setting, value, scene.seed // 2, paraphrase=scene.seed % 2 == 1)


def score_frame(
    cell: CellResult,
    scene: Scene,
    frame: Frame,
    backend: OfflineBackend,
    transform: PolicyImageTransform,
) -> None:
    """Parse, ground and score one frame into ``cell``."""
    cell.n += 1
    parsed = parse_instruction(instruction_for(scene))
    if not isinstance(parsed, ParsedInstruction) or parsed.target != truth_spec(scene):
        cell.parse_failures += 1
        cell.outcomes["parse_failure"] = cell.outcomes.get("parse_failure", 0) + 1
        cell.misses.append(f"{scene.seed}: parse {parsed}")
        return
    t0 = time.perf_counter()
    result = backend.ground(frame.rgb, parsed.target)
    cell.times_ms.append((time.perf_counter() - t0) * 1e3)
    kind = type(result).__name__
    cell.outcomes[kind] = cell.outcomes.get(kind, 0) + 1
    if not isinstance(result, Grounded):
        cell.misses.append(f"{scene.seed}: {kind}: {getattr(result, 'reason', '')}")
        return
    assert frame.ids is not None
    target_id = frame.names.index(scene.target) + 1
    predicted = result.target.mask
    under = np.bincount(frame.ids[predicted], minlength=256)
    if int(np.argmax(under)) != target_id:
        cell.wrong_object += 1
        cell.misses.append(f"{scene.seed}: wrong object id {int(np.argmax(under))}")
        return
    cell.correct += 1
    truth = frame.ids == target_id
    cell.ious.append(float((predicted & truth).sum() / (predicted | truth).sum()))
    ys, xs = np.nonzero(truth)
    true_patch = transform.to_patch(np.array([[xs.mean(), ys.mean()]]))[0]
    got_patch = transform.to_patch(np.array([result.target.centroid]))[0]
    cell.centroid_errors.append(float(np.linalg.norm(true_patch - got_patch)))
    cue = gaussian_cue(transform, result.target.centroid)
    pr, pc = np.unravel_index(int(np.argmax(cue)), cue.shape)
    in_view = transform.apply(truth.astype(np.uint8), interpolation=cv2.INTER_NEAREST)
    p = transform.patch_size
    if in_view[pr * p : (pr + 1) * p, pc * p : (pc + 1) * p].any():
        cell.peak_hits += 1


def occlude_target(
    scene: Scene,
    renderer: Renderer,
    rng: np.random.Generator,
    hidden_range: tuple[float, float] = (0.1, 0.6),
    tries: int = 300,
) -> float | None:
    """Swing the arm towards the target (joint 1 at the target's bearing, the other joints at
    random within reach) until it hides a fraction of the bag within ``hidden_range``; returns
    that fraction, or None when no try did."""
    camera = scene.third_person.camera(0).with_resolution(320, 180)
    bag = scene.target_bag
    full = renderer.render(scene.world, camera, with_ids=True, draw_arm=False)
    n_full = int(full.object_mask(bag.name).sum())
    if n_full == 0:
        return None
    q_start = scene.world.arm.q.copy()
    bearing = float(np.arctan2(bag.pose.position[1], bag.pose.position[0]))
    low = np.array([bearing - 0.3, 0.3, -2.2, -0.8, -1.0, -1.5])
    high = np.array([bearing + 0.3, 1.8, -0.4, 0.8, 1.2, 1.5])
    for _ in range(tries):
        scene.world.arm.q = rng.uniform(low, high)
        seen = renderer.render(scene.world, camera, with_ids=True)
        hidden = 1.0 - seen.object_mask(bag.name).sum() / n_full
        if hidden_range[0] <= hidden <= hidden_range[1]:
            return float(hidden)
    scene.world.arm.q = q_start
    return None


def random_lighting(rng: np.random.Generator, noise_std: float) -> RenderOptions:
    """Light from anywhere above the table (elevation 35-80 degrees), ambient 0.5-0.8, exposure
    0.8-1.15: what the fixed HSV thresholds were not tuned for."""
    azimuth = rng.uniform(-np.pi, np.pi)
    elevation = rng.uniform(np.radians(35), np.radians(80))
    direction = (
        float(np.cos(elevation) * np.cos(azimuth)),
        float(np.cos(elevation) * np.sin(azimuth)),
        float(np.sin(elevation)),
    )
    return RenderOptions(
        light_direction=direction,
        ambient=float(rng.uniform(0.5, 0.8)),
        gain=float(rng.uniform(0.8, 1.15)),
        noise_std=noise_std,
    )


def render_timings(
    kinematics: PiperKinematics,
    cameras: CameraSetup,
    transform: PolicyImageTransform,
    n: int,
) -> dict[str, float]:
    """Median ms to render each view of ``n`` setting-III scenes (noise off)."""
    quiet = Renderer(kinematics, RenderOptions(noise_std=0.0))
    wrist_t = PolicyImageTransform(cameras.wrist.width, cameras.wrist.height)
    times: dict[str, list[float]] = {}
    for seed in range(n):
        scene = build_scene(Setting.III, seed, Viewpoint.TRAINING, cameras)
        third = scene.third_person.camera(0)
        wrist = wrist_camera(scene, kinematics.flange_pose(scene.world.arm.q))
        views = (
            ("third_person 1280x720", third, None),
            ("third_person policy 224x224", third, transform),
            ("wrist 640x480", wrist, None),
            ("wrist policy 224x224", wrist, wrist_t),
        )
        for name, camera, resize in views:
            t0 = time.perf_counter()
            if resize is None:
                quiet.render(scene.world, camera)
            else:
                render_policy_view(quiet, scene.world, camera, resize)
            times.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)
    return {name: round(statistics.median(ts), 2) for name, ts in times.items()}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow bench grounding", description=__doc__)
    parser.add_argument("--scenes", type=int, default=500, help="scenes per setting and viewpoint")
    parser.add_argument(
        "--occlusion-scenes", type=int, default=100, help="occluded scenes per setting (0: skip)"
    )
    parser.add_argument(
        "--lighting-scenes", type=int, default=100, help="scenes per setting under random light"
    )
    parser.add_argument("--noise", type=float, default=2.0, help="pixel noise std, uint8 levels")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--render-scenes", type=int, default=50, help="scenes for render timing")
    parser.add_argument("--json", type=str, default="", help="write the summary here")
    args = parser.parse_args(argv)

    cameras = CameraSetup.from_profiles()
    kinematics = PiperKinematics.from_profile("piper")
    renderer = Renderer(kinematics, RenderOptions(noise_std=args.noise))
    backend = OfflineBackend()
    k = cameras.third_person
    transform = PolicyImageTransform(k.width, k.height)

    timings = render_timings(kinematics, cameras, transform, args.render_scenes)
    cells: list[CellResult] = []
    jobs = [(s, v) for s in Setting for v in Viewpoint]
    total = len(jobs) * args.scenes + len(Setting) * (args.occlusion_scenes + args.lighting_scenes)
    bar = tqdm(total=total, desc="grounding", unit="scene")
    for setting, viewpoint in jobs:
        cell = CellResult(setting.value, viewpoint.value, "first frame")
        for seed in range(args.first_seed, args.first_seed + args.scenes):
            scene = build_scene(setting, seed, viewpoint, cameras)
            frame = renderer.render(
                scene.world,
                scene.third_person.camera(0),
                with_ids=True,
                rng=np.random.default_rng([seed, 3]),
            )
            score_frame(cell, scene, frame, backend, transform)
            bar.update()
        cells.append(cell)

    bins = ((0.1, 0.3), (0.3, 0.6))
    for setting in Setting:
        by_bin = {
            b: CellResult(setting.value, "training", f"arm hides {b[0]:.0%}-{b[1]:.0%}")
            for b in bins
        }
        skipped = 0
        for i in range(args.occlusion_scenes):
            seed = 1_000_000 + args.first_seed + i
            scene = build_scene(setting, seed, Viewpoint.TRAINING, cameras)
            hidden = occlude_target(scene, renderer, np.random.default_rng([seed, 5]))
            bar.update()
            if hidden is None:
                skipped += 1
                continue
            frame = renderer.render(
                scene.world,
                scene.third_person.camera(0),
                with_ids=True,
                rng=np.random.default_rng([seed, 3]),
            )
            for b in bins:
                if b[0] <= hidden < b[1] or (b == bins[-1] and hidden == b[1]):
                    score_frame(by_bin[b], scene, frame, backend, transform)
        cells.extend(by_bin.values())
        if skipped:
            tqdm.write(
                f"setting {setting.value}: {skipped} scenes where no arm pose hid the target"
            )
    for setting in Setting:
        cell = CellResult(setting.value, "training", "random lighting")
        for i in range(args.lighting_scenes):
            seed = 2_000_000 + args.first_seed + i
            scene = build_scene(setting, seed, Viewpoint.TRAINING, cameras)
            lit = Renderer(
                kinematics, random_lighting(np.random.default_rng([seed, 7]), args.noise)
            )
            frame = lit.render(
                scene.world,
                scene.third_person.camera(0),
                with_ids=True,
                rng=np.random.default_rng([seed, 3]),
            )
            score_frame(cell, scene, frame, backend, transform)
            bar.update()
        cells.append(cell)
    bar.close()

    summaries = [c.summary() for c in cells]
    header = (
        f"{'setting':<8}{'viewpoint':<13}{'condition':<22}{'n':>5}{'top-1':>8}{'cent.err':>10}"
        f"{'peak':>7}{'IoU':>7}{'ms':>7}{'wrong':>7}"
    )
    print(header)
    for s in summaries:

        def fmt(v: object, spec: str) -> str:
            return format(v, spec) if isinstance(v, (int, float)) else "-"

        print(
            f"{s['setting']!s:<8}{s['viewpoint']!s:<13}{s['condition']!s:<22}{s['n']!s:>5}"
            f"{fmt(s['top1_accuracy'], '.3f'):>8}{fmt(s['median_centroid_error_patches'], '.3f'):>10}"
            f"{fmt(s['cue_peak_on_target'], '.3f'):>7}{fmt(s['median_iou'], '.3f'):>7}"
            f"{fmt(s['median_ground_ms'], '.1f'):>7}{s['wrong_object']!s:>7}"
        )
    for s in summaries:
        outcomes = s["outcomes"]
        assert isinstance(outcomes, dict)
        misses = {k: v for k, v in outcomes.items() if k != "Grounded"}
        if misses:
            print(f"  {s['setting']} {s['viewpoint']} {s['condition']}: {misses}")
            examples = s["misses"]
            assert isinstance(examples, list)
            print(f"    e.g. {examples[:3]}")
    print("render, median ms:", ", ".join(f"{k} {v}" for k, v in timings.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "cells": summaries, "render_ms": timings}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
