"""Test doubles for the bridge process's observation loop: a clock, a link, cameras, an arm port
(a real ChunkQueue behind it) and a judge. Shared by the tests/test_deploy_*.py files."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
import numpy.typing as npt
from bus_doubles import BusRecorder

from cueflow_rt._rust import ChunkQueue, PushResult
from cueflow_rt.arm.bridge import ArmBridge, BridgeState, TickResult
from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.arm.emulator_dynamics import DynamicsParams
from cueflow_rt.bridge.cameras import Capture
from cueflow_rt.bridge.observation_loop import LoopConfig, ObservationLoop
from cueflow_rt.bridge.policy_link import Backoff, StallGuard
from cueflow_rt.bridge.server_check import ServerContract
from cueflow_rt.config import ArmProfile
from cueflow_rt.runtime.client import LinkError

F32 = npt.NDArray[np.float32]
HORIZON = 8
SIZE = 16
REST = np.array([0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.05], np.float32)
MARKER_ID = 0x7FF  # not a PiPER frame: the arm and the bridge ignore it
# How long a rig's real-time lifecycle calls (configure, enable, recover) may wait on the arm's
# replies: a bound, not a timing claim (each returns once the arm answers), generous so that a
# busy machine delays a test instead of failing it.
PATIENCE_S = 30.0
LIMP_BRAKE_NM = 1e3  # Lockstep's limp joints: stiction far above any gravity torque of the arm


def toward_goal_reply(state: npt.ArrayLike, goal: npt.ArrayLike, horizon: int) -> dict[str, Any]:
    """A server stand-in's reply: a chunk that walks from ``state`` toward ``goal`` by at most
    0.03 per value and action step, and stays there once reached."""
    state, goal = np.asarray(state, np.float64), np.asarray(goal, np.float64)
    step = np.clip(goal - state, -0.03, 0.03)
    chunk = state + step * np.arange(1, horizon + 1)[:, None]
    chunk = np.where(np.abs(chunk - state) > np.abs(goal - state), goal, chunk)
    return {"actions": chunk.astype(np.float32),
            "grounding": {"status": "ready", "prompt": "p", "label": "bag"}}  # fmt: skip


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@dataclass
class FakeArm:
    """The arm port over a real chunk queue; ``consume(t)`` plays the 200 Hz tick's sampling."""

    queue: ChunkQueue = field(default_factory=lambda: ChunkQueue(REST.copy()))
    holds: list[bool] = field(default_factory=list)
    pushes: list[tuple[int, F32, PushResult]] = field(default_factory=list)
    next_dues: list[float | None] = field(default_factory=list)

    def push_chunk(
        self, chunk: npt.ArrayLike, k_obs: int, *, next_due: float | None = None
    ) -> PushResult:
        array = np.asarray(chunk, dtype=np.float32)
        result = self.queue.push(array, k_obs)
        self.pushes.append((k_obs, array, result))
        self.next_dues.append(next_due)
        return result

    def request_hold(self, hold: bool = True) -> None:
        self.holds.append(hold)

    def consume(self, steps: int) -> None:
        """Let ``steps`` more action steps pass on the queue's axis."""
        self.queue.sample(float(self.queue.next_step + steps - 1))


