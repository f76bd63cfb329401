"""What the bridge checks about a server before anything moves.

The actions: joint order, units, zero convention, gripper unit, normalization and the action rate
must be what this arm's profile executes (:func:`cueflow_rt.runtime.action_check`'s expected
spec); the horizon must cover at least ``min_horizon`` steps (a chunk has to outlast the stall
timeout, or the queue runs dry before the bridge notices a stall) and equal ``horizon`` when the
operator pins one. The execution horizon ``s`` (steps of each chunk executed before the next
observation) is the one the server declares, the one its checkpoint was trained and evaluated
with, or ``horizon // 2`` from a server that declares none. The observations: the server must
accept what this bridge sends (its cameras as ``(cameras, S, S, 3)`` uint8, the 7-value state,
the prompt and the task id). Real-time chunking: a bridge that names a method (``guided`` or
``trained``) needs a server that lists it in its ``rtc_modes`` (a base trained with committed
prefixes offers both, any other ``guided`` only); one that names none gets the server's
``rtc_mode``.

Chunking (:func:`chunking_for`): ``sync``, ``async`` or ``rtc`` as the operator names it, or
``auto``, the default: training-time real-time chunking where the server offers it (a base
trained with committed prefixes: a chunk costs what a plain one costs and continues the plan the
arm has), else ``async``, because inference-time guidance roughly doubles a chunk's sampling and
pushes it past the action period on one core (docs/bench.md, "The four chunking modes").

A checkpoint trained in simulation is refused on a real arm unless the operator overrides it.
A profile counts as emulated only when its name says so *and* its CAN interface reaches no
hardware (python-can's in-process ``virtual`` bus, ``udp_multicast``); anything else is a real arm.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from cueflow_rt.bridge.cameras import PolicyViews
from cueflow_rt.bridge.errors import ServerSpecMismatchError, SimCheckpointRefusedError
from cueflow_rt.config import ArmProfile
from cueflow_rt.runtime.action_check import EMULATED_INTERFACES, expected_action_spec
from cueflow_rt.runtime.scheduler import RTC_METHODS, Mode
from cueflow_rt.runtime.spec import ActionSpec, ObservationSpec

__all__ = [
    "CHUNKING",
    "RobotExpectation",
    "ServerContract",
    "add_chunking_arguments",
    "check_server",
    "chunking_choice",
    "chunking_for",
    "is_real_arm",
]

CHUNKING = ("auto", "sync", "async", "rtc")  # what an operator may ask for

IMAGES_KEY = "observation/images"
STATE_KEY = "observation/state"
FIRST_FRAME_KEY = "task/first_frame"


@dataclass(frozen=True)
class RobotExpectation:
    """What this bridge can send and execute, besides the arm profile."""

    cameras: int = 2  # third-person, wrist: the order the bridge stacks them in
    state_dim: int = 7
    min_horizon: int = 4
    horizon: int | None = None  # pinned by the operator: the server's must equal it
    rtc_method: str | None = None  # real-time chunking asked of the server; None: its default


@dataclass(frozen=True)
class ServerContract:
    """What the checks established: the policy's image side, its horizon and ``s``."""

    image_size: int
    horizon: int
    trained_in: str
    execution_horizon: int = 1  # 1: a new observation every action step
    views: PolicyViews = field(default_factory=PolicyViews)  # how to cut the cameras' images
    rtc_mode: str = "guided"  # what a real-time-chunking request without a method gets
    rtc_modes: tuple[str, ...] = ("guided",)  # every method the server honours


def add_chunking_arguments(parser: argparse.ArgumentParser) -> None:
    """``--chunking``, ``--rtc`` and ``--rtc-method``, as `cueflow bridge` and `cueflow demo`
    take them (read back with :func:`chunking_choice`)."""
    parser.add_argument("--chunking", choices=CHUNKING, default="auto",
                        help="sync, async, rtc (real-time chunking), or auto: training-time RTC "
                             "where the server offers it, else sync (docs/bench.md)")  # fmt: skip
    parser.add_argument("--rtc", action="store_true", help="the same as --chunking rtc")
    parser.add_argument("--rtc-method", choices=RTC_METHODS,
                        help="real-time chunking (implies --rtc) honoured this way (default: the "
                             "server's declared rtc_mode; refused where the server does not "
                             "offer it)")  # fmt: skip


def chunking_choice(chunking: str, rtc: bool, rtc_method: str | None) -> str:
    """An operator's ``--chunking``, with ``--rtc`` and ``--rtc-method`` meaning ``rtc``."""
    wants_rtc = rtc or rtc_method is not None
    if wants_rtc and chunking not in ("auto", "rtc"):
        raise ValueError(f"--rtc/--rtc-method ask for real-time chunking, --chunking says "
                         f"{chunking}")  # fmt: skip
    return "rtc" if wants_rtc else chunking


