"""``cueflow demo``: one delivery request on the embedded default, no hardware, no network.

    cueflow demo                                   # "Give me the bag with order number 2"
    cueflow demo "Give me the red bag" --seed 5    # any instruction; the scene's setting follows it

In one process: the PiPER emulator on python-can's in-process virtual bus (its joints are the sim
arm's), the simulated scene and its cameras, the policy server (System 2 + the steered policy from
``--base`` and ``--adapter``) on 127.0.0.1 at a free port, and the robot bridge (the observation
loop at 15 Hz, the arm bridge's 200 Hz tick). It prints the grounding, the outcome and the timing
and writes a run folder (``--out``, default ``runs/demo/<UTC time>``): ``overlay.png`` (System 2's
cue on the first frame), ``trajectory.png`` (commanded vs measured joints), ``latency.png``
(observation -> chunk round trips), ``strip.png`` (frames over the episode), ``video.mp4`` and
``result.json``.

The default pair is the best one measured in simulation (``checkpoints/experiments/state_noise``),
sampled as it was measured: each chunk the mean of 4 noise draws (``--chunk-samples``) of std 0.75
(``--noise-scale``), and chunking ``auto`` (sync for this base: it holds while a chunk is computed).

Seeds: the scene is ``--seed`` of the setting the instruction names (order number: III;
black/plastic: I; red/brown: II); the policy's noise generator is seeded with it too. The default,
5402, is the first of ten seeds drawn at random for the README's measured rate, not a scene picked
for being delivered. The run itself is real time (threads on a shared
CPU), so two runs from the same seed see the same scene and noise but not bit-identical timing.

Exit status: 0 when the instructed bag was delivered and the arm is back at its waiting pose;
1 otherwise (the outcome says why); 2 when a checkpoint is missing or the input is bad.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from cueflow_rt._rust import CueflowError
from cueflow_rt.arm.bridge import ArmBridge
from cueflow_rt.bridge.cameras import Capture
from cueflow_rt.bridge.observation_loop import LoopConfig
from cueflow_rt.bridge.policy_link import Backoff
from cueflow_rt.bridge.server_check import (
    RobotExpectation,
    add_chunking_arguments,
    chunking_choice,
)
from cueflow_rt.bridge.session import ServerChecker, TaskSession, connect_checked
from cueflow_rt.bridge.websocket_link import ClientLink
from cueflow_rt.config import ArmProfile, load_arm_profile
from cueflow_rt.demo.artifacts import frame_strip, latency_histogram, trajectory_plot, write_png
from cueflow_rt.noise_scale import add_chunk_samples_argument, check_noise_scale
from cueflow_rt.sim.video import write_video

DEFAULT_INSTRUCTION = "Give me the bag with order number 2"
# The first of `numpy.random.default_rng(20261223).integers(0, 10000, 10)`, the README's seeds.
DEFAULT_SEED = 5402
DEFAULT_PAIR = Path("checkpoints/experiments/state_noise")
DEFAULT_BASE = DEFAULT_PAIR / "base"
DEFAULT_ADAPTER = DEFAULT_PAIR / "adapter"
# How the pair was sampled when it was measured (docs/results/chunk_samples.md, noise_scale.md).
DEFAULT_NOISE_SCALE = 0.75
DEFAULT_CHUNK_SAMPLES = 4
# The in-process emulator shares the interpreter (and its GIL) with rendering and inference:
# its feedback can pause for longer than the real arm's 50 ms watchdog allows. The demo's profile
# gives it 250 ms; the real arm's profile is untouched.
DEMO_FEEDBACK_TIMEOUT_S = 0.25


class MissingCheckpointError(CueflowError, FileNotFoundError):
    """A checkpoint directory the demo needs does not exist."""


@dataclass(frozen=True)
class DemoOptions:
    instruction: str = DEFAULT_INSTRUCTION
    base: Path = DEFAULT_BASE
    adapter: Path = DEFAULT_ADAPTER
    seed: int = DEFAULT_SEED
    setting: str | None = None  # default: the instruction's
    out: Path | None = None
    time_limit_s: float = 60.0
    channel: str | None = None  # the virtual bus's channel (default: a fresh one)
    threads: int = 1
    flow_steps: int | None = None  # Euler steps per chunk; None: the base's
    noise_scale: float = DEFAULT_NOISE_SCALE  # std of the noise each chunk starts from
    chunk_samples: int = DEFAULT_CHUNK_SAMPLES  # noise draws each chunk averages
    video: bool = True
    snapshot_every: int = 5  # observations between the frames kept for the strip and video
    feedback_timeout_s: float = DEMO_FEEDBACK_TIMEOUT_S
    request_timeout_s: float = 0.5  # a later reply is a stall: reconnect
    first_request_timeout_s: float = 20.0  # the first reply grounds the task
    chunking: str = "auto"  # as `cueflow bridge --chunking`: sync, async, rtc or auto
    rtc_method: str | None = None  # "guided" or "trained" (implies rtc); None: the server's


@dataclass
class DemoResult:
    run_dir: Path
    outcome: str | None
    success: bool
    error: str | None
    grounding: dict[str, Any] | None
    timing: dict[str, float | int | None]
    files: dict[str, str] = field(default_factory=dict)


def check_checkpoints(options: DemoOptions) -> None:
    # A LeRobot base may come as lerobot:DIR (policy.checkpoint.LEROBOT_PREFIX; not imported
    # here, as it brings torch before the check).
    base = Path(str(options.base).removeprefix("lerobot:"))
    for role, path in (("base", base), ("adapter", options.adapter)):
        if not path.is_dir():
            raise MissingCheckpointError(
                f"no {role} checkpoint at {path}: train one (docs/policy.md) or pass --{role} DIR"
            )


def demo_profile(channel: str, feedback_timeout_s: float = DEMO_FEEDBACK_TIMEOUT_S) -> ArmProfile:
    profile = load_arm_profile("piper_emulated")
    safety = dataclasses.replace(profile.safety, feedback_stale_timeout_s=feedback_timeout_s)
    return dataclasses.replace(
        profile, can=dataclasses.replace(profile.can, channel=channel), safety=safety
    )


def run_demo(options: DemoOptions) -> DemoResult:
    """The whole demo; raises :class:`MissingCheckpointError` before starting anything."""
    check_checkpoints(options)
    # The workstation half (torch, the policy server, the simulator) loads after the checkpoint
    # check: a missing checkpoint is reported before seconds of imports.
    import torch

    from cueflow_rt.demo.world import SimTask, setting_for
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread
    from cueflow_rt.runtime.service import CueSteeredPolicy
    from cueflow_rt.steer.predictor import ChunkPredictor

    torch.set_num_threads(options.threads)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    run_dir = options.out or Path("runs/demo") / stamp
    run_dir.mkdir(parents=True, exist_ok=True)
    channel = options.channel or f"cueflow_demo_{uuid.uuid4().hex[:10]}"
    profile = demo_profile(channel, options.feedback_timeout_s)
    setting = options.setting or setting_for(options.instruction).value

    predictor = ChunkPredictor.from_checkpoints(
        options.base,
        options.adapter,
        num_steps=options.flow_steps,
        seed=options.seed,
        noise_scale=options.noise_scale,
        samples=options.chunk_samples,
    )
    policy = CueSteeredPolicy(predictor, OfflineBackend(), action_rate_hz=profile.rates.action_hz)
    error: BaseException | None = None
    frames: list[tuple[float, npt.NDArray[np.uint8], npt.NDArray[np.uint8]]] = []
    session: TaskSession | None = None
    sim: SimTask | None = None
    server = ServerThread(PolicyServer(policy, ServerConfig(host="127.0.0.1", port=0)))
    server.__enter__()
    try:
        link = ClientLink(server.uri)
        checker = ServerChecker(profile, RobotExpectation(rtc_method=options.rtc_method))
        try:
            contract = connect_checked(link, checker, Backoff(max_attempts=3))
            sim = SimTask.build(options.instruction, setting, options.seed, profile,
                                contract.image_size, contract.views)  # fmt: skip
            emulator = sim.start_emulator(profile)
            bus = can.Bus(interface="virtual", channel=channel)
            arm = ArmBridge(profile, bus)
            side = sim.side(emulator)
            count = {"n": 0}

            def on_capture(capture: Capture, now: float) -> None:
                if count["n"] % options.snapshot_every == 0:
                    frames.append((side.step / profile.rates.action_hz, side.snapshot(),
                                   capture.views.copy()))  # fmt: skip
                count["n"] += 1

            config = LoopConfig(
                options.instruction,
                f"demo-{stamp}",
                action_hz=profile.rates.action_hz,
                request_timeout_s=options.request_timeout_s,
                first_request_timeout_s=options.first_request_timeout_s,
                episode_time_limit_s=options.time_limit_s,
                chunking=options.chunking,
                rtc_method=options.rtc_method,
            )
            try:
                arm.configure()
                session = TaskSession(arm, link, checker, contract, side, config, side,
                                      on_capture=on_capture)  # fmt: skip
                session.run(handle_signals=False, max_seconds=options.time_limit_s + 60.0)
            finally:
                arm.close()
                bus.shutdown()
                sim.stop_emulator()
        except CueflowError as caught:  # any library error: kept in the run folder's result
            error = caught
        finally:
            link.close()
    finally:
        try:
            server.__exit__(None, None, None)
        except TimeoutError:  # a slow shutdown must not cost the run folder
            print("cueflow demo: the policy server was slow to shut down", file=sys.stderr)
    return _write_outputs(options, run_dir, session, sim, frames, error, predictor)


def _write_outputs(
    options: DemoOptions,
    run_dir: Path,
    session: Any,
    sim: Any,
    frames: list[tuple[float, npt.NDArray[np.uint8], npt.NDArray[np.uint8]]],
    error: BaseException | None,
    predictor: Any,
) -> DemoResult:

    loop = None if session is None else session.loop
    files: dict[str, str] = {}
    timing: dict[str, float | int | None] = {}
    outcome = None if loop is None else loop.outcome
    grounding = None if loop is None else loop.grounding
    if loop is not None and loop.first_frame is not None:
        overlay = _overlay(options.instruction, loop.first_frame, loop.cue, predictor)
        write_png(run_dir / "overlay.png", overlay)
        files["overlay"] = "overlay.png"
    if session is not None and session.log.t:
        log = session.log.arrays()
        end_s = None
        if loop is not None and loop.task_ended_at is not None:
            end_s = loop.task_ended_at - session.log.origin
        trajectory_plot(run_dir / "trajectory.png", log["t"], log["commanded"], log["measured"],
                        log["held"], end_s)  # fmt: skip
        files["trajectory"] = "trajectory.png"
        np.savez_compressed(run_dir / "ticks.npz", **log)
        files["ticks"] = "ticks.npz"
    if loop is not None:
        latency_histogram(run_dir / "latency.png", loop.stats.exchanges)
        files["latency"] = "latency.png"
        timing = _timing(loop, session)
    if frames:
        write_png(run_dir / "strip.png", frame_strip(frames))
        files["strip"] = "strip.png"
        if options.video:
            try:
                write_video(run_dir / "video.mp4", (f[1] for f in frames), fps=3.0)
                files["video"] = "video.mp4"
            except OSError as video_error:  # no MP4 writer in this OpenCV build: the strip stays
                print(f"no video: {video_error}", file=sys.stderr)
    success = outcome == "success" and error is None and loop is not None and loop.finished
    result = DemoResult(run_dir, outcome, success,
                        None if error is None else f"{type(error).__name__}: {error}",
                        grounding, timing, files)  # fmt: skip
    summary = {
        "instruction": options.instruction,
        "seed": options.seed,
        "setting": None if sim is None else sim.scene.setting.value,
        "instructed_bag": None if sim is None else sim.target,
        "events": [] if sim is None else list(sim.world.judge.events),
        "outcome": outcome,
        "success": success,
        "error": result.error,
        "grounding": grounding,
        "timing": timing,
        "files": files,
    }
    (run_dir / "result.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    files["result"] = "result.json"
    return result


def _timing(loop: Any, session: Any) -> dict[str, float | int | None]:
    ex = loop.stats.exchanges
    rtt = np.array([e.round_trip_ms for e in ex]) if ex else np.zeros(0)
    accepted = [e for e in ex if e.status == "accepted"]
    t0 = loop.started_at
    stats = session.arm.queue.stats() if session.arm.queue is not None else None

    def since(t: float | None) -> float | None:
        return None if t is None or t0 is None else round(t - t0, 3)

    return {
        "first_chunk_s": since(accepted[0].t_reply) if accepted else None,
        "task_s": since(loop.task_ended_at),
        "done_s": since(loop.finished_at),
        "observations": len(ex),
        "chunks_accepted": len(accepted),
        "rtt_p50_ms": float(np.percentile(rtt, 50)) if rtt.size else None,
        "rtt_p99_ms": float(np.percentile(rtt, 99)) if rtt.size else None,
        "rtt_max_ms": float(rtt.max()) if rtt.size else None,
        "mean_delay_steps": float(np.mean([e.delay_steps for e in accepted])) if accepted else None,
        "underruns": None if stats is None else stats.underruns,
        "stale_steps_dropped": None if stats is None else stats.stale_steps_dropped,
        "stalls": session.guard.stalls if session.guard is not None else None,
        "reconnects": loop.stats.reconnects,
        "tick_overruns": session.arm.timer.overruns,
    }


def _overlay(
    instruction: str,
    frame: npt.NDArray[np.uint8],
    cue: npt.NDArray[np.float32] | None,
    predictor: Any,
) -> npt.NDArray[np.uint8]:
    """System 2's result drawn on the first frame (grounded again here, offline, for the mask:
    the server's reply carries only the cue; the two agree, as the backend is deterministic)."""
    # The workstation half, as in run_demo (steer loads torch).
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.grounding.overlay import draw_overlay
    from cueflow_rt.grounding.system2 import CueReady, ground_instruction
    from cueflow_rt.grounding.types import NotFound
    from cueflow_rt.steer.adapter import cue_config_for

    transform = predictor.base.config.image_transform(frame.shape[1], frame.shape[0])
    cue_config = cue_config_for(predictor.adapter)
    result = ground_instruction(frame, instruction, OfflineBackend(), transform, cue_config)
    if isinstance(result, CueReady):
        shown = result.cue if cue is None else cue
        image = draw_overlay(frame, result.grounded, transform, shown, title=instruction)
    else:
        found = result.result if isinstance(result.result, NotFound) else NotFound(result.reason)
        image = draw_overlay(frame, found, title=instruction)
    return np.asarray(image, dtype=np.uint8)