class FakeLink:
    """A policy: replies ``chunk_for(obs)``; ``during`` runs while the request is out (e.g.
    steps consumed by the tick); ``fail`` makes requests and reconnects raise LinkError."""

    def __init__(self, arm: FakeArm, clock: FakeClock) -> None:
        self.arm, self.clock = arm, clock
        self.requests: list[dict[str, Any]] = []
        self.fail = False
        self.reconnect_fail = False
        self.reconnects = 0
        self.during: Callable[[], object] | None = None
        self.ground: dict[str, Any] = {"status": "ready", "prompt": "p", "label": "bag_order_2"}
        self.metadata: dict[str, Any] = {}
        self.offset = 0.01

    def chunk_for(self, obs: dict[str, Any]) -> F32:
        state = np.asarray(obs["observation/state"], np.float32)
        steps = np.arange(1, HORIZON + 1, dtype=np.float32)[:, None]
        return (state[None, :] + self.offset * steps).astype(np.float32)

    def infer(self, obs: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        self.requests.append(obs)
        if self.fail:
            raise LinkError("fake: connection dropped")
        if self.during is not None:
            self.during()
        self.clock.t += 0.01
        if self.ground.get("status") != "ready":
            return {"actions": np.zeros((0, 7), np.float32), "grounding": dict(self.ground)}
        reply: dict[str, Any] = {
            "actions": self.chunk_for(obs),
            "grounding": dict(self.ground),
            "server_timing": {"infer_ms": 5.0, "prev_total_ms": 0.0},
        }
        if "task/first_frame" in obs:
            reply["cue"] = np.ones((4, 4), np.float32)
        return reply

    def reconnect(self) -> None:
        self.reconnects += 1
        if self.reconnect_fail:
            raise LinkError("fake: refused")

    def close(self) -> None:
        pass


class FakeCameras:
    def __init__(self) -> None:
        self.captures = 0

    def capture(self, now: float, *, full_frame: bool) -> Capture:
        self.captures += 1
        views = np.full((2, SIZE, SIZE, 3), self.captures % 256, np.uint8)
        full = np.full((24, 32, 3), self.captures % 256, np.uint8) if full_frame else None
        return Capture(views, full)

    def close(self) -> None:
        pass


class FakeStates:
    def __init__(self, arm: FakeArm) -> None:
        self.arm = arm
        self.value: F32 | None = None

    def state(self) -> F32 | None:
        if self.value is not None:
            return self.value.copy()
        return np.asarray(self.arm.queue.hold_target, np.float32).copy()


class FakeJudge:
    def __init__(self) -> None:
        self.outcome: str | None = None
        self.calls = 0

    def judge(self, elapsed_s: float) -> str | None:
        self.calls += 1
        return self.outcome


def straight_return(start: F32) -> F32:
    goal = REST[:6]
    path = np.linspace(start[:6], goal, 5, dtype=np.float32)
    return np.concatenate([path, np.full((5, 1), start[6], np.float32)], axis=1)


@dataclass
class Harness:
    clock: FakeClock
    arm: FakeArm
    link: FakeLink
    cameras: FakeCameras
    states: FakeStates
    judge: FakeJudge
    guard: StallGuard
    loop: ObservationLoop


def harness(
    *,
    chunking: str = "async",
    time_limit: float = 60.0,
    backoff: Backoff | None = None,
    execution_horizon: int = 1,
    rtc_method: str | None = None,
    rtc_modes: tuple[str, ...] = ("guided",),
) -> Harness:
    """A loop over the fakes; by default it asks every action step (``execution_horizon`` 1) and
    keeps the arm moving while a request is out (``async``), the mode whose bookkeeping the
    tests follow step by step; ``auto`` would pick sync on this guided-only server."""
    clock = FakeClock()
    arm = FakeArm()
    link = FakeLink(arm, clock)
    cameras, states, judge = FakeCameras(), FakeStates(arm), FakeJudge()
    guard = StallGuard(arm, 0.2, clock())
    contract = ServerContract(SIZE, HORIZON, "sim", execution_horizon, rtc_modes=rtc_modes)
    config = LoopConfig(
        "Give me the bag with order number 2",
        "t1",
        chunking=chunking,
        episode_time_limit_s=time_limit,
        rtc_method=rtc_method,
    )
    loop = ObservationLoop(
        link, arm, guard, cameras, states, config, contract,
        plan_return=straight_return, check_server=lambda meta: contract, judge=judge,
        backoff=backoff or Backoff(initial_s=0.1, factor=2.0, max_delay_s=0.4, max_attempts=4),
        clock=clock,
    )  # fmt: skip
    return Harness(clock, arm, link, cameras, states, judge, guard, loop)


class SwitchClock:
    """Real monotonic time until ``freeze``; then a fake clock that only ``advance`` moves."""

    def __init__(self) -> None:
        self.fake: float | None = None

    def __call__(self) -> float:
        return time.monotonic() if self.fake is None else self.fake

    def freeze(self, at: float | None = None) -> None:
        """Stop at ``at`` (a moment already past) or now."""
        self.fake = time.monotonic() if at is None else at

    def advance(self, dt: float) -> None:
        assert self.fake is not None
        self.fake += dt


class Lockstep:
    """The arm bridge and the PiPER emulator on one virtual bus, on one clock.

    ``start`` runs in real time (configure and activation wait on real feedback, with the
    emulator's own thread); ``lock`` stops that thread and freezes the clock; from then on every
    ``step`` is one 5 ms period for both: the emulator takes the host frames sent so far, steps
    its dynamics and sends its feedback, then the bridge ticks. Nothing depends on how fast this
    machine is: a test counts ticks, never seconds.

    Two things the real-time start would otherwise leave to the machine's speed: the emulated
    arm's joints are braked while limp (a limp arm sags under gravity until the enable, so the
    activation pose would depend on how long configure took: here it is ``q0``), and ``lock``
    freezes the clock half a tick after the activation, not when it is called (the queue
    samples its action-step axis on the clock and the command timeout counts from the
    activation: the real time between the two would shift every later sample and timeout).
    """

    def __init__(
        self, profile: ArmProfile, q0: list[float] | None = None, *, gripper_width: float = 0.0
    ) -> None:
        self.profile = profile
        self.clock = SwitchClock()
        channel = f"lockstep_{uuid.uuid4().hex[:10]}"
        braked = DynamicsParams(stiction=(LIMP_BRAKE_NM,) * 6)
        self.emulator = PiperEmulator(
            can.Bus(interface="virtual", channel=channel),
            profile,
            q0=q0,
            gripper_width=gripper_width,
            clock=self.clock,
            params=braked,
        )
        self.bridge_bus = can.Bus(interface="virtual", channel=channel)
        self.bridge = ArmBridge(
            profile,
            self.bridge_bus,
            clock=self.clock,
            configure_timeout_s=PATIENCE_S,
            enable_timeout_s=PATIENCE_S,
        )
        self.recorder = BusRecorder(can.Bus(interface="virtual", channel=channel))
        self.host = can.Bus(interface="virtual", channel=channel)  # sends the frames() marker
        self._marker = 0
        self.dt = profile.rates.command_dt

    def start(self, *, activate: bool = True) -> None:
        self.emulator.start()
        self.bridge.configure()
        if activate:
            self.bridge.activate()

    def lock(self) -> None:
        self.emulator.stop()
        self.clock.freeze()
        bridge = self.bridge
        if bridge.state is BridgeState.ACTIVE:
            # Half a tick after the activation, as if the ticks had followed it at once: the
            # real time the start took since then does not count (nothing drained feedback in
            # it, so no stamp is later). Half a tick: never on an action-step boundary.
            self.clock.freeze(at=bridge._t_activated + self.dt / 2)

    def advance(self) -> None:
        """One 5 ms period of the emulated arm: the clock moves on, the emulator takes the host
        frames sent so far, sends the delayed feedback now due, steps and sends its feedback."""
        self.clock.advance(self.dt)
        self.emulator.step()

    def step(self) -> TickResult:
        self.advance()
        return self.bridge.tick()

    def frames(self) -> list[tuple[float, int, bytes]]:
        """Every frame on the bus so far: a marker frame sent from a spare end arrives behind
        all of them (bus order), so the recorder has them all once it has the marker."""
        self._marker += 1
        tag = self._marker.to_bytes(8, "big")
        self.host.send(can.Message(arbitration_id=MARKER_ID, data=tag, is_extended_id=False))
        for _ in range(5000):
            frames = self.recorder.frames()
            if any(i == MARKER_ID and d == tag for _, i, d in reversed(frames)):
                return [f for f in frames if f[1] != MARKER_ID]
            time.sleep(0.001)
        raise AssertionError("the recorder did not see the marker frame")

    def close(self) -> None:
        self.emulator.stop()
        self.bridge.close()
        self.bridge_bus.shutdown()
        self.recorder.close()
        self.host.shutdown()
        self.emulator.bus.shutdown()
        assert self.emulator.error is None
