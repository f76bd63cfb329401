"""Running an evaluation plan: every (method, episode) pair once, resumable and in parallel.

Each finished episode is appended as one JSON line to ``episodes.jsonl`` in the output folder
(flushed at once); a rerun with the same folder reads it and runs only the pairs it lacks, so an
interrupted evaluation continues where it stopped. A line cut off by the interruption is
ignored (that episode runs again).

Episodes are independent: each rebuilds its scene from its seed, each method resets its noise
generator (and the expert its plan) at the start of an episode, so the outcome of a pair does
not depend on which process runs it or in which order. ``workers > 1`` spreads the pairs over
spawned processes (one torch thread each); the main process alone writes the file. The report
is built from the records keyed by pair, so one process and many give the same table.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.eval.episode import EpisodeRecord, EpisodeSpec, RecordFormatError
from cueflow_rt.eval.methods import MethodSpec, build_method
from cueflow_rt.eval.rollout import ChunkMethod, EpisodeResult, Perturbation, run_episode
from cueflow_rt.noise_scale import episode_noise_seed
from cueflow_rt.sim.geometry import Pose
from cueflow_rt.sim.objects import WorldState
from cueflow_rt.sim.record import Recorder, record_config_for
from cueflow_rt.sim.scene import Scene, SceneConfig, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.sim.world import SimWorld
from cueflow_rt.worker_exit import exit_with_parent

RESULTS_FILE = "episodes.jsonl"


@dataclass(frozen=True)
class RunSettings:
    execution_horizon: int = 8
    max_steps: int = 400
    threads: int = 1  # torch threads per process
    # The seed of a learned policy's noise at each episode's start. None seeds each with its
    # scene seed, as `cueflow demo` does. One integer gives every episode the same noise
    # sequence, so a whole table rests on one draw of it (docs/eval.md, "Noise seeds").
    noise_seed: int | None = None


def record_key(method: str, episode_key: str) -> str:
    return f"{method}|{episode_key}"


# -- one episode ------------------------------------------------------------------------------


class _Context:
    """Per-process set-up: kinematics, renderer, cameras, and the methods built so far."""

    def __init__(self) -> None:
        self.recorder = Recorder(PiperKinematics.from_profile("piper"), load_arm_profile("piper"))
        self.cameras = CameraSetup.from_profiles()
        self.methods: dict[MethodSpec, ChunkMethod] = {}
        self._recorders: dict[tuple[object, ...], Recorder] = {}

    def method(self, spec: MethodSpec) -> ChunkMethod:
        if spec not in self.methods:
            method = build_method(spec, self.recorder.renderer)
            self.methods[spec] = method  # type: ignore[assignment]
        return self.methods[spec]

    def recorder_for(self, method: ChunkMethod) -> Recorder:
        """A recorder rendering the views at the method's policy resolution and with its view
        options (a checkpoint may have another image size than the default, e.g. the tiny test
        model, or the workspace crop)."""
        config = getattr(method, "policy_config", None)
        if config is None:
            return self.recorder
        wanted = record_config_for(config)
        key = (wanted.image_size, wanted.cue_patch, wanted.third_person_roi, wanted.wrist_fit)
        ours = self.recorder.config
        if key == (ours.image_size, ours.cue_patch, ours.third_person_roi, ours.wrist_fit):
            return self.recorder
        if key not in self._recorders:
            self._recorders[key] = Recorder(self.recorder.kinematics, self.recorder.profile, wanted)
        return self._recorders[key]


_CONTEXT: list[_Context] = []


def _context() -> _Context:
    if not _CONTEXT:
        _CONTEXT.append(_Context())
    return _CONTEXT[0]


def build_episode_scene(episode: EpisodeSpec) -> Scene:
    scene = build_scene(
        Setting(episode.setting), episode.seed, Viewpoint(episode.viewpoint), _context().cameras
    )
    scene.target = episode.target  # the protocol's task may name another bag of the scene
    return scene


def mover(scene: Scene, after_steps: int, distance_m: float) -> Perturbation:
    """The reactivity test's perturbation: at ``after_steps`` the instructed bag (if not in the
    gripper) slides ``distance_m`` in the first of eight directions (an order drawn from the
    scene's seed) that keeps it in the bag region and clear of the other objects."""
    order = np.random.default_rng([scene.seed, 23]).permutation(8)

    def perturb(world: SimWorld, step: int) -> bool:
        if step != after_steps or world.world.attached_bag == scene.target:
            return False
        bag = world.world.bag(scene.target)
        for i in order:
            angle = 2 * math.pi * int(i) / 8
            delta = distance_m * np.array([math.cos(angle), math.sin(angle), 0.0])
            pose = bag.pose.translated(delta)
            if _free(world.world, scene.target, pose, bag.spec.size):
                world.world.move_object(scene.target, pose)
                return True
        return False

    return perturb


def _free(
    world: WorldState,
    name: str,
    pose: Pose,
    size: tuple[float, float, float],
    gap_m: float = 0.015,
    config: SceneConfig | None = None,
) -> bool:
    cfg = config or SceneConfig()
    x0, x1, y0, y1 = cfg.bag_region
    x, y = float(pose.position[0]), float(pose.position[1])
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        return False
    radius = 0.5 * math.hypot(size[0], size[1])
    others = [(b.pose.position, 0.5 * math.hypot(*b.spec.size[:2])) for b in world.bags]
    others = [o for o, b in zip(others, world.bags, strict=True) if b.name != name]
    others += [(c.pose.position, 0.5 * math.hypot(*c.spec.shape.size[:2])) for c in world.clutter]
    return all(math.dist((x, y), (p[0], p[1])) >= radius + r + gap_m for p, r in others)


def run_one(method: MethodSpec, episode: EpisodeSpec, settings: RunSettings) -> EpisodeRecord:
    """Run one (method, episode) pair in this process and return its record."""
    context = _context()
    scene = build_episode_scene(episode)
    perturb = None
    if episode.move_after_steps is not None:
        perturb = mover(scene, episode.move_after_steps, episode.move_distance_m)
    chosen = context.method(method)
    predictor = getattr(chosen, "predictor", None)  # learned policies: re-seeded at begin()
    if predictor is not None:
        predictor.seed = episode_noise_seed(settings.noise_seed, episode.seed)
    result = run_episode(
        scene,
        chosen,
        context.recorder_for(chosen),
        episode.instruction,
        execution_horizon=method.execution_horizon(settings.execution_horizon),
        max_steps=settings.max_steps,
        cue_instruction=episode.cue_instruction,
        judged_target=episode.judged_target,
        perturb=perturb,
    )
    return make_record(method, episode, result)


def make_record(method: MethodSpec, episode: EpisodeSpec, result: EpisodeResult) -> EpisodeRecord:
    return EpisodeRecord(
        key=record_key(method.label, episode.key),
        method=method.label,
        episode=episode,
        success=result.success,
        outcome=result.outcome.value if result.outcome else None,
        refusal=result.refusal,
        steps=result.steps,
        chunks=result.chunks,
        closest_approach_m=_reached(result.closest_approach_m),
        closest_other_m=_reached(result.closest_other_m),
        first_grasp=result.first_grasp,
        delivered=tuple(result.delivered),
        moved=result.moved,
        first_close=result.first_close,
        missed_closes=result.missed_closes,
    )


def _reached(distance_m: float) -> float | None:
    """None where the method never moved (a refusal): JSON has no infinity."""
    return None if math.isinf(distance_m) else distance_m


# -- the plan ---------------------------------------------------------------------------------


def read_records(path: Path) -> dict[str, EpisodeRecord]:
    """Finished pairs by key; a truncated or unreadable line (an interrupted write) is skipped,
    and so is one that is not a record: its pair runs again."""
    records: dict[str, EpisodeRecord] = {}
    if not path.exists():
        return records
    for line in path.read_text().splitlines():
        try:
            record = EpisodeRecord.from_json(json.loads(line))
        except (json.JSONDecodeError, RecordFormatError):
            continue
        records[record.key] = record
    return records


def _end_cut_line(path: Path) -> None:
    """An interrupted write can leave a last line without its newline: end it, so the next
    record starts a line of its own (the cut one stays unreadable and is skipped)."""
    if path.exists() and path.stat().st_size > 0:
        with path.open("rb") as f:
            f.seek(-1, os.SEEK_END)
            last = f.read(1)
        if last != b"\n":
            with path.open("a") as f:
                f.write("\n")


def _worker_init(threads: int) -> None:
    exit_with_parent()  # a killed `cueflow eval` leaves no workers computing for nobody
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    torch.set_num_threads(threads)


def _pending(
    methods: list[MethodSpec], plan: list[EpisodeSpec], done: dict[str, EpisodeRecord]
) -> list[tuple[MethodSpec, EpisodeSpec]]:
    return [(m, e) for m in methods for e in plan if record_key(m.label, e.key) not in done]


def run_plan(
    methods: list[MethodSpec],
    plan: list[EpisodeSpec],
    out_dir: Path,
    settings: RunSettings | None = None,
    *,
    workers: int = 1,
    progress: bool = True,
) -> list[EpisodeRecord]:
    """Run every pair not yet in ``out_dir/episodes.jsonl``; return the plan's records in plan
    order (methods outer, episodes inner)."""
    cfg = settings or RunSettings()
    labels = [m.label for m in methods]
    if len(set(labels)) != len(labels):
        raise ValueError(f"method labels must be distinct: {labels}")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / RESULTS_FILE
    done = read_records(path)
    _end_cut_line(path)
    todo = _pending(methods, plan, done)
    total = len(methods) * len(plan)
    with (
        path.open("a") as sink,
        tqdm(total=total, initial=total - len(todo), desc="eval", disable=not progress) as bar,
    ):

        def keep(record: EpisodeRecord) -> None:
            sink.write(json.dumps(record.to_json()) + "\n")
            sink.flush()
            done[record.key] = record
            bar.set_postfix_str(f"{record.method}: {record.outcome or 'refused'}")
            bar.update(1)

        for record in _execute(todo, cfg, workers):
            keep(record)
    return [done[record_key(m.label, e.key)] for m in methods for e in plan]


def _execute(
    todo: list[tuple[MethodSpec, EpisodeSpec]], cfg: RunSettings, workers: int
) -> Iterator[EpisodeRecord]:
    if workers <= 1 or len(todo) <= 1:
        _worker_init(cfg.threads)
        for method, episode in todo:
            yield run_one(method, episode, cfg)
        return
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=_worker_init,
        initargs=(cfg.threads,),
    ) as pool:
        # A bounded window of submitted pairs keeps memory flat on long plans.
        queue = iter(todo)
        running: set[Future[EpisodeRecord]] = set()
        for method, episode in queue:
            running.add(pool.submit(run_one, method, episode, cfg))
            if len(running) >= 4 * workers:
                break
        while running:
            finished, running = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                yield future.result()
                nxt = next(queue, None)
                if nxt is not None:
                    running.add(pool.submit(run_one, nxt[0], nxt[1], cfg))
