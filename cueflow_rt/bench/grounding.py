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
import multiprocessing
import statistics
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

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
from cueflow_rt.sim.render import (
    ARM_ID,
    TAG_SIZE_M,
    Frame,
    Renderer,
    RenderOptions,
    render_policy_view,
)
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint, wrist_camera
from cueflow_rt.sim.setup import CameraSetup, build_scene


@dataclass(frozen=True)
class CellSummary:
    """A cell's figures as reported (ratios to 4 places, medians to 3; None without samples)."""

    setting: str
    viewpoint: str
    condition: str
    n: int
    top1_accuracy: float | None
    wrong_object: int
    parse_failures: int
    outcomes: dict[str, int]  # the backend's outcome type name (or "parse_failure") -> count
    median_centroid_error_patches: float | None
    p95_centroid_error_patches: float | None
    cue_peak_on_target: float | None
    median_iou: float | None
    median_ground_ms: float | None
    median_ground_cpu_ms: float | None
    tag_visible_n: int
    tag_visible_top1: float | None
    tag_hidden_by_arm: int
    misses: tuple[str, ...]

    def to_json(self) -> dict[str, object]:
        return asdict(self) | {"misses": list(self.misses)}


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
    cpu_ms: list[float] = field(default_factory=list)  # process CPU time: robust to load
    # Setting III: frames where the target's printed digits are wholly in view (no other
    # object in front of the sticker's inner part), and how many of those were grounded.
    tag_visible_n: int = 0
    tag_visible_correct: int = 0
    tag_hidden_by_arm: int = 0  # frames where the arm covers part of the target's digits
    misses: list[str] = field(
        default_factory=list
    )  # "seed: what happened", for a person to look at

    def summary(self) -> CellSummary:
        def med(xs: list[float]) -> float | None:
            return round(statistics.median(xs), 3) if xs else None

        def share(count: int, of: int) -> float | None:
            return round(count / of, 4) if of else None

        return CellSummary(
            setting=self.setting,
            viewpoint=self.viewpoint,
            condition=self.condition,
            n=self.n,
            top1_accuracy=share(self.correct, self.n),
            wrong_object=self.wrong_object,
            parse_failures=self.parse_failures,
            outcomes=dict(self.outcomes),
            median_centroid_error_patches=med(self.centroid_errors),
            p95_centroid_error_patches=(
                round(float(np.percentile(self.centroid_errors, 95)), 3)
                if self.centroid_errors
                else None
            ),
            cue_peak_on_target=share(self.peak_hits, self.n),
            median_iou=med(self.ious),
            median_ground_ms=med(self.times_ms),
            median_ground_cpu_ms=med(self.cpu_ms),
            tag_visible_n=self.tag_visible_n,
            tag_visible_top1=share(self.tag_visible_correct, self.tag_visible_n),
            tag_hidden_by_arm=self.tag_hidden_by_arm,
            misses=tuple(self.misses),
        )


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


def tag_occlusion(scene: Scene, frame: Frame) -> tuple[float, float] | None:
    """For a tagged target: the fractions of its sticker's inner part (where the digits are
    printed) covered by the arm and by anything else, from the id buffer; None for an untagged
    target or a sticker turned away from the camera."""
    bag = scene.target_bag
    if bag.spec.tag_value is None or frame.ids is None:
        return None
    d, _, h = bag.spec.size
    s, zc, x = 0.6 * TAG_SIZE_M / 2, 0.55 * h, -d / 2 - 1e-3
    local = np.array([[x, s, zc + s], [x, -s, zc + s], [x, -s, zc - s], [x, s, zc - s]])
    corners = bag.pose.apply(local)
    normal = bag.pose.rotation @ np.array([-1.0, 0.0, 0.0])
    if float(normal @ (frame.camera.pose.position - corners.mean(axis=0))) <= 0:
        return None
    pixels, depth = frame.camera.project(corners)
    if np.any(depth <= 0):
        return None
    quad = np.zeros(frame.ids.shape, dtype=np.uint8)
    cv2.fillConvexPoly(quad, np.round(pixels).astype(np.int32), 1)
    seen = frame.ids[quad > 0]
    if seen.size == 0:
        return None
    target_id = frame.names.index(scene.target) + 1
    by_arm = float(np.mean(seen == ARM_ID))
    return by_arm, float(np.mean(seen != target_id)) - by_arm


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
    hidden = tag_occlusion(scene, frame)
    visible = hidden is not None and hidden[0] + hidden[1] < 0.01
    if visible:
        cell.tag_visible_n += 1
    if hidden is not None and hidden[0] >= 0.01:
        cell.tag_hidden_by_arm += 1
    note = (
        f" (digits {hidden[0]:.0%} hidden by the arm, {hidden[1]:.0%} by other objects)"
        if hidden is not None and not visible
        else " (digits in view)"
        if visible
        else ""
    )
    t0, c0 = time.perf_counter(), time.process_time()
    result = backend.ground(frame.rgb, parsed.target)
    cell.times_ms.append((time.perf_counter() - t0) * 1e3)
    cell.cpu_ms.append((time.process_time() - c0) * 1e3)
    kind = type(result).__name__
    cell.outcomes[kind] = cell.outcomes.get(kind, 0) + 1
    if not isinstance(result, Grounded):
        cell.misses.append(f"{scene.seed}: {kind}: {getattr(result, 'reason', '')}{note}")
        return
    assert frame.ids is not None
    target_id = frame.names.index(scene.target) + 1
    predicted = result.target.mask
    under = np.bincount(frame.ids[predicted], minlength=256)
    if int(np.argmax(under)) != target_id:
        cell.wrong_object += 1
        cell.misses.append(f"{scene.seed}: wrong object id {int(np.argmax(under))}{note}")
        return
    cell.correct += 1
    if visible:
        cell.tag_visible_correct += 1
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


