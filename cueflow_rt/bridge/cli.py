"""``cueflow bridge``: the robot side of a task, against a policy server.

    cueflow bridge "Give me the bag with order number 2" --server ws://WORKSTATION:8000 \\
        --profile piper --api-key "$KEY"                       # a real arm and real cameras
    cueflow bridge "..." --profile piper_emulated --emulate    # the emulator and the sim's cameras

It checks the server against the arm profile before anything moves, configures and activates the
arm, runs one task (observations at the action rate, the 200 Hz tick) and returns the arm to the
pose it waited in. Exit status 0 when the task ended in success (the simulator's rules, with the
sim's cameras) or, on a real arm, when it ran to its time limit and the arm is back; 1 when the
task failed or was refused; 2 for bad input or a server that does not fit the arm.
See docs/deploy.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import uuid
from contextlib import ExitStack
from typing import Any

from cueflow_rt.arm.bridge import ArmBridge
from cueflow_rt.arm.bus_io import BRIDGE_FEEDBACK_FILTERS
from cueflow_rt.arm.can_bus import open_bus
from cueflow_rt.bridge.cameras import CameraRig, OpenCVCamera, RealCameras
from cueflow_rt.bridge.errors import DeployError
from cueflow_rt.bridge.observation_loop import LoopConfig, TaskJudge
from cueflow_rt.bridge.policy_link import DEFAULT_STALL_TIMEOUT_S, Backoff
from cueflow_rt.bridge.runner import StateBoard
from cueflow_rt.bridge.server_check import (
    RobotExpectation,
    add_chunking_arguments,
    chunking_choice,
    is_real_arm,
)
from cueflow_rt.bridge.session import ServerChecker, TaskSession, connect_checked
from cueflow_rt.bridge.staging.ports import SimulatedBase
from cueflow_rt.bridge.websocket_link import ClientLink
from cueflow_rt.config import ArmProfile, load_arm_profile, load_camera_profile
from cueflow_rt.runtime.action_check import ActionSpecMismatchError

DEFAULT_INSTRUCTION = "Give me the bag with order number 2"


def build_parser(prog: str = "cueflow bridge") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("instruction", nargs="?", default=DEFAULT_INSTRUCTION)
    p.add_argument("--server", default="ws://127.0.0.1:8000", help="the policy server's URI")
    p.add_argument("--api-key", default=os.environ.get("CUEFLOW_API_KEY"))
    p.add_argument("--profile", default="piper_emulated", help="arm profile name or path")
    p.add_argument("--interface", help="python-can interface (default: the profile's)")
    p.add_argument("--channel", help="python-can channel (default: the profile's)")
    p.add_argument("--cameras", choices=("auto", "sim", "real"), default="auto",
                   help="auto: the sim's cameras for an emulated profile, else real ones")  # fmt: skip
    p.add_argument("--third-person", default="zed2", help="camera profile")
    p.add_argument("--wrist", default="d435i", help="camera profile")
    p.add_argument("--third-person-device", help="override the profile's device")
    p.add_argument("--wrist-device", help="override the profile's device")
    p.add_argument("--emulate", action="store_true",
                   help="start a PiPER emulator in this process (emulated profiles only)")  # fmt: skip
    p.add_argument("--sim-setting", choices=("I", "II", "III"), default="III")
    p.add_argument("--sim-seed", type=int, default=12)  # the demo's default scene
    p.add_argument("--allow-sim-checkpoint", action="store_true",
                   help="accept a checkpoint trained in simulation on a real arm")  # fmt: skip
    p.add_argument("--horizon", type=int, help="refuse a server whose horizon differs")
    add_chunking_arguments(p)
    p.add_argument("--execution-horizon", type=int,
                   help="actions executed from each chunk before the next observation "
                        "(default: the server's, its checkpoint's)")  # fmt: skip
    p.add_argument("--task-id", help="default: a fresh one")
    p.add_argument("--time-limit", type=float, default=60.0, help="episode time limit, s")
    p.add_argument("--stall-timeout", type=float, default=DEFAULT_STALL_TIMEOUT_S,
                   help="no fresh chunk for this long: brake and hold (< command timeout)")  # fmt: skip
    p.add_argument("--request-timeout", type=float, default=0.5,
                   help="a reply later than this is a stall: reconnect")  # fmt: skip
    p.add_argument("--reconnect-attempts", type=int, default=8)
    p.add_argument("--base-drive", type=float, default=5.0,
                   help="staging on an emulated profile: seconds the simulated base drives")  # fmt: skip
    return p


def profile_for(args: argparse.Namespace) -> ArmProfile:
    profile = load_arm_profile(args.profile)
    if args.interface or args.channel:
        can = dataclasses.replace(profile.can, interface=args.interface or profile.can.interface,
                                  channel=args.channel or profile.can.channel)  # fmt: skip
        profile = dataclasses.replace(profile, can=can)
    return profile


def bridge_main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except ActionSpecMismatchError as error:
        print(f"cueflow bridge: {type(error).__name__}: {error}", file=sys.stderr)
        return 2
    except DeployError as error:
        print(f"cueflow bridge: {type(error).__name__}: {error}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace) -> int:
    profile = profile_for(args)
    try:
        chunking = chunking_choice(args.chunking, args.rtc, args.rtc_method)
    except ValueError as error:
        print(f"cueflow bridge: {error}", file=sys.stderr)
        return 2
    use_sim = args.cameras == "sim" or (args.cameras == "auto" and not is_real_arm(profile))
    if args.emulate and is_real_arm(profile):
        print("cueflow bridge: --emulate needs an emulated profile", file=sys.stderr)
        return 2
    staging = profile.staging is not None and profile.staging.enabled
    if staging and is_real_arm(profile):
        # The staging sequence needs the base's motion flag and a drive to the placement site
        # (staging.ports.Navigation); no driver for a real base ships yet.
        print("cueflow bridge: the profile enables [staging], but no interface to a real base "
              "is available; set [staging] enabled = false", file=sys.stderr)  # fmt: skip
        return 2
    base = SimulatedBase(max(1, round(args.base_drive * profile.rates.command_hz)))
    checker = ServerChecker(
        profile,
        RobotExpectation(horizon=args.horizon, rtc_method=args.rtc_method),
        allow_sim_checkpoint=args.allow_sim_checkpoint,
    )
    link = ClientLink(args.server, api_key=args.api_key)
    backoff = Backoff(max_attempts=args.reconnect_attempts)
    with ExitStack() as stack:
        stack.callback(link.close)
        contract = connect_checked(link, checker, backoff)
        print(f"server {args.server}: horizon {contract.horizon}, images {contract.image_size}px, "
              f"trained in {contract.trained_in}")  # fmt: skip
        judge: TaskJudge | None = None
        cameras: CameraRig
        emulator = None
        board = StateBoard()
        if use_sim:
            # The simulator loads only for simulated cameras: a robot never takes this path.
            from cueflow_rt.demo.world import SimTask

            sim = SimTask.build(args.instruction, args.sim_setting, args.sim_seed, profile,
                                contract.image_size, contract.views)  # fmt: skip
            if args.emulate:
                emulator = sim.start_emulator(profile)
                stack.callback(sim.stop_emulator)
            side = sim.side(emulator, board)
            cameras, judge = side, side
        else:
            tp = load_camera_profile(args.third_person)
            wr = load_camera_profile(args.wrist)
            cameras = RealCameras(
                OpenCVCamera(tp, args.third_person_device),
                OpenCVCamera(wr, args.wrist_device),
                contract.image_size,
                contract.views,
            )
        stack.callback(cameras.close)
        bus = open_bus(profile.can.interface, profile.can.channel,
                       can_filters=BRIDGE_FEEDBACK_FILTERS)  # fmt: skip
        stack.callback(bus.shutdown)  # after the bridge's exit (LIFO): it may still tick
        arm = stack.enter_context(ArmBridge(profile, bus))
        arm.configure()
        config = LoopConfig(
            args.instruction,
            args.task_id or f"bridge-{uuid.uuid4().hex[:12]}",
            action_hz=profile.rates.action_hz,
            request_timeout_s=args.request_timeout,
            episode_time_limit_s=args.time_limit,
            chunking=chunking,
            rtc_method=args.rtc_method,
            execution_horizon=args.execution_horizon,
        )
        session = TaskSession(arm, link, checker, contract, cameras, config, judge,
                              stall_timeout_s=args.stall_timeout, backoff=backoff,
                              board=board, base=base if staging else None)  # fmt: skip
        session.run()
        return report(session)
    return 1


def report(session: TaskSession) -> int:
    loop = session.loop
    assert loop is not None
    summary: dict[str, Any] = {
        "grounding": loop.grounding,
        "outcome": loop.outcome,
        "reconnects": loop.stats.reconnects,
        "observations": len(loop.stats.exchanges),
    }
    if session.staging is not None:
        summary["staging"] = session.staging.events()
    print("  ".join(f"{k}: {v}" for k, v in summary.items()))
    if loop.judge is None:  # a real arm: no success detector; the time limit is the end
        return 0 if loop.outcome == "time_limit" else 1
    return 0 if loop.outcome == "success" else 1
