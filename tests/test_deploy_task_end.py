"""A whole task through TaskSession on the real arm bridge and the emulator (virtual bus), with an
in-process stand-in for the server: observations at the action rate, the 200 Hz tick, the
judge's success, the done signal, and the limit-checked return to the waiting pose."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from deploy_fakes import FakeCameras, Lockstep, toward_goal_reply
from test_bridge import count, fast_profile, joint_commands

from cueflow_rt.arm.bridge import ArmBridge, BridgeState
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.errors import ReturnMotionError
from cueflow_rt.bridge.motion import plan_return
from cueflow_rt.bridge.observation_loop import LoopConfig, ObservationLoop, Phase
from cueflow_rt.bridge.runner import TickSide
from cueflow_rt.bridge.server_check import ServerContract
from cueflow_rt.bridge.session import ServerChecker, TaskSession

HORIZON = 16


class TowardGoal:
    """A server stand-in: each chunk moves from the observed state toward ``goal``."""

    def __init__(self, goal: np.ndarray) -> None:
        self.goal = goal
        self.requests: list[dict[str, Any]] = []
        self.metadata: dict[str, Any] = {}

    def infer(self, obs: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        self.requests.append(obs)
        return toward_goal_reply(obs["observation/state"], self.goal, HORIZON)

    def reconnect(self) -> None:
        pass

    def close(self) -> None:
        pass


class AfterSeconds:
    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def judge(self, elapsed_s: float) -> str | None:
        return "success" if elapsed_s >= self.seconds else None


@pytest.mark.filterwarnings("ignore::ResourceWarning")
@pytest.mark.parametrize("execution_horizon", [1, 8])
def test_task_end_sends_done_and_returns_to_the_waiting_pose(execution_horizon: int) -> None:
    profile = fast_profile(command_timeout_s=0.5)
    rig = Lockstep(profile, q0=[0.0, 0.5, -0.5, 0.0, 0.3, 0.0])
    try:
        rig.start(activate=False)
        goal = np.array([0.3, 0.8, -0.8, 0.2, 0.5, 0.2, 0.0])
        server = TowardGoal(goal)
        contract = ServerContract(16, HORIZON, "sim", execution_horizon)
        session = TaskSession(
            rig.bridge, server, ServerChecker(profile), contract, FakeCameras(),
            LoopConfig("give me the red bag", "task-end", episode_time_limit_s=30.0),
            AfterSeconds(1.5), stall_timeout_s=0.3,
        )  # fmt: skip
        loop = session.start()  # activates: the measured pose is the waiting pose
        rig.lock()
        assert session.guard is not None and session.waiting_pose is not None
        t0 = rig.clock()
        session.log.origin = t0
        tick_side = TickSide(rig.bridge, session.guard, session.board, session.log, t0)
        tick_side(rig.step())
        wake = loop.update()
        for _ in range(200 * 12):  # at most 12 s of ticks
            tick_side(rig.step())
            if rig.clock() >= wake:
                wake = loop.update()
            if loop.finished:
                break
        assert phase_of(loop) is Phase.DONE and loop.outcome == "success", loop.error
        assert state_of(rig.bridge) is BridgeState.ACTIVE  # no fault on the way
        assert session.guard.stalls == 0  # the planned gaps between chunks are no stall
        done = [r for r in server.requests if r.get("task/done")]
        asked = len(server.requests) - 1
        assert loop.task_ended_at is not None
        steps = (loop.task_ended_at - t0) * 15  # action steps the task ran
        assert asked == pytest.approx(steps / execution_horizon, rel=0.25)  # one per s steps
        assert len(done) == 1 and server.requests[-1] is done[0]  # nothing asked after it
        waiting = session.waiting_pose
        joints = rig.bridge.link.joints()
        assert joints is not None
        np.testing.assert_allclose(joints[0], waiting[:6], atol=0.03)
        log = session.log.arrays()
        assert loop.task_ended_at is not None
        t_end = loop.task_ended_at - t0
        moved = np.nanmax(np.abs(log["measured"][:, :6] - waiting[:6]), axis=1)
        assert moved[log["t"] < t_end].max() > 0.1  # it went somewhere before returning
        after = log["commanded"][log["t"] >= t_end]
        after = after[np.isfinite(after).all(axis=1)]
        lower, upper = profile.limits.safe_lower, profile.limits.safe_upper
        assert np.all(after[:, :6] >= lower - 1e-6) and np.all(after[:, :6] <= upper + 1e-6)
        gripper_at_end = after[0, 6]
        assert np.all(np.abs(after[:, 6] - gripper_at_end) <= profile.safety.step_clamp_gripper)
        frames = rig.frames()
        assert count(frames, 0x150) == 0 and len(joint_commands(frames)) > 100
    finally:
        rig.close()


def test_a_plan_that_cannot_outlast_the_stall_window_is_refused() -> None:
    profile = fast_profile(command_timeout_s=0.5)
    rig = Lockstep(profile)
    try:
        contract = ServerContract(16, HORIZON, "sim", 12)  # 12 + 0.3 s (5 steps) >= 16
        with pytest.raises(ValueError, match="execution horizon 12"):
            TaskSession(rig.bridge, TowardGoal(np.zeros(7)), ServerChecker(profile), contract,
                        FakeCameras(), LoopConfig("give me the red bag", "t"),
                        stall_timeout_s=0.3)  # fmt: skip
    finally:
        rig.close()


def phase_of(loop: ObservationLoop) -> Phase:
    return loop.phase


def state_of(bridge: ArmBridge) -> BridgeState:
    return bridge.state


def test_the_return_path_is_limit_checked_and_eased() -> None:
    profile = fast_profile()
    kin = PiperKinematics(profile)
    start = np.array([0.4, 1.0, -0.9, 0.3, 0.4, 0.2, 0.05], np.float32)
    rest = np.array([0.0, 0.5, -0.5, 0.0, 0.3, 0.0])
    path = plan_return(start, rest, profile, kin, speed_fraction=0.4)
    np.testing.assert_allclose(path[-1, :6], rest, atol=1e-6)
    assert np.all(path[:, 6] == np.float32(0.05))
    per_step = np.abs(np.diff(np.vstack([start, path]), axis=0))[:, :6]
    limit = np.asarray(profile.limits.velocity) * 0.4 * np.pi / 2 / profile.rates.action_hz
    assert np.all(per_step <= limit + 1e-6)
    assert per_step[0].max() < per_step[len(per_step) // 2].max()  # eased in
    keep_out = np.array([0.0, 0.04, -0.04, 0.0, 1.18, 0.0])  # wrist folded into the base
    with pytest.raises(ReturnMotionError, match="keep-out"):
        plan_return(start, keep_out, profile, kin)
    with pytest.raises(ReturnMotionError, match="safe range"):
        plan_return(start, np.array([0.0, 3.2, -0.5, 0.0, 0.0, 0.0]), profile, kin)
