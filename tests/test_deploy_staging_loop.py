"""Mobile-base staging through the bridge's real loop: TaskSession with the observation loop, the
arm bridge's 200 Hz tick and the PiPER emulator on python-can's virtual bus, stepped in lockstep
(deploy_fakes.Lockstep), with an in-process stand-in for the server that reaches, grasps and,
after the re-ground, lets go. The sequence is judged by its events, the observations sent and
the commands the bridge sent; nothing is about wall-clock time."""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import numpy.typing as npt
import pytest
from deploy_fakes import FakeCameras, Lockstep, toward_goal_reply
from test_bridge import count, fast_profile

from cueflow_rt.arm.bridge import ArmBridge, BridgeState
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.cli import bridge_main
from cueflow_rt.bridge.errors import StagingFailedError
from cueflow_rt.bridge.observation_loop import LoopConfig, ObservationLoop, Phase
from cueflow_rt.bridge.runner import TickSide
from cueflow_rt.bridge.server_check import ServerContract
from cueflow_rt.bridge.session import ServerChecker, TaskSession
from cueflow_rt.bridge.staging.driver import StagingDriver
from cueflow_rt.bridge.staging.sequencer import SimulatedBase, StagingState
from cueflow_rt.config import ArmProfile, KeepOutBox, load_base_profile

HORIZON = 16
GRASP_Q = np.array([0.3, 1.2, -1.0, 0.0, -0.3, 0.2])  # a handle in front of the base, clear
START_Q = GRASP_Q + np.array([-0.15, -0.1, 0.1, 0.0, 0.0, 0.0])  # the waiting pose
HANDLE_WIDTH = 0.012  # inside the grasp band of the profile's gripper
DRIVE_CYCLES = 100  # ticks the simulated base drives to the placement site
F64 = npt.NDArray[np.float64]
PROFILES = Path(__file__).resolve().parents[1] / "hw_profiles"


def staging_profile(*, enabled: bool = True, extra_box: KeepOutBox | None = None) -> ArmProfile:
    profile = fast_profile(command_timeout_s=0.5)
    assert profile.staging is not None
    safety = profile.safety
    if extra_box is not None:
        safety = dataclasses.replace(safety, keep_out=(*safety.keep_out, extra_box))
    staging = dataclasses.replace(profile.staging, enabled=enabled)
    return dataclasses.replace(profile, staging=staging, safety=safety)