def demo_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cueflow demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("instruction", nargs="?", default=DEFAULT_INSTRUCTION)
    p.add_argument(
        "--base",
        type=Path,
        default=DEFAULT_BASE,
        help="base checkpoint directory, or lerobot:DIR (a LeRobot policy)",
    )
    p.add_argument("--adapter", type=Path, default=DEFAULT_ADAPTER, help="adapter checkpoint")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="scene and noise seed")
    p.add_argument("--setting", choices=("I", "II", "III"), help="default: the instruction's")
    p.add_argument("--out", type=Path, help="run folder (default runs/demo/<UTC time>)")
    p.add_argument("--time-limit", type=float, default=60.0, help="episode time limit, s")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--flow-steps", type=int, help="Euler steps per chunk (default: the base's)")
    p.add_argument(
        "--noise-scale",
        type=float,
        default=DEFAULT_NOISE_SCALE,
        help="std of the noise a chunk starts from (1: the training prior; 0.5: colder)",
    )
    add_chunk_samples_argument(p, default=DEFAULT_CHUNK_SAMPLES)
    p.add_argument("--no-video", action="store_true", help="skip video.mp4 (the strip stays)")
    add_chunking_arguments(p)
    args = p.parse_args(argv)
    if not args.time_limit > 0:
        p.error("--time-limit must be positive")
    if args.flow_steps is not None and args.flow_steps < 1:
        p.error("--flow-steps must be at least 1")
    try:
        check_noise_scale(args.noise_scale)
    except ValueError:
        p.error("--noise-scale must be a finite number >= 0")
    try:
        chunking = chunking_choice(args.chunking, args.rtc, args.rtc_method)
    except ValueError as error:
        p.error(str(error))
    options = DemoOptions(
        instruction=args.instruction,
        base=args.base,
        adapter=args.adapter,
        seed=args.seed,
        setting=args.setting,
        out=args.out,
        time_limit_s=args.time_limit,
        threads=args.threads,
        flow_steps=args.flow_steps,
        noise_scale=args.noise_scale,
        chunk_samples=args.chunk_samples,
        video=not args.no_video,
        chunking=chunking,
        rtc_method=args.rtc_method,
    )
    try:
        result = run_demo(options)
    except MissingCheckpointError as error:
        print(f"cueflow demo: {error}", file=sys.stderr)
        return 2
    print_result(result)
    return 0 if result.success else 1


def print_result(result: DemoResult) -> None:
    g = result.grounding or {}
    if g.get("status") == "ready":
        print(f"grounding: ready -> {g.get('label')} (policy prompt: {g.get('prompt')!r})")
    else:
        print(f"grounding: {g.get('status', 'none')} {g.get('reason', '')}".rstrip())
    print(f"outcome:   {result.outcome}" + (f"  ({result.error})" if result.error else ""))
    t = result.timing
    if t:
        print(
            f"timing:    first chunk {t.get('first_chunk_s')} s, task {t.get('task_s')} s, "
            f"back at the waiting pose {t.get('done_s')} s; observation -> chunk "
            f"p50 {_ms(t.get('rtt_p50_ms'))} p99 {_ms(t.get('rtt_p99_ms'))}; "
            f"{t.get('chunks_accepted')}/{t.get('observations')} chunks accepted, "
            f"{t.get('underruns')} underrun steps, {t.get('stalls')} stalls"
        )
    print(f"run folder: {result.run_dir}  ({', '.join(sorted(result.files.values()))})")


def _ms(value: object) -> str:
    return f"{value:.1f} ms" if isinstance(value, float) else "n/a"