def chunking_for(
    choice: str, rtc_method: str | None, contract: ServerContract
) -> tuple[Mode, str | None]:
    """The scheduler's mode and real-time-chunking method for the operator's ``choice`` (one of
    :data:`CHUNKING`) on this server. A named ``rtc_method`` means real-time chunking."""
    if choice not in CHUNKING:
        raise ValueError(f"chunking is one of {CHUNKING}, got {choice!r}")
    if rtc_method is not None:
        return Mode.RTC, rtc_method
    if choice == "auto":
        # Measured under injected delay (docs/bench.md, docs/results/rtc_hue.md): a base trained
        # with committed prefixes does best with them; any other does best holding for each
        # chunk (sync), which kept its 0 ms success at 300 ms where the naive switch lost a third.
        return (Mode.RTC, "trained") if "trained" in contract.rtc_modes else (Mode.SYNC, None)
    return Mode(choice), None


def is_real_arm(profile: ArmProfile) -> bool:
    emulated = "emulated" in profile.name and profile.can.interface in EMULATED_INTERFACES
    return not emulated


def check_server(
    action: ActionSpec,
    observation: ObservationSpec,
    profile: ArmProfile,
    expectation: RobotExpectation | None = None,
    *,
    allow_sim_checkpoint: bool = False,
) -> ServerContract:
    """Raise :class:`ServerSpecMismatchError` listing every problem, or
    :class:`SimCheckpointRefusedError`; otherwise return what the bridge needs to know."""
    want = expectation or RobotExpectation()
    problems = action.mismatches(expected_action_spec(profile, action.horizon))
    if action.horizon < want.min_horizon:
        problems.append(
            f"horizon: server sends {action.horizon} steps, the bridge needs at least "
            f"{want.min_horizon} (a chunk must outlast the stall timeout)"
        )
    if want.horizon is not None and action.horizon != want.horizon:
        problems.append(f"horizon: server sends {action.horizon}, robot expects {want.horizon}")
    execution_horizon = action.execution_horizon or max(1, action.horizon // 2)
    if not 1 <= execution_horizon <= action.horizon:
        problems.append(f"execution_horizon: server declares {execution_horizon}, "
                        f"outside 1..{action.horizon}")  # fmt: skip
    rtc_mode = str(action.extras.get("rtc_mode", "guided"))
    offered = [str(m) for m in action.extras.get("rtc_modes", [rtc_mode])]
    if want.rtc_method is not None and want.rtc_method not in offered:
        problems.append(f"rtc: the bridge asks for {want.rtc_method!r} real-time chunking, "
                        f"the server offers {offered}")  # fmt: skip
    image_size = _check_observation(observation, want, problems)
    views = PolicyViews()
    try:
        views = PolicyViews.from_extras(max(image_size, 1), action.extras)
    except ValueError as error:
        problems.append(f"views: {error}")
    if problems:
        raise ServerSpecMismatchError(
            f"refusing server for profile {profile.name!r}: " + "; ".join(problems)
        )
    if is_real_arm(profile) and action.trained_in == "sim" and not allow_sim_checkpoint:
        raise SimCheckpointRefusedError(
            f"the server's checkpoint was trained in simulation and profile {profile.name!r} "
            f"drives a real arm ({profile.can.interface}/{profile.can.channel}); pass "
            "--allow-sim-checkpoint to run it anyway"
        )
    chosen = want.rtc_method or rtc_mode
    return ServerContract(
        image_size, action.horizon, action.trained_in, execution_horizon, views, chosen,
        tuple(offered),
    )  # fmt: skip


def _check_observation(spec: ObservationSpec, want: RobotExpectation, problems: list[str]) -> int:
    images = spec.arrays.get(IMAGES_KEY)
    size = 0
    if images is None:
        problems.append(f"observation: the server does not take {IMAGES_KEY!r}")
    elif images.dtype != "uint8" or len(images.shape) != 4 or images.shape[3] != 3:
        problems.append(f"observation: {IMAGES_KEY} is {images.shape} {images.dtype}, "
                        "the bridge sends (cameras, S, S, 3) uint8")  # fmt: skip
    else:
        cameras, height, width = images.shape[:3]
        if cameras != want.cameras:
            problems.append(f"observation: the server wants {cameras} cameras, "
                            f"the bridge has {want.cameras}")  # fmt: skip
        if height != width or height < 1:
            problems.append(f"observation: {IMAGES_KEY} must be square, got {height}x{width}")
        size = height
    state = spec.arrays.get(STATE_KEY)
    if state is None or state.shape != (want.state_dim,) or state.dtype != "float32":
        got = "nothing" if state is None else f"{state.shape} {state.dtype}"
        problems.append(f"observation: {STATE_KEY} is {got}, "
                        f"the bridge sends ({want.state_dim},) float32")  # fmt: skip
    for key in ("prompt", "task/id"):
        if key not in spec.text:
            problems.append(f"observation: the server does not take the text field {key!r}")
    unknown = [k for k in spec.arrays if k not in (IMAGES_KEY, STATE_KEY, FIRST_FRAME_KEY)]
    required = [k for k in unknown if k not in spec.optional]
    if required:
        problems.append(f"observation: the server requires {required}, which the bridge "
                        "does not send")  # fmt: skip
    return size