class GraspAndPlace:
    """The server stand-in: each chunk moves from the observed state toward a goal. First the
    handle with the jaws open, then (there) the jaws closed on it; after a re-ground away from
    the handle (the placement site) the jaws open where the arm is: the placement."""

    def __init__(self, clock: Any) -> None:
        self.clock = clock
        self.requests: list[tuple[float, dict[str, Any]]] = []
        self.metadata: dict[str, Any] = {}
        self.first_frames = 0
        self.placing = False

    def goal(self, state: F64) -> F64:
        if self.placing:
            return np.array([*state[:6], 0.05])
        if np.max(np.abs(state[:6] - GRASP_Q)) < 0.02:
            return np.array([*GRASP_Q, 0.0])
        return np.array([*GRASP_Q, 0.04])

    def infer(self, obs: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        self.requests.append((self.clock(), obs))
        state = np.asarray(obs["observation/state"], np.float64)
        if "task/first_frame" in obs:
            self.first_frames += 1
            self.placing = bool(np.max(np.abs(state[:6] - GRASP_Q)) > 0.3)
        return toward_goal_reply(state, self.goal(state), HORIZON)

    def reconnect(self) -> None:
        pass

    def close(self) -> None:
        pass


class PlacedJudge:
    """Success once the staging sequence has placed the object."""

    def __init__(self) -> None:
        self.driver: StagingDriver | None = None

    def judge(self, elapsed_s: float) -> str | None:
        placed = self.driver is not None and self.driver.state is StagingState.DONE
        return "success" if placed else None


@dataclasses.dataclass
class Run:
    rig: Lockstep
    session: TaskSession
    server: GraspAndPlace
    base: SimulatedBase
    loop: ObservationLoop
    driver: StagingDriver


@contextlib.contextmanager
def start(profile: ArmProfile, *, rtc: bool = True) -> Iterator[Run]:
    rig = Lockstep(profile, q0=list(START_Q))
    dyn = rig.emulator.dynamics
    dyn.gripper_width = dyn.gripper_target = 0.04
    dyn.object_width = HANDLE_WIDTH  # a bag handle between the jaws once they close
    try:
        rig.start(activate=False)
        server, judge, base = GraspAndPlace(rig.clock), PlacedJudge(), SimulatedBase(DRIVE_CYCLES)
        session = TaskSession(
            rig.bridge, server, ServerChecker(profile), ServerContract(16, HORIZON, "sim"),
            FakeCameras(), LoopConfig("give me the bag", "staging", episode_time_limit_s=60.0,
                                      chunking="rtc" if rtc else "async"),
            judge, stall_timeout_s=0.3, base=base,
        )  # fmt: skip
        loop = session.start()
        rig.lock()
        assert session.staging is not None
        judge.driver = session.staging
        yield Run(rig, session, server, base, loop, session.staging)
    finally:
        rig.close()


def drive(run: Run, seconds: float, during: Callable[[int], None] | None = None) -> None:
    """Tick bridge, emulator, staging and loop in lockstep until the loop ends (or raises);
    ``during(tick)`` runs before each tick."""
    s = run.session
    assert s.guard is not None
    t0 = run.rig.clock()
    s.log.origin = t0
    tick_side = TickSide(run.rig.bridge, s.guard, s.board, s.log, t0, on_tick=run.driver)
    tick_side(run.rig.step())
    wake = run.loop.update()
    for tick in range(int(seconds * 200)):
        if during is not None:
            during(tick)
        tick_side(run.rig.step())
        if run.rig.clock() >= wake:
            wake = run.loop.update()
        if run.loop.finished:
            return


def phase_of(loop: ObservationLoop) -> Phase:
    return loop.phase


def state_of(bridge: ArmBridge) -> BridgeState:
    return bridge.state


@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_grasp_stow_navigation_reground_and_placement_through_the_loop() -> None:
    profile = staging_profile()
    with start(profile) as run:
        drive(run, 40.0)
        loop, driver, rig = run.loop, run.driver, run.rig
        assert phase_of(loop) is Phase.DONE and loop.outcome == "success", (
            loop.error,
            driver.events(),
        )
        assert driver.events() == [
            "started", "grasp_detected", "stow_started", "holding_pose_reached", "navigating",
            "resumed", "placed",
        ]  # fmt: skip
        assert state_of(rig.bridge) is BridgeState.ACTIVE and not rig.bridge.fault_counts
        assert run.session.guard is not None and run.session.guard.stalls == 0
        t = {r.event: r.t for r in driver.records}

        # Inference paused from the grasp to the resume: no observation was sent meanwhile, and
        # the base had arrived (and stood still) before manipulation resumed.
        times = [tr for tr, _ in run.server.requests]
        assert not [tr for tr in times if t["grasp_detected"] < tr < t["resumed"]]
        assert run.base.arrivals == 1
        assert t["resumed"] - t["navigating"] >= DRIVE_CYCLES * profile.rates.command_dt - 1e-9
        # The first observation after the resume re-grounds on a new first frame and carries no
        # real-time-chunking leftover (flushed at the grasp); those before the grasp carried one.
        before = [o for tr, o in run.server.requests if tr < t["grasp_detected"]]
        after = [o for tr, o in run.server.requests if tr > t["resumed"]]
        assert len(before) > 5 and all("rtc/leftover" in o for o in before[1:])
        assert "task/first_frame" in after[0] and "rtc/leftover" not in after[0]
        assert "rtc/leftover" in after[1]  # real-time chunking goes on for the placement
        assert run.server.first_frames == 2

        # What the bridge commanded while carrying: inside the safe range, clear of every
        # keep-out box, the grip never opened past the handle; it reached the holding pose.
        log = run.session.log.arrays()
        stamp = log["t"] + run.session.log.origin
        carrying = log["commanded"][(stamp > t["stow_started"]) & (stamp < t["resumed"])]
        carrying = carrying[np.isfinite(carrying).all(axis=1)]
        assert len(carrying) > profile.rates.command_hz  # more than a second of commands
        kin = PiperKinematics(profile)
        lo, hi = profile.limits.safe_lower - 1e-6, profile.limits.safe_upper + 1e-6
        assert np.all(carrying[:, :6] >= lo) and np.all(carrying[:, :6] <= hi)
        assert not any(kin.keep_out_hits(q[:6]) for q in carrying[::10])
        assert np.all(carrying[:, 6] <= HANDLE_WIDTH + 1e-6)
        holding = np.asarray(load_base_profile("lynx_m20").holding_pose)
        assert profile.staging is not None
        at_resume = log["measured"][stamp <= t["resumed"]][-1]
        np.testing.assert_allclose(at_resume[:6], holding, atol=profile.staging.holding_tolerance)

        # Placed, then the task's end: the done signal and the return to the waiting pose.
        assert run.server.requests[-1][1].get("task/done") is True
        joints = rig.bridge.link.joints()
        assert joints is not None
        np.testing.assert_allclose(joints[0], START_Q, atol=0.03)
        assert count(rig.frames(), 0x150) == 0  # never an e-stop


@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_a_base_moving_during_manipulation_pauses_it_until_it_stands_still() -> None:
    with start(staging_profile()) as run:

        def push_the_base(tick: int) -> None:
            if tick == 40:  # early in the reach, someone drives the base
                run.base.drive(60)

        drive(run, 40.0, push_the_base)
        driver = run.driver
        assert phase_of(run.loop) is Phase.DONE and run.loop.outcome == "success", driver.events()
        assert driver.events()[:4] == ["started", "base_moved", "resumed", "grasp_detected"]
        t = [r.t for r in driver.records]
        moved, resumed = t[1], t[2]
        assert resumed - moved >= 59 * run.session.arm.profile.rates.command_dt - 1e-9
        # Nothing was asked while the base moved; the first request after it re-grounds.
        assert not [tr for tr, _ in run.server.requests if moved < tr < resumed]
        after = [o for tr, o in run.server.requests if tr > resumed]
        assert "task/first_frame" in after[0] and "rtc/leftover" not in after[0]
        assert state_of(run.rig.bridge) is BridgeState.ACTIVE


@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_a_refused_stow_ends_the_task_with_a_typed_error_and_the_arm_holding() -> None:
    # A box around the TCP halfway from the handle to the holding pose (a shelf edge, say).
    holding = np.asarray(load_base_profile("lynx_m20").holding_pose)
    tcp = PiperKinematics(staging_profile()).tcp_pose((GRASP_Q + holding) / 2)[:3, 3]
    box = KeepOutBox("shelf_edge", tuple(tcp - 0.03), tuple(tcp + 0.03))
    with start(staging_profile(extra_box=box)) as run:
        with pytest.raises(StagingFailedError, match="shelf_edge"):
            drive(run, 20.0)
        assert phase_of(run.loop) is Phase.FAILED
        assert run.driver.events() == ["started", "grasp_detected", "stow_refused"]
        # Nothing was queued after the flush: the arm holds by the grasp, powered, no e-stop.
        assert state_of(run.rig.bridge) is BridgeState.ACTIVE
        joints = run.rig.bridge.link.joints()
        assert joints is not None and np.max(np.abs(joints[0] - GRASP_Q)) < 0.05
        assert count(run.rig.frames(), 0x150) == 0


def test_staging_runs_only_when_the_profile_enables_it() -> None:
    enabled, disabled = staging_profile(), staging_profile(enabled=False)
    no_table = dataclasses.replace(disabled, staging=None)
    config = LoopConfig("give me the bag", "no-staging")
    contract = ServerContract(16, HORIZON, "sim")

    def session(profile: ArmProfile, base: SimulatedBase | None) -> TaskSession:
        bus = can.Bus(interface="virtual", channel=f"staging_off_{uuid.uuid4().hex[:10]}")
        bridge = ArmBridge(profile, bus)  # never configured: the session only reads its profile
        buses.append((bridge, bus))
        return TaskSession(bridge, GraspAndPlace(bridge.clock), ServerChecker(profile), contract,
                           FakeCameras(), config, base=base)  # fmt: skip

    buses: list[tuple[ArmBridge, can.BusABC]] = []
    try:
        assert not session(disabled, SimulatedBase()).stages
        assert not session(no_table, None).stages
        assert session(enabled, SimulatedBase()).stages
        with pytest.raises(ValueError, match="staging"):  # no base to stage with
            session(enabled, None)
    finally:
        for bridge, bus in buses:
            bridge.close()
            bus.shutdown()


def test_the_bridge_command_refuses_staging_on_a_real_arm_without_a_base_driver(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "piper"
    shutil.copytree(PROFILES / "piper", target)
    arm_toml = target / "arm.toml"
    text = arm_toml.read_text()
    assert "\nenabled = false\n" in text
    arm_toml.write_text(text.replace("\nenabled = false\n", "\nenabled = true\n", 1))
    assert bridge_main(["--profile", str(arm_toml), "--server", "ws://127.0.0.1:9"]) == 2
    assert "[staging]" in capsys.readouterr().err