@dataclass(frozen=True)
class Job:
    """One slice of one cell: ``kind`` is "first" (one viewpoint), "occlusion" or "lighting"."""

    kind: str
    setting: Setting
    viewpoint: Viewpoint
    seeds: tuple[int, ...]


@dataclass
class _Worker:
    cameras: CameraSetup
    kinematics: PiperKinematics
    renderer: Renderer
    backend: OfflineBackend
    transform: PolicyImageTransform
    noise: float
    miss_dir: Path | None


_WORKER: _Worker | None = None


def _init_worker(noise: float, miss_dir: str) -> None:
    global _WORKER
    cameras = CameraSetup.from_profiles()
    kinematics = PiperKinematics.from_profile("piper")
    k = cameras.third_person
    _WORKER = _Worker(
        cameras,
        kinematics,
        Renderer(kinematics, RenderOptions(noise_std=noise)),
        OfflineBackend(),
        PolicyImageTransform(k.width, k.height),
        noise,
        Path(miss_dir) if miss_dir else None,
    )


OCCLUSION_BINS = ((0.1, 0.3), (0.3, 0.6))


def _occlusion_condition(b: tuple[float, float]) -> str:
    return f"arm hides {b[0]:.0%}-{b[1]:.0%}"


def _save_miss(
    w: _Worker, cell: CellResult, scene: Scene, frame: Frame, missed_before: int
) -> None:
    if w.miss_dir is None or len(cell.misses) == missed_before:
        return
    name = f"{cell.setting}_{cell.viewpoint}_{cell.condition}_{scene.seed}".replace(" ", "_")
    name = name.replace("%", "").replace("-", "_")
    w.miss_dir.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(w.miss_dir / f"{name}.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))


def run_job(job: Job) -> list[CellResult]:
    """Render and score the scenes of one job (in a worker process)."""
    w = _WORKER
    assert w is not None, "call _init_worker first"
    cells: dict[str, CellResult] = {}

    def cell_for(viewpoint: str, condition: str) -> CellResult:
        key = f"{viewpoint}/{condition}"
        if key not in cells:
            cells[key] = CellResult(job.setting.value, viewpoint, condition)
        return cells[key]

    for seed in job.seeds:
        scene = build_scene(job.setting, seed, job.viewpoint, w.cameras)
        renderer = w.renderer
        if job.kind == "first":
            cell = cell_for(job.viewpoint.value, "first frame")
        elif job.kind == "lighting":
            cell = cell_for(job.viewpoint.value, "random lighting")
            options = random_lighting(np.random.default_rng([seed, 7]), w.noise)
            renderer = Renderer(w.kinematics, options)
        else:
            hidden = occlude_target(scene, w.renderer, np.random.default_rng([seed, 5]))
            if hidden is None:
                cell_for(job.viewpoint.value, "occlusion: no arm pose hid the target").n += 1
                continue
            b = next((b for b in OCCLUSION_BINS if b[0] <= hidden < b[1]), OCCLUSION_BINS[-1])
            cell = cell_for(job.viewpoint.value, _occlusion_condition(b))
        frame = renderer.render(
            scene.world,
            scene.third_person.camera(0),
            with_ids=True,
            rng=np.random.default_rng([seed, 3]),
        )
        before = len(cell.misses)
        score_frame(cell, scene, frame, w.backend, w.transform)
        _save_miss(w, cell, scene, frame, before)
    return list(cells.values())


def merge(cells: Sequence[CellResult]) -> list[CellResult]:
    """Cells of the same (setting, viewpoint, condition) added up, in first-seen order."""
    out: dict[tuple[str, str, str], CellResult] = {}
    for c in cells:
        key = (c.setting, c.viewpoint, c.condition)
        if key not in out:
            out[key] = CellResult(*key)
        m = out[key]
        m.n += c.n
        m.correct += c.correct
        m.wrong_object += c.wrong_object
        m.parse_failures += c.parse_failures
        for k, v in c.outcomes.items():
            m.outcomes[k] = m.outcomes.get(k, 0) + v
        m.centroid_errors += c.centroid_errors
        m.ious += c.ious
        m.peak_hits += c.peak_hits
        m.tag_visible_n += c.tag_visible_n
        m.tag_visible_correct += c.tag_visible_correct
        m.tag_hidden_by_arm += c.tag_hidden_by_arm
        m.times_ms += c.times_ms
        m.cpu_ms += c.cpu_ms
        m.misses += c.misses
    return list(out.values())


def _print_row(s: CellSummary) -> None:
    def fmt(v: float | None, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    print(
        f"{s.setting:<8}{s.viewpoint:<13}{s.condition:<22}{s.n!s:>5}"
        f"{fmt(s.top1_accuracy, '.3f'):>8}{fmt(s.median_centroid_error_patches, '.3f'):>10}"
        f"{fmt(s.cue_peak_on_target, '.3f'):>7}{fmt(s.median_iou, '.3f'):>7}"
        f"{fmt(s.median_ground_ms, '.1f'):>7}{fmt(s.median_ground_cpu_ms, '.1f'):>7}"
        f"{s.wrong_object!s:>7}"
        + (
            f"   digits in view: {s.tag_visible_n}, top-1 {fmt(s.tag_visible_top1, '.3f')};"
            f" arm over digits: {s.tag_hidden_by_arm}"
            if s.setting == "III"
            else ""
        ),
        flush=True,
    )


def _parse_list(text: str, allowed: dict[str, object], what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in items if t not in allowed]
    if bad:
        raise SystemExit(f"unknown {what}: {', '.join(bad)} (choose from {', '.join(allowed)})")
    return items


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
    parser.add_argument("--settings", default="I,II,III", help="comma-separated subset")
    parser.add_argument(
        "--viewpoints", default="training,mobile_base", help="comma-separated subset"
    )
    parser.add_argument(
        "--workers", type=int, default=1, help="processes (ground times are then under load)"
    )
    parser.add_argument(
        "--save-misses", default="", help="write the frame of every miss here as PNG"
    )
    parser.add_argument("--json", type=str, default="", help="write the summary here")
    args = parser.parse_args(argv)

    settings = [
        Setting(v) for v in _parse_list(args.settings, {s.value: s for s in Setting}, "setting")
    ]
    viewpoints = [
        Viewpoint(v)
        for v in _parse_list(args.viewpoints, {v.value: v for v in Viewpoint}, "viewpoint")
    ]
    chunk = 25
    jobs: list[Job] = []

    def add(kind: str, setting: Setting, viewpoint: Viewpoint, first: int, n: int) -> None:
        for a in range(first, first + n, chunk):
            seeds = tuple(range(a, min(a + chunk, first + n)))
            jobs.append(Job(kind, setting, viewpoint, seeds))

    for setting in settings:
        for viewpoint in viewpoints:
            add("first", setting, viewpoint, args.first_seed, args.scenes)
    for setting in settings:
        add(
            "occlusion",
            setting,
            Viewpoint.TRAINING,
            1_000_000 + args.first_seed,
            args.occlusion_scenes,
        )
    for setting in settings:
        add(
            "lighting",
            setting,
            Viewpoint.TRAINING,
            2_000_000 + args.first_seed,
            args.lighting_scenes,
        )

    timings: dict[str, float] = {}
    if args.render_scenes > 0:
        _init_worker(args.noise, "")
        assert _WORKER is not None
        timings = render_timings(
            _WORKER.kinematics, _WORKER.cameras, _WORKER.transform, args.render_scenes
        )

    results: list[CellResult] = []
    bar = tqdm(total=sum(len(j.seeds) for j in jobs), desc="grounding", unit="scene")
    if args.workers > 1:
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(args.workers, _init_worker, (args.noise, args.save_misses)) as pool:
            for job, out in zip(jobs, pool.imap(run_job, jobs), strict=True):
                results += out
                bar.update(len(job.seeds))
    else:
        _init_worker(args.noise, args.save_misses)
        for job in jobs:
            results += run_job(job)
            bar.update(len(job.seeds))
    bar.close()

    merged = merge(results)
    for c in merged:
        if c.condition.startswith("occlusion:"):
            print(f"setting {c.setting}: {c.n} scenes where no arm pose hid the target")
    summaries = [c.summary() for c in merged if not c.condition.startswith("occlusion:")]
    print(
        f"{'setting':<8}{'viewpoint':<13}{'condition':<22}{'n':>5}{'top-1':>8}{'cent.err':>10}"
        f"{'peak':>7}{'IoU':>7}{'ms':>7}{'cpu ms':>7}{'wrong':>7}"
    )
    for s in summaries:
        _print_row(s)
    for s in summaries:
        misses = {k: v for k, v in s.outcomes.items() if k != "Grounded"}
        if misses:
            print(f"  {s.setting} {s.viewpoint} {s.condition}: {misses}")
            print(f"    e.g. {list(s.misses[:3])}")
    if timings:
        print("render, median ms:", ", ".join(f"{k} {v}" for k, v in timings.items()))
    if args.json:
        with open(args.json, "w") as f:
            # args: the command line as given (argparse's namespace), passed through as it is
            cells = [s.to_json() for s in summaries]
            json.dump({"args": vars(args), "cells": cells, "render_ms": timings}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
