"""Connecting to a server and checking it, and wiring one task: shared by ``cueflow bridge`` and
``cueflow demo``."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.bridge import ArmBridge
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.cameras import CameraRig, Capture
from cueflow_rt.bridge.errors import LinkLostError, ServerSpecMismatchError
from cueflow_rt.bridge.motion import plan_return
from cueflow_rt.bridge.observation_loop import (
    LoopConfig,
    ObservationLoop,
    TaskJudge,
    execution_horizon,
)
from cueflow_rt.bridge.policy_link import DEFAULT_STALL_TIMEOUT_S, Backoff, PolicyLink, StallGuard
from cueflow_rt.bridge.runner import StateBoard, TickLog, measured_state, run_task
from cueflow_rt.bridge.server_check import RobotExpectation, ServerContract, check_server
from cueflow_rt.bridge.staging.driver import StagingDriver, build_staging
from cueflow_rt.bridge.staging.ports import Navigation
from cueflow_rt.config import ArmProfile
from cueflow_rt.runtime.client import LinkError
from cueflow_rt.runtime.spec import ActionSpec, ObservationSpec

__all__ = ["ServerChecker", "TaskSession", "connect_checked"]

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class ServerChecker:
    profile: ArmProfile
    expectation: RobotExpectation = field(default_factory=RobotExpectation)
    allow_sim_checkpoint: bool = False

    def __call__(self, metadata: dict[str, Any]) -> ServerContract:
        try:
            action = ActionSpec.from_dict(metadata["action_spec"])
            observation = ObservationSpec.from_dict(metadata["observation_spec"])
        except (KeyError, TypeError, ValueError) as error:
            raise ServerSpecMismatchError(
                f"the server's metadata declares no usable action/observation spec ({error!r}): "
                "is it a cueflow server?"
            ) from error
        return check_server(
            action,
            observation,
            self.profile,
            self.expectation,
            allow_sim_checkpoint=self.allow_sim_checkpoint,
        )


def connect_checked(
    link: PolicyLink,
    checker: ServerChecker,
    backoff: Backoff,
    *,
    sleep: Callable[[float], None] = time.sleep,
) -> ServerContract:
    """Connect with bounded backoff, then check the server before anything moves."""
    backoff.reset()
    while True:
        try:
            link.reconnect()
            break
        except LinkError as error:
            delay = backoff.next_delay()
            if delay is None:
                raise LinkLostError(
                    f"no policy server after {backoff.max_attempts + 1} attempts: {error}"
                ) from error
            sleep(delay)
    return checker(link.metadata)


@dataclass
class TaskSession:
    """One task: activate the arm (its measured pose is the waiting pose), run the observation
    loop against the 200 Hz tick, end stopped and held. When the arm profile enables
    ``[staging]``, the mobile-base staging sequence runs on the tick (``base`` is required then)."""

    arm: ArmBridge
    link: PolicyLink
    checker: ServerChecker
    contract: ServerContract
    cameras: CameraRig
    config: LoopConfig
    judge: TaskJudge | None = None
    stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S
    backoff: Backoff = field(default_factory=Backoff)
    return_speed_fraction: float = 0.4
    on_capture: Callable[[Capture, float], None] | None = None
    pause: Callable[[], bool] | None = None
    log: TickLog = field(default_factory=TickLog)
    board: StateBoard = field(default_factory=StateBoard)  # the measured state, for the loop
    loop: ObservationLoop | None = None
    guard: StallGuard | None = None
    waiting_pose: F32 | None = None
    base: Navigation | None = None  # the mobile base, for staging
    staging: StagingDriver | None = None

    def __post_init__(self) -> None:
        timeout = self.arm.profile.safety.command_timeout_s
        if not 0 < self.stall_timeout_s < timeout:
            raise ValueError(f"stall_timeout_s must be in (0, command_timeout_s = {timeout})")
        s = execution_horizon(self.config, self.contract)
        stall_steps = math.ceil(self.stall_timeout_s * self.config.action_hz)
        if s + stall_steps >= self.contract.horizon:
            # The plan must outlast the planned gap plus the stall window, or the arm reaches
            # the plan's end before the guard could notice that the next chunk is late.
            raise ValueError(f"execution horizon {s} + the stall timeout's {stall_steps} steps "
                             f"must be below the server's horizon {self.contract.horizon}")  # fmt: skip
        if self.stages and self.base is None:
            raise ValueError(f"profile {self.arm.profile.name!r} enables [staging]: pass the base")

    @property
    def stages(self) -> bool:
        """The profile's ``[staging]`` is there and enabled."""
        settings = self.arm.profile.staging
        return settings is not None and settings.enabled

    def run(self, *, max_seconds: float | None = None, handle_signals: bool = True) -> None:
        """Start (unless :meth:`start` was called), then run the task on this thread's tick."""
        if self.loop is None:
            self.start()
        assert self.loop is not None and self.guard is not None
        run_task(
            self.arm,
            self.loop,
            self.guard,
            self.board,
            log=self.log,
            on_tick=self.staging,
            max_seconds=max_seconds,
            handle_signals=handle_signals,
        )

    def start(self) -> ObservationLoop:
        """Activate the arm (its measured pose becomes the waiting pose) and build the loop."""
        arm = self.arm
        arm.activate()
        state = measured_state(arm)
        assert state is not None  # activate() held the measured pose
        self.waiting_pose = state.copy()
        planner = PiperKinematics(
            arm.profile
        )  # the loop thread's own (pinocchio data is not shared)
        waiting_q = state[:6].astype(np.float64)

        def plan(start: F32) -> F32:
            return plan_return(
                start, waiting_q, arm.profile, planner, speed_fraction=self.return_speed_fraction
            )

        board = self.board
        self.guard = StallGuard(arm, self.stall_timeout_s, arm.clock())
        self.loop = ObservationLoop(
            self.link,
            arm,
            self.guard,
            self.cameras,
            board,
            self.config,
            self.contract,
            plan_return=plan,
            check_server=self.checker,
            judge=self.judge,
            backoff=self.backoff,
            clock=arm.clock,
            pause=self.pause,
            on_capture=self.on_capture,
        )
        if self.stages:
            assert self.base is not None  # __post_init__
            self.staging = build_staging(arm, self.loop, self.guard, self.base)
        return self.loop
